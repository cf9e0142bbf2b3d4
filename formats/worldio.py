"""World files (`world.yaml`), scenario files for `loctool simulate`, and the run folders it
writes (each run's log and truth.yaml)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline import floorplans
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


FAMILY_PREFIX = "family:"


def load_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, a generated floor plan ``family:SEED`` or
    ``family:SEED:KIND`` (its default route, its robot's settings as the scenario's
    overrides), or a scenario YAML file: `world` (a mapping, a world file, or
    ``{generate: SEED, kind: KIND, size: [w, h]}``) and `runs` (a list of runs; for a
    generated world also none, its default route, or ``{count, length_m, kidnap}``)."""
    if name_or_path in BUILTIN_SCENARIOS:
        return BUILTIN_SCENARIOS[name_or_path]()
    if name_or_path.startswith(FAMILY_PREFIX):
        return _family_scenario(name_or_path)
    path = Path(name_or_path)
    if not path.exists():
        raise ConfigError(f"unknown scenario {name_or_path!r}: not a file, not "
                          f"{FAMILY_PREFIX}SEED[:KIND] and not one of "
                          f"{', '.join(BUILTIN_SCENARIOS)}")
    data = read_yaml(path)
    if isinstance(data, dict) and isinstance(data.get("world"), dict) \
            and "generate" in data["world"]:
        gen = _generated_world(data["world"], f"`world` in {path}")
        runs = _generated_runs(gen, data.get("runs"), f"`runs` in {path}")
        return Scenario(path.stem, gen.world, runs, overrides=dict(gen.overrides))
    if not isinstance(data, dict) or "world" not in data or "runs" not in data:
        raise ConfigError(f"scenario file {path} needs `world` (mapping, world file or "
                          "{generate: SEED}) and `runs`")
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


def scenario_files(name_or_path: str) -> list[Path]:
    """The files a scenario is read from (none for a built-in or generated one)."""
    if name_or_path in BUILTIN_SCENARIOS or name_or_path.startswith(FAMILY_PREFIX):
        return []
    return [Path(name_or_path)]


def _family_scenario(spec: str) -> Scenario:
    """``family:SEED[:KIND]``: the generated world's default route and settings."""
    parts = spec[len(FAMILY_PREFIX):].split(":")
    usage = (f"scenario {spec!r} must be {FAMILY_PREFIX}SEED or {FAMILY_PREFIX}SEED:KIND, "
             f"SEED a whole number >= 0 and KIND one of {', '.join(floorplans.KINDS)}")
    if len(parts) > 2 or not (parts[0].isascii() and parts[0].isdigit()):
        raise ConfigError(usage)
    kind = parts[1] if len(parts) == 2 else None
    if kind is not None and kind not in floorplans.KINDS:
        raise ConfigError(usage)
    gen = floorplans.generate(int(parts[0]), kind)
    return Scenario(gen.name, gen.world, gen.plans(1, floorplans.DEFAULT_ROUTE_M),
                    overrides=dict(gen.overrides))


_GENERATE_KEYS = ("generate", "kind", "size")


def _generated_world(w: dict, where: str) -> floorplans.GeneratedWorld:
    """A scenario's ``world: {generate: SEED, kind: KIND, size: [w, h]}``."""
    unknown = set(w) - set(_GENERATE_KEYS)
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown)[0]}` in {where}; a generated world "
                          f"has {', '.join(_GENERATE_KEYS)}")
    seed = w["generate"]
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{where}: generate must be a seed (a whole number >= 0), got "
                          f"{short_repr(seed)}")
    kind = w.get("kind")
    if kind is not None and kind not in floorplans.KINDS:
        raise ConfigError(f"{where}: kind must be one of {', '.join(floorplans.KINDS)}, got "
                          f"{short_repr(kind)}")
    size = w.get("size")
    if size is not None:
        size = tuple(_finite(_listed(size, f"{where}: size"), 2, f"{where}: size [w, h]",
                             ConfigError))
    try:
        return floorplans.generate(seed, kind, size)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err


_GENERATED_RUN_KEYS = ("count", "length_m", "kidnap")


def _generated_runs(gen: floorplans.GeneratedWorld, runs: Any, where: str
                    ) -> tuple[RunPlan, ...]:
    """A generated world's runs: the scenario's own list, none (the default route), or
    ``{count, length_m, kidnap}`` routes planned through the building."""
    if runs is None:
        return gen.plans(1, floorplans.DEFAULT_ROUTE_M)
    if isinstance(runs, list):
        plans = tuple(_run_plan(r, f"{where}[{i}]") for i, r in enumerate(runs))
        if not plans:
            raise ConfigError(f"{where} is empty; give a list of {{start, waypoints}}, "
                              "{count, length_m, kidnap}, or leave it out for the default route")
        return plans
    if not isinstance(runs, dict):
        raise ConfigError(f"{where} must be a list of runs or {{count, length_m, kidnap}}, got "
                          f"{short_repr(runs)}")
    unknown = set(runs) - set(_GENERATED_RUN_KEYS)
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown)[0]}` in {where}; generated runs have "
                          f"{', '.join(_GENERATED_RUN_KEYS)}")
    count = runs.get("count", 1)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= 1000:
        raise ConfigError(f"{where}: count must be a whole number from 1 to 1000, got "
                          f"{short_repr(count)}")
    length = _number(runs.get("length_m", floorplans.DEFAULT_ROUTE_M), f"{where}: length_m",
                     ConfigError)
    if not 0 < length <= 10_000:
        raise ConfigError(f"{where}: length_m must be > 0 and at most 10000 m, got {length:g}")
    kidnap = runs.get("kidnap", False)
    if not isinstance(kidnap, bool):
        raise ConfigError(f"{where}: kidnap must be true or false, got {short_repr(kidnap)}")
    return gen.plans(count, length, kidnap)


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
