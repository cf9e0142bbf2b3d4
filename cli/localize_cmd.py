"""`loctool localize LOG --method METHOD --map MAP -o OUT`: the methods come from the
registry (`loctool.pipeline.methods.METHODS`): choices, help and map-kind errors."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from loctool.formats import ReadOptions, load_dataset
from loctool.formats.dataset import read_string_topic
from loctool.formats.mapio import read_map
from loctool.formats.maps import map_kind, read_beacon_map
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.localization import LocalizeRequest
from loctool.pipeline.methods import METHODS
from loctool.pipeline.methods import localize as run_localize
from loctool.pipeline.stages import LocalizeStage

from .common import progress, resolve_config, run_folder, stage_options, write

METHOD_HELP = "; ".join(f"{m.name}: {m.help}" for m in METHODS.values()) + "."


def _parse_pose(text: str | None) -> tuple[float, float, float] | None:
    if text in (None, "triangulation"):
        return None
    try:
        x, y, th = (float(v) for v in str(text).split(","))
    except ValueError as err:
        raise UsageError(f"--initial-pose {text!r} must be x,y,theta (m, m, rad)") from err
    return x, y, th


def _snapshot_times(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise UsageError(f"--snapshots {text!r} must be comma-separated seconds") from err


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--method", type=click.Choice(list(METHODS)), required=True, help=METHOD_HELP)
@click.option("--map", "map_path", required=True, type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="The map: map_lines.yaml (ekf; grid and mcl rasterise "
              "it), a beacon map or world.yaml (triangulation, ekf), a map_server map.yaml or "
              "world.yaml (grid, mcl), a topological map (topological). The kind is "
              "recognised from the file's keys.")
@click.option("--initial-pose", "initial_pose", default=None, metavar="X,Y,THETA",
              help="Initial pose in the map frame (m, m, rad), or `triangulation` (a "
                   "three-beacon fix from --beacons seeds the filter).")
@click.option("--beacons", "beacons_path", default=None, type=click.Path(
              exists=True, dir_okay=False, path_type=Path),
              help="Beacon map (or world file) for --initial-pose triangulation.")
@click.option("--snapshots", default="0,5,20", metavar="T1,T2,...",
              help="grid, mcl: belief_*.png at these times (s from the first scan).")
@click.option("--strict", is_flag=True, help="Exit 1 when the run did not localize the robot "
              "(metrics.json's localized: false; the run folder is written all the same).")
@stage_options
def localize(log_path: Path, method: str, map_path: Path, initial_pose: str | None,
             beacons_path: Path | None, snapshots: str, strict: bool, configs: tuple[Path, ...],
             overrides: tuple[str, ...], out: Path, seed: int, force: bool) -> None:
    """Localize the robot of LOG in a map.

    ekf and triangulation start from a known pose (--initial-pose, the config, or the first
    ground-truth pose); grid and mcl start from an unknown pose (global localization)
    unless --initial-pose is given; topological starts uniform over the nodes. Every run
    says in metrics.json whether it localized the robot (localized, localized_reason) and
    warns when not; --strict makes that exit 1."""
    cfg = resolve_config(LocalizeStage, configs, overrides)
    fix = initial_pose == "triangulation"
    if fix and beacons_path is None:
        raise UsageError("--initial-pose triangulation needs --beacons BEACONS.yaml")
    pose, snaps = _parse_pose(initial_pose), _snapshot_times(snapshots)
    opts = ReadOptions(cfg.ingest, cfg.robot)
    inputs = [log_path, map_path] + ([beacons_path] if beacons_path else [])
    with run_folder(out, "localize", cfg, inputs=inputs, seed=seed, force=force) as rf:
        kind = map_kind(map_path)
        METHODS[method].check_map(kind, str(map_path))   # before the map and log are read
        req = LocalizeRequest(
            load_dataset(log_path, opts), read_map(map_path, kind), pose,
            read_beacon_map(beacons_path) if fix and beacons_path else None, snaps,
            lambda topic: read_string_topic(log_path, topic, opts))
        res = run_localize(req, method, cfg, np.random.default_rng(seed), progress)
        write(rf, res)
    if strict and not res.metrics["localized"]:
        raise DataError(f"{log_path}: {method} did not localize the robot in {map_path} "
                        f"({res.metrics['localized_reason']}); results in {out} (--strict)")
