"""World files (`world.yaml`) and scenario files for `loctool simulate`."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline.errors import ConfigError
from loctool.pipeline.worlds import (BUILTIN_SCENARIOS, WORLD_FORMAT_VERSION, Kidnap, RunPlan,
                                     Scenario, World)

from .config import read_yaml


def world_to_dict(world: World) -> dict[str, Any]:
    """The world as world.yaml's mapping."""
    return {
        "format_version": WORLD_FORMAT_VERSION,
        "frame_id": world.frame_id,
        "segments": [[float(v) for v in s] for s in world.segments],
        "beacons": [{"x": float(b[0]), "y": float(b[1]), "radius": float(b[2])}
                    for b in world.beacons],
        **({"wall_height": float(world.wall_height)} if world.wall_height > 0 else {}),
    }


def write_world(path: Path, world: World) -> None:
    """world.yaml: wall segments [x0, y0, x1, y1] and beacons {x, y, radius}, metres."""
    path.write_text(yaml.safe_dump(world_to_dict(world), sort_keys=False,
                                   default_flow_style=None))


def world_from_dict(data: Any, source: str) -> World:
    """Parse a world mapping (world.yaml or a scenario's `world:`)."""
    if not isinstance(data, dict) or "segments" not in data:
        raise ConfigError(f"{source}: a world needs a `segments` list of [x0, y0, x1, y1]")
    unknown = set(data) - {"format_version", "frame_id", "segments", "beacons", "wall_height"}
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown)[0]}` in {source}; valid keys: "
                          "format_version, frame_id, segments, beacons, wall_height")
    try:
        seg = np.array(data["segments"], dtype=float).reshape(-1, 4)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"`segments` in {source} must be a list of [x0, y0, x1, y1]") from err
    beacons = []
    for i, b in enumerate(data.get("beacons") or []):
        try:
            beacons.append([float(b["x"]), float(b["y"]), float(b.get("radius", 0.05))])
        except (TypeError, KeyError, ValueError) as err:
            raise ConfigError(f"`beacons[{i}]` in {source} must be {{x, y, radius}}") from err
    return World(seg, np.array(beacons, float).reshape(-1, 3), str(data.get("frame_id", "world")),
                 float(data.get("wall_height", 0.0)))


def read_world(path: Path) -> World:
    """Read a world.yaml."""
    return world_from_dict(read_yaml(path), str(path))


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario YAML file (world + runs)."""
    if name_or_path in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[name_or_path]()
    path = Path(name_or_path)
    if not path.exists():
        raise ConfigError(f"unknown scenario {name_or_path!r}: not a file and not one of "
                          f"{', '.join(BUILTIN_SCENARIOS)}")
    data = read_yaml(path)
    if not isinstance(data, dict) or "world" not in data or "runs" not in data:
        raise ConfigError(f"scenario file {path} needs `world` (mapping or world file) and `runs`")
    w = data["world"]
    world = read_world(path.parent / w) if isinstance(w, str) else world_from_dict(w, str(path))
    runs = []
    for i, r in enumerate(data["runs"] or []):
        where = f"`runs[{i}]` in {path}"
        try:
            kid = r.get("kidnap")
            runs.append(RunPlan(
                start=tuple(float(v) for v in r["start"]),
                waypoints=tuple((float(p[0]), float(p[1])) for p in r["waypoints"]),
                final_heading=None if r.get("final_heading") is None else float(
                    r["final_heading"]),
                controller=str(r.get("controller", "truth")),
                kidnap=None if kid is None else Kidnap(int(kid["after_waypoint"]),
                                                       tuple(float(v) for v in kid["to"])),
                label=str(r.get("label", "")),
            ))
        except (TypeError, KeyError, ValueError) as err:
            raise ConfigError(f"{where} needs start [x, y, theta] and waypoints [[x, y], ...] "
                              f"({err})") from err
        if runs[-1].controller not in ("truth", "odometry") or len(runs[-1].start) != 3:
            raise ConfigError(f"{where}: controller must be truth or odometry, start 3 values")
    if not runs:
        raise ConfigError(f"scenario file {path} has no runs")
    sensor = "lidar3d" if world.wall_height > 0 else "laser"
    return Scenario(path.stem, world, tuple(runs), sensor=sensor)
