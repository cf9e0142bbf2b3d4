"""Any map `loctool localize --map` takes, read by its kind into a MapInput: a map_server
map (`image`), a line map (`lines`), a topological map (`nodes`), a world file (`segments`,
also holding beacons) or a beacon map (`beacons`); the kind is recognised from the keys."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loctool.pipeline.localization import MapInput

from .gridmap import read_grid_map
from .maps import map_kind, read_beacon_map, read_line_map, read_topological_map
from .worldio import read_world


def read_map(path: Path, kind: str | None = None) -> MapInput:
    """The map at ``path`` as the one object of its kind (a world file: walls and beacons);
    ``kind`` as :func:`map_kind` gave it, when known."""
    kind = kind or map_kind(path)
    src = str(path)
    if kind == "grid":
        return MapInput(kind, src, grid=read_grid_map(path))
    if kind == "lines":
        m, cred, _ = read_line_map(path)
        return MapInput(kind, src, line_map=m, credibility=cred)
    if kind == "topological":
        return MapInput(kind, src, topo=read_topological_map(path))
    if kind == "world":
        world = read_world(path)
        return MapInput(kind, src, segments=np.asarray(world.segments, float),
                        beacons=read_beacon_map(path) if len(world.beacons) else None)
    return MapInput(kind, src, beacons=read_beacon_map(path))
