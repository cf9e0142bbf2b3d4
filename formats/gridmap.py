"""Occupancy grids in the ROS map_server format: `map.yaml` + a PGM/PNG image.

Reading follows map_server's rules: the image's grey value v (colour images are averaged,
alpha ignored) gives p = (255 − v)/255, or v/255 with ``negate: 1``; p > occupied_thresh is
occupied, p < free_thresh free, anything else unknown. The image's first row is the top of
the map (largest y); ``origin`` is the pose of the lower-left pixel. Writing produces what
map_saver writes in trinary mode (0 occupied, 254 free, 205 unknown), which nav2's map_server
loads unchanged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from loctool.pipeline.errors import FormatError
from loctool.pipeline.gridmap import (FREE, GRID_FORMAT_VERSION, OCCUPIED, UNKNOWN,
                                      OccupancyGrid, rasterise_segments, resample_grid)

__all__ = ["read_grid_map", "write_grid_map", "save_map_png", "grid_from_map_file", "resample_grid"]

from .config import read_yaml

_REQUIRED = ("image", "resolution", "origin")


def read_grid_map(path: Path) -> OccupancyGrid:
    """A map_server map.yaml and the image it names (relative to the yaml's folder)."""
    from PIL import Image

    data = read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(f"{path} is not a map_server map.yaml (a YAML mapping)")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise FormatError(f"{path}: map.yaml needs `{missing[0]}` (map_server keys: image, "
                          "resolution, origin, negate, occupied_thresh, free_thresh)")
    try:
        res = float(data["resolution"])
        origin = tuple(float(v) for v in data["origin"])
        negate = int(data.get("negate", 0))
        occ_t = float(data.get("occupied_thresh", 0.65))
        free_t = float(data.get("free_thresh", 0.196))
    except (TypeError, ValueError) as err:
        raise FormatError(f"{path}: resolution, origin [x, y, yaw], negate and the thresholds "
                          f"must be numbers: {err}") from err
    if res <= 0 or len(origin) != 3:
        raise FormatError(f"{path}: resolution must be > 0 and origin [x, y, yaw]")
    img_path = Path(data["image"])
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    try:
        with Image.open(img_path) as im:
            a = np.asarray(im.convert("RGBA") if im.mode not in ("L", "I;16", "I")
                           else im, dtype=np.float64)
    except FileNotFoundError as err:
        raise FormatError(f"{path}: its image {img_path} does not exist") from err
    except OSError as err:
        raise FormatError(f"{path}: cannot read its image {img_path}: {err}") from err
    if a.ndim == 3:
        a = a[..., :3].mean(axis=2)
    if a.max(initial=0) > 255:
        a = a / 257.0
    p = a / 255.0 if negate else (255.0 - a) / 255.0
    cells = np.full(a.shape, UNKNOWN, np.int8)
    cells[p > occ_t] = OCCUPIED
    cells[p < free_t] = FREE
    return OccupancyGrid(np.ascontiguousarray(cells[::-1]), res, origin)  # type: ignore


def _image(grid: OccupancyGrid) -> np.ndarray:
    img = np.full(grid.shape, 205, np.uint8)
    img[grid.cells == OCCUPIED] = 0
    img[grid.cells == FREE] = 254
    return np.ascontiguousarray(img[::-1])


def save_map_png(path: Path, grid: OccupancyGrid) -> None:
    """The map as a PNG image (map_saver's grey levels, top row = largest y)."""
    from PIL import Image

    Image.fromarray(_image(grid)).save(path)


def write_grid_map(yaml_path: Path, grid: OccupancyGrid, image_name: str = "map.pgm"
                   ) -> None:
    """map.yaml + its image (PGM or PNG by ``image_name``'s suffix), map_saver's trinary
    values. A `format_version` key is added; map_server ignores keys it does not know."""
    from PIL import Image

    Image.fromarray(_image(grid)).save(yaml_path.parent / image_name)
    doc = {"image": image_name, "mode": "trinary", "resolution": float(grid.resolution),
           "origin": [float(v) for v in grid.origin], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196, "format_version": GRID_FORMAT_VERSION}
    yaml_path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))


def grid_from_map_file(path: Path, kind: str, resolution: float) -> OccupancyGrid:
    """An occupancy grid from any map file that has one or can be rasterised: a map_server
    map (``kind`` grid), a world file's walls, or a line map's segments."""
    if kind == "grid":
        return read_grid_map(path)
    if kind == "world":
        from .worldio import read_world

        return rasterise_segments(read_world(path).segments, resolution)
    if kind == "lines":
        from .maps import read_line_map

        m, _, _ = read_line_map(path)
        seg = np.column_stack([m.p0, m.p1])
        seg = seg[np.all(np.isfinite(seg), axis=1)]
        if not len(seg):
            raise FormatError(f"{path}: the line map has no segment end points (p0, p1) to "
                              "rasterise")
        return rasterise_segments(seg, resolution)
    raise FormatError(f"{path} is a {kind} map; an occupancy grid needs a map_server map.yaml, "
                      "a world file or a line map")
