"""Occupancy grids in the ROS map_server format: `map.yaml` + a PGM/PNG image.

Reading follows map_server's rules: the image's grey value v (colour images are averaged,
alpha ignored) gives p = (255 − v)/255, or v/255 with ``negate: 1``; p > occupied_thresh is
occupied, p < free_thresh free, anything else unknown. The image's first row is the top of
the map (largest y); ``origin`` is the pose of the lower-left pixel. Writing produces what
map_saver writes in trinary mode (0 occupied, 254 free, 205 unknown), which nav2's map_server
loads unchanged.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import yaml
from PIL import Image

from loctool.pipeline.errors import FormatError
from loctool.pipeline.gridmap import (
    FREE,
    GRID_FORMAT_VERSION,
    MAX_GRID_CELLS,
    OCCUPIED,
    UNKNOWN,
    OccupancyGrid,
    check_grid_size,
    rasterise_segments,
    resample_grid,
)

from .config import read_yaml, short_repr
from .maps import read_line_map
from .worldio import read_world

__all__ = ["read_grid_map", "write_grid_map", "save_map_png", "grid_from_map_file",
           "resample_grid", "check_grid_size", "MAX_GRID_CELLS"]

_REQUIRED = ("image", "resolution", "origin")


def _number(data: dict, key: str, default: float | None, path: Path) -> float:
    """A finite number from map.yaml, named when it is not one."""
    value = data.get(key, default)
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as err:
        raise FormatError(f"{path}: `{key}` must be a number, got {short_repr(value)}") from err
    if not np.isfinite(out):
        raise FormatError(f"{path}: `{key}` must be a finite number, got {short_repr(value)}")
    return out


def _map_params(data: dict, path: Path) -> tuple[float, tuple[float, float, float], int,
                                                  float, float]:
    """resolution, origin, negate and the thresholds of a map.yaml, each checked."""
    res = _number(data, "resolution", None, path)
    if res <= 0:
        raise FormatError(f"{path}: `resolution` must be > 0 (metres per cell), got {res:g}")
    origin = data["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise FormatError(f"{path}: `origin` must be [x, y, yaw], got {short_repr(origin)}")
    xyz = tuple(_number({"origin": v}, "origin", None, path) for v in origin)
    negate = data.get("negate", 0)
    if negate not in (0, 1):                    # True/False are 1/0 too
        raise FormatError(f"{path}: `negate` must be 0 or 1, got {short_repr(negate)}")
    occ_t = _number(data, "occupied_thresh", 0.65, path)
    free_t = _number(data, "free_thresh", 0.196, path)
    for key, v in (("occupied_thresh", occ_t), ("free_thresh", free_t)):
        if not 0.0 <= v <= 1.0:
            raise FormatError(f"{path}: `{key}` must be in [0, 1] (a probability), got {v:g}")
    if free_t >= occ_t:
        raise FormatError(f"{path}: `free_thresh` ({free_t:g}) must be below "
                          f"`occupied_thresh` ({occ_t:g})")
    return res, xyz, int(negate), occ_t, free_t  # type: ignore[return-value]


def read_grid_map(path: Path) -> OccupancyGrid:
    """A map_server map.yaml and the image it names (relative to the yaml's folder).
    Non-finite or out-of-range keys and images of more than MAX_GRID_CELLS pixels (by
    their header, before decoding) are refused with the file and key."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(f"{path} is not a map_server map.yaml (a YAML mapping)")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise FormatError(f"{path}: map.yaml needs `{missing[0]}` (map_server keys: image, "
                          "resolution, origin, negate, occupied_thresh, free_thresh)")
    res, origin, negate, occ_t, free_t = _map_params(data, path)
    if not isinstance(data["image"], str) or not data["image"]:
        raise FormatError(f"{path}: `image` must be the image file's name, got "
                          f"{short_repr(data['image'])}")
    img_path = Path(data["image"])
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    a = _read_image(path, img_path)
    p = a / 255.0 if negate else (255.0 - a) / 255.0
    cells = np.full(a.shape, UNKNOWN, np.int8)
    cells[p > occ_t] = OCCUPIED
    cells[p < free_t] = FREE
    return OccupancyGrid(np.ascontiguousarray(cells[::-1]), res, origin)


def _read_image(path: Path, img_path: Path) -> np.ndarray:
    """The image's grey values (H, W) as map_server sees them (colour averaged, 16 bit
    scaled to 8), its size checked from the header before the pixels are decoded."""
    try:
        with warnings.catch_warnings():
            # PIL's own decompression-bomb warning would be a second stderr line: the size
            # is checked here against MAX_GRID_CELLS instead
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(img_path) as im:
                w, h = im.size
                check_grid_size(w, h, f"{path}: its image {img_path}")
                a = np.asarray(im.convert("RGBA") if im.mode not in ("L", "I;16", "I")
                               else im, dtype=np.float64)
    except FileNotFoundError as err:
        raise FormatError(f"{path}: its image {img_path} does not exist") from err
    except Image.DecompressionBombError as err:
        raise FormatError(f"{path}: its image {img_path} claims more pixels than the "
                          f"{MAX_GRID_CELLS:.0e} cells loctool handles (its header is wrong, "
                          "or the map needs a coarser resolution)") from err
    except (OSError, ValueError, SyntaxError) as err:
        # PIL raises SyntaxError for some corrupt headers, ValueError for bad modes
        raise FormatError(f"{path}: cannot read its image {img_path}: {err}") from err
    if a.ndim == 3:
        a = a[..., :3].mean(axis=2)
    if a.max(initial=0) > 255:
        a = a / 257.0
    return a


def _image(grid: OccupancyGrid) -> np.ndarray:
    img = np.full(grid.shape, 205, np.uint8)
    img[grid.cells == OCCUPIED] = 0
    img[grid.cells == FREE] = 254
    return np.ascontiguousarray(img[::-1])


def save_map_png(path: Path, grid: OccupancyGrid) -> None:
    """The map as a PNG image (map_saver's grey levels, top row = largest y)."""
    Image.fromarray(_image(grid)).save(path)


def write_grid_map(yaml_path: Path, grid: OccupancyGrid, image_name: str = "map.pgm"
                   ) -> None:
    """map.yaml + its image (PGM or PNG by ``image_name``'s suffix), map_saver's trinary
    values. A `format_version` key is added; map_server ignores keys it does not know."""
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
        return _rasterise(read_world(path).segments, resolution, path)
    if kind == "lines":
        m, _, _ = read_line_map(path)
        seg = np.column_stack([m.p0, m.p1])
        seg = seg[np.all(np.isfinite(seg), axis=1)]
        if not len(seg):
            raise FormatError(f"{path}: the line map has no segment end points (p0, p1) to "
                              "rasterise")
        return _rasterise(seg, resolution, path)
    raise FormatError(f"{path} is a {kind} map; an occupancy grid needs a map_server map.yaml, "
                      "a world file or a line map")


def _rasterise(segments: np.ndarray, resolution: float, path: Path) -> OccupancyGrid:
    """rasterise_segments, once the grid it would allocate is known to be of a sane size."""
    if len(segments):
        span = segments.reshape(-1, 2).max(axis=0) - segments.reshape(-1, 2).min(axis=0)
        w, h = (span + 2.0) / resolution + 2          # rasterise_segments' 1 m margins
        check_grid_size(w, h, f"{path} rasterised at {resolution:g} m")
    return rasterise_segments(segments, resolution)
