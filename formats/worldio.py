"""World files (`world.yaml`), scenario files for `loctool simulate`, and the run folders it
writes (each run's log and truth.yaml)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline.errors import ConfigError, FormatError, LoctoolError
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import SimulatedRun
from loctool.pipeline.worlds import (
    BUILTIN_SCENARIOS,
    WORLD_FORMAT_VERSION,
    Kidnap,
    RunPlan,
    Scenario,
    World,
)

from .config import read_yaml, short_repr
from .logwriter import LOG_NAMES, LogFormat, LogWriter
from .rosmsg import record_msg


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


def write_simulated_run(folder: Path, fmt: LogFormat, run: SimulatedRun, robot: RobotProfile,
                        compression: str = "none") -> None:
    """A simulated run's folder: its log (``fmt``: mcap, ros1, ros2, ros2-mcap; MCAP chunks
    compressed as ``compression``) and truth.yaml."""
    folder.mkdir()
    path = folder / LOG_NAMES[fmt]
    with LogWriter(path, fmt, compression if fmt == "mcap" else "none") as w:
        for stamp, topic, rec, static in run.records:
            msg = record_msg(w.typestore, rec, robot.left_wheel_joint, robot.right_wheel_joint)
            w.write(topic, stamp, msg, latching=static)
    (folder / "truth.yaml").write_text(yaml.safe_dump(run.truth, sort_keys=False))


def _finite(values: Any, n: int | None, where: str, error: type[LoctoolError]) -> list[float]:
    """``values`` as a list of finite numbers (exactly ``n`` of them when given)."""
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError) as err:
        raise error(f"{where} must be a list of numbers, got {short_repr(values)}") from err
    if n is not None and len(out) != n:
        raise error(f"{where} must have {n} values, got {len(out)}")
    if not all(map(math.isfinite, out)):
        raise error(f"{where} must be finite numbers, got {short_repr(values)}")
    return out


def _number(value: Any, where: str, error: type[LoctoolError]) -> float:
    """``value`` as one finite number."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise error(f"{where} must be a number, got {short_repr(value)}") from err
    if not math.isfinite(out):
        raise error(f"{where} must be a finite number, got {short_repr(value)}")
    return out


def world_from_dict(data: Any, source: str, error: type[LoctoolError] = ConfigError) -> World:
    """Parse a world mapping (world.yaml or a scenario's `world:`); problems are raised as
    ``error`` (a ConfigError for a scenario, a FormatError for a map file)."""
    if not isinstance(data, dict) or "segments" not in data:
        raise error(f"{source}: a world needs a `segments` list of [x0, y0, x1, y1]")
    unknown = set(data) - {"format_version", "frame_id", "segments", "beacons", "wall_height"}
    if unknown:
        raise error(f"unknown key `{sorted(unknown)[0]}` in {source}; valid keys: "
                    "format_version, frame_id, segments, beacons, wall_height")
    segs = data["segments"] or []
    if not isinstance(segs, list):
        raise error(f"`segments` in {source} must be a list of [x0, y0, x1, y1], got "
                    f"{short_repr(segs)}")
    seg = np.array([_finite(s_, 4, f"`segments[{i}]` in {source}", error)
                    for i, s_ in enumerate(segs)], float).reshape(-1, 4)
    beacons = []
    for i, b in enumerate(data.get("beacons") or []):
        where = f"`beacons[{i}]` in {source}"
        if not isinstance(b, dict) or "x" not in b or "y" not in b:
            raise error(f"{where} must be {{x, y, radius}}, got {short_repr(b)}")
        x, y, radius = _finite([b["x"], b["y"], b.get("radius", 0.05)], 3, where, error)
        if radius < 0:
            raise error(f"{where}: radius must be >= 0, got {radius}")
        beacons.append([x, y, radius])
    height = _number(data.get("wall_height", 0.0), f"`wall_height` in {source}", error)
    if height < 0:
        raise error(f"`wall_height` in {source} must be >= 0 (0: a 2D world), got {height}")
    return World(seg, np.array(beacons, float).reshape(-1, 3), str(data.get("frame_id", "world")),
                 height)


