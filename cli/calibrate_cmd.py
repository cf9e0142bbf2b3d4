"""`loctool calibrate square-path` and `loctool calibrate odometry`."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import click

from loctool.formats import ReadOptions, load_dataset
from loctool.formats.calibration import read_square_path_tape, simulated_logs, truth_direction
from loctool.formats.mapio import read_map
from loctool.formats.trajectory import read_tum
from loctool.pipeline.calibration import (
    CalibrationLog,
    Reference,
    calibrate_laser,
    calibrate_odometry,
    calibrate_square_path,
    nominal_square,
    square_runs_from_logs,
)
from loctool.pipeline.errors import UsageError
from loctool.pipeline.stages import CalibrateStage

from .common import progress, resolve_config, run_folder, stage_options, write


@click.group()
def calibrate() -> None:
    """Odometry calibration (UMBmark square path, or least squares against ground truth or a
    reference trajectory) and the laser's range noise."""


def _logs(paths: list[Path], cfg: CalibrateStage, directions: bool = False
          ) -> Iterator[CalibrationLog]:
    """Each log read as it is needed (with ``directions``: and the square-path direction
    its truth.yaml records)."""
    for p in paths:
        yield CalibrationLog(str(p), load_dataset(p, ReadOptions(cfg.ingest, cfg.robot)),
                             truth_direction(p) if directions else None)


@calibrate.command("square-path")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@stage_options
def square_path(inputs: tuple[Path, ...], configs: tuple[Path, ...],
                overrides: tuple[str, ...], out: Path, seed: int, force: bool) -> None:
    """Borenstein's UMBmark from a YAML of measured return errors, or from logs of the runs.

    INPUTS: one measurement YAML (square_side, wheelbase, wheel_diameter, cw, ccw), or logs
    and `loctool simulate square-path` folders (errors computed from their ground truth).
    """
    cfg = resolve_config(CalibrateStage, configs, overrides)
    nominal = nominal_square(cfg.calibrate, cfg.robot)
    measured = len(inputs) == 1 and inputs[0].suffix in (".yaml", ".yml")
    with run_folder(out, "calibrate-square-path", cfg, inputs=list(inputs), seed=seed,
                    force=force) as rf:
        if measured:
            runs = read_square_path_tape(inputs[0], nominal)
        else:
            paths = simulated_logs(inputs)
            runs = square_runs_from_logs(_logs(paths, cfg, directions=True), nominal,
                                         cfg.robot, len(paths), progress)
        write(rf, calibrate_square_path(runs, cfg.calibrate))


@calibrate.command("odometry")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@click.option("--reference", "references", multiple=True, type=click.Path(
              exists=True, dir_okay=False, path_type=Path), metavar="TRAJ.tum",
              help="A reference trajectory (TUM) of base_link for each log, in order, instead "
                   "of the logs' ground truth: e.g. build-map's trajectory.tum of the log, "
                   "made with the same config. The laser's mounting is fitted too.")
@stage_options
def odometry_cal(logs: tuple[Path, ...], references: tuple[Path, ...],
                 configs: tuple[Path, ...], overrides: tuple[str, ...], out: Path, seed: int,
                 force: bool) -> None:
    """Least-squares wheel diameters, wheelbase, k_r and k_l from logs with ground truth,
    or from any odometry (wheels, poses, twists) against --reference trajectories."""
    cfg = resolve_config(CalibrateStage, configs, overrides)
    paths = simulated_logs(logs)
    if references and len(references) != len(paths):
        raise UsageError(f"--reference is given {len(references)} time(s) for {len(paths)} "
                         "log(s): give one reference trajectory per log, in the logs' order")
    refs = [Reference(*read_tum(p)) for p in references] if references else None
    with run_folder(out, "calibrate-odometry", cfg, inputs=paths + list(references),
                    seed=seed, force=force) as rf:
        write(rf, calibrate_odometry(_logs(paths, cfg), cfg.calibrate, cfg.robot, len(paths),
                                     progress, refs))


@calibrate.command("laser")
@click.argument("log_path", metavar="LOG", type=click.Path(exists=True, path_type=Path))
@click.option("--map", "map_path", required=True, type=click.Path(
              exists=True, dir_okay=False, path_type=Path),
              help="The map the residuals are taken against: a world file (exact ray "
                   "casting) or a map_server map.yaml (e.g. build-map's of the log).")
@click.option("--reference", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              metavar="TRAJ.tum", help="The poses of base_link (TUM) at which the scans are "
              "compared with the map; default: the log's ground truth.")
@stage_options
def laser_cal(log_path: Path, map_path: Path, reference: Path | None,
              configs: tuple[Path, ...], overrides: tuple[str, ...], out: Path, seed: int,
              force: bool) -> None:
    """The laser's range noise σ_ρ from its beams' residuals against a map (calibration.yaml
    sets lines.sigma_range)."""
    cfg = resolve_config(CalibrateStage, configs, overrides)
    inputs = [log_path, map_path] + ([reference] if reference else [])
    with run_folder(out, "calibrate-laser", cfg, inputs=inputs, seed=seed, force=force) as rf:
        ref = Reference(*read_tum(reference)) if reference else None
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        write(rf, calibrate_laser(ds, read_map(map_path), cfg.robot, ref,
                                  cfg.calibrate.max_diff_s))