def read_world(path: Path, error: type[LoctoolError] = FormatError) -> World:
    """Read a world.yaml (as a map: its problems are FormatErrors, exit 1)."""
    return world_from_dict(read_yaml(path), str(path), error)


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
    world = (read_world(path.parent / w, ConfigError) if isinstance(w, str)
             else world_from_dict(w, str(path)))
    plans = data["runs"] or []
    if not isinstance(plans, list):
        raise ConfigError(f"`runs` in {path} must be a list of runs ({{start, waypoints}}), got "
                          f"{short_repr(plans)}")
    runs = tuple(_run_plan(r, f"`runs[{i}]` in {path}") for i, r in enumerate(plans))
    if not runs:
        raise ConfigError(f"scenario file {path} has no runs; give `runs` a list of "
                          "{start, waypoints}")
    sensor = "lidar3d" if world.wall_height > 0 else "laser"
    return Scenario(path.stem, world, runs, sensor=sensor)


_RUN_KEYS = {"start", "waypoints", "final_heading", "controller", "kidnap", "label"}


def _run_plan(r: Any, where: str) -> RunPlan:
    """One run of a scenario file, every number finite and every list its length."""
    if not isinstance(r, dict) or "start" not in r or "waypoints" not in r:
        raise ConfigError(f"{where} needs start [x, y, theta] and waypoints [[x, y], ...], got "
                          f"{short_repr(r)}")
    unknown = set(r) - _RUN_KEYS
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown)[0]}` in {where}; valid keys: "
                          f"{', '.join(sorted(_RUN_KEYS))}")
    start = _finite(_listed(r["start"], f"{where}: start"), 3, f"{where}: start", ConfigError)
    wps = _listed(r["waypoints"], f"{where}: waypoints")
    if not wps:
        raise ConfigError(f"{where}: waypoints is empty; give at least one [x, y]")
    waypoints = tuple(tuple(_finite(_listed(p, f"{where}: waypoints[{k}]"), 2,
                                    f"{where}: waypoints[{k}]", ConfigError))
                      for k, p in enumerate(wps))
    final = r.get("final_heading")
    if final is not None:
        final = _number(final, f"{where}: final_heading", ConfigError)
    controller = r.get("controller", "truth")
    if controller not in ("truth", "odometry"):
        raise ConfigError(f"{where}: controller must be truth or odometry, got "
                          f"{short_repr(controller)}")
    return RunPlan(start=tuple(start), waypoints=waypoints,  # type: ignore[arg-type]
                   final_heading=final, controller=controller,
                   kidnap=_kidnap(r.get("kidnap"), len(waypoints), where),
                   label=str(r.get("label", "")))


def _listed(value: Any, where: str) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where} must be a list, got {short_repr(value)}")
    return list(value)


def _kidnap(kid: Any, n_waypoints: int, where: str) -> Kidnap | None:
    """A run's kidnapping: after an existing waypoint, to a finite (x, y, theta)."""
    if kid is None:
        return None
    if not isinstance(kid, dict) or "after_waypoint" not in kid or "to" not in kid:
        raise ConfigError(f"{where}: kidnap needs after_waypoint and to [x, y, theta], got "
                          f"{short_repr(kid)}")
    after = kid["after_waypoint"]
    if isinstance(after, bool) or not isinstance(after, int) or not 0 <= after < n_waypoints:
        raise ConfigError(f"{where}: kidnap.after_waypoint must be the index of one of the "
                          f"run's waypoints (0 to {n_waypoints - 1}), got {short_repr(after)}")
    to = _finite(_listed(kid["to"], f"{where}: kidnap.to"), 3, f"{where}: kidnap.to",
                 ConfigError)
    return Kidnap(after, tuple(to))  # type: ignore[arg-type]
