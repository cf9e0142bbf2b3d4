"""`loctool calibrate square-path` and `loctool calibrate odometry`."""

from __future__ import annotations

import math
from pathlib import Path

import click
import numpy as np
import yaml
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.config import read_yaml, short_repr
from loctool.formats.plots import plot_square_path
from loctool.pipeline.calibration import (
    CalibrationRun,
    calibrate_odometry,
    square_path_error,
    umbmark,
    unidirectional,
)
from loctool.pipeline.errors import ConfigError, DataError
from loctool.pipeline.geometry import wrap_angle
from loctool.pipeline.odometry import integrate, wheel_increments
from loctool.pipeline.stages import CalibrateStage
from loctool.pipeline.streams import interpolate_poses
from scipy.spatial.transform import Rotation

from .common import echo, log, resolve_config, run_folder, stage_options

MEASURE_KEYS = {"square_side", "wheelbase", "wheel_diameter", "cw", "ccw"}


@click.group()
def calibrate() -> None:
    """Odometry calibration: UMBmark square path, or least squares against ground truth."""


def _expand(inputs: tuple[Path, ...]) -> list[Path]:
    """Logs, and folders written by `loctool simulate` (their run_*/ logs)."""
    out = []
    for p in inputs:
        runs = sorted(p.glob("run_*")) if p.is_dir() else []
        if runs:
            for r in runs:
                logs = [q for q in r.iterdir() if q.name.startswith("log")]
                if logs:
                    out.append(logs[0])
        else:
            out.append(p)
    return out


def _direction(log_path: Path, ds) -> str:
    truth = log_path.parent / "truth.yaml"
    if truth.is_file():
        d = (yaml.safe_load(truth.read_text()) or {}).get("direction")
        if d in ("cw", "ccw"):
            return d
    odo = ds.require("odometry")
    yaw = Rotation.from_quat(np.array(odo["orientation"])).as_euler("ZYX")[:, 0]
    return "ccw" if np.sum(wrap_angle(np.diff(yaw))) > 0 else "cw"


def _errors_from_logs(logs: list[Path], cfg) -> tuple[list, list]:
    cw, ccw = [], []
    for p in logs:
        ds = load_dataset(p, ReadOptions(cfg.ingest, cfg.robot))
        gt = ds.require("ground_truth", " (UMBmark from logs needs the absolute position)")
        odo = ds.get("odometry")
        if odo is not None:
            final = np.array(odo["position"][-1, :2])
        else:
            w = ds.require("wheels")
            final = integrate(wheel_increments(np.array(w.stamps), np.array(w["position"]),
                                               cfg.robot)).poses[-1, :2]
        yaw0 = Rotation.from_quat(np.array(gt["orientation"][0])).as_euler("ZYX")[0]
        e = square_path_error(np.array(gt["position"])[:, :2], yaw0, final)
        d = _direction(p, ds)
        (cw if d == "cw" else ccw).append(e)
        log.info("%s: %s run, return error (%.4f, %.4f) m", p, d, e[0], e[1])
    return cw, ccw


def _positive(data: dict, key: str, default: float, path: Path) -> float:
    """A finite length > 0 from the measurement file (the default when absent)."""
    value = data.get(key, default)
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{path}: `{key}` must be a length in m, got {short_repr(value)}"
                          ) from err
    if not (math.isfinite(out) and out > 0):
        raise ConfigError(f"{path}: `{key}` must be a finite length > 0 m, got "
                          f"{short_repr(value)}")
    return out


def _errors(data: dict, key: str, side: float, path: Path) -> list[list[float]]:
    """The return-position errors [ex, ey] of one direction: finite, and smaller than the
    square's side (UMBmark's geometry assumes small errors; 1e300 is a typo)."""
    rows = data.get(key) or []
    if not isinstance(rows, list):
        raise ConfigError(f"{path}: `{key}` must be a list of [ex, ey] in m, got "
                          f"{short_repr(rows)}")
    out = []
    for i, e in enumerate(rows):
        try:
            ex, ey = (float(v) for v in e)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{path}: `{key}[{i}]`: each error must be [ex, ey] in m, got "
                              f"{short_repr(e)}") from err
        if not (math.isfinite(ex) and math.isfinite(ey)):
            raise ConfigError(f"{path}: `{key}[{i}]` must be finite, got {short_repr(e)}")
        if math.hypot(ex, ey) >= side:
            raise ConfigError(f"{path}: `{key}[{i}]` = {short_repr(e)} m is not smaller than "
                              f"the square's side ({side:g} m); check the units (m) and "
                              "square_side")
        out.append([ex, ey])
    return out


def _measurements(path: Path, cfg) -> tuple[float, float, float, list, list]:
    """square_side, wheelbase, wheel_diameter and the cw, ccw errors of a tape file."""
    data = read_yaml(path)
    if not isinstance(data, dict) or not {"square_side", "cw", "ccw"} & set(data):
        raise ConfigError(f"{path} must have square_side, wheelbase, wheel_diameter, cw and "
                          "ccw (lists of [ex, ey] in m)")
    unknown = set(data) - MEASURE_KEYS
    if unknown:
        raise ConfigError(f"unknown key `{sorted(unknown, key=str)[0]}` in {path}; valid "
                          f"keys: {', '.join(sorted(MEASURE_KEYS))}")
    L = _positive(data, "square_side", cfg.calibrate.square_side, path)
    b = _positive(data, "wheelbase", cfg.robot.wheelbase, path)
    D = _positive(data, "wheel_diameter", 0.5 * (cfg.robot.wheel_diameter_left
                                                 + cfg.robot.wheel_diameter_right), path)
    return L, b, D, _errors(data, "cw", L, path), _errors(data, "ccw", L, path)


@calibrate.command("square-path")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@stage_options
def square_path(inputs, configs, overrides, out, seed, force) -> None:
    """Borenstein's UMBmark from a YAML of measured return errors, or from logs of the runs.

    INPUTS: one measurement YAML (square_side, wheelbase, wheel_diameter, cw, ccw), or logs
    and `loctool simulate square-path` folders (errors computed from their ground truth).
    """
    cfg = resolve_config(CalibrateStage, configs, overrides)
    measured = len(inputs) == 1 and inputs[0].suffix in (".yaml", ".yml")
    with run_folder(out, "calibrate-square-path", cfg, inputs=list(inputs), seed=seed,
                    force=force) as rf:
        if measured:
            L, b, D, cw, ccw = _measurements(inputs[0], cfg)
        else:
            L = cfg.calibrate.square_side
            b = cfg.robot.wheelbase
            D = 0.5 * (cfg.robot.wheel_diameter_left + cfg.robot.wheel_diameter_right)
            cw, ccw = _errors_from_logs(_expand(inputs), cfg)
        cw_a, ccw_a = np.array(cw).reshape(-1, 2), np.array(ccw).reshape(-1, 2)
        if len(cw_a) == 0 or len(ccw_a) == 0:
            one = cw_a if len(cw_a) else ccw_a
            if len(one) == 0:
                raise DataError("no square-path runs in the input")
            u = unidirectional(one)
            log.warning("unidirectional experiment: a wheel-diameter error and a wheelbase "
                        "error can cancel in one direction (both shift the return position "
                        "along the same line), so the two cannot be told apart; drive both "
                        "directions to calibrate. Reporting the return error only.")
            rf.metrics.update(direction="cw" if len(cw_a) else "ccw", runs=len(one),
                              centroid_m=u["centroid"], r_cg_m=u["r_cg"], calibrated=False)
            plot_square_path(rf.path("square_path.png"), cw_a, ccw_a,
                             u["centroid"] if len(cw_a) else None,
                             u["centroid"] if len(ccw_a) else None, "UMBmark (unidirectional)")
            echo(f"unidirectional: return error centroid {np.round(u['centroid'], 4)} m, "
                 "no calibration (see the warning)")
            return
        u = umbmark(L, b, D, cw_a, ccw_a, refine=cfg.calibrate.umbmark_refine)
        frag = {"robot": {"wheel_diameter_left": u.wheel_diameter_left,
                          "wheel_diameter_right": u.wheel_diameter_right,
                          "wheelbase": u.wheelbase}}
        rf.path("calibration.yaml").write_text(
            "# loctool calibrate square-path: apply with --config calibration.yaml\n"
            + yaml.safe_dump(frag, sort_keys=False))
        rf.metrics.update(
            E_d=u.E_d, E_b=u.E_b, E_d_x=u.E_d_x, E_d_y=u.E_d_y, E_b_x=u.E_b_x, E_b_y=u.E_b_y,
            E_d_formula=u.E_d_formula, E_b_formula=u.E_b_formula, refined=u.refined,
            alpha_x_rad=u.alpha_x, beta_x_rad=u.beta_x, alpha_y_rad=u.alpha_y,
            beta_y_rad=u.beta_y, centroid_cw_m=u.centroid_cw, centroid_ccw_m=u.centroid_ccw,
            r_cg_cw_m=u.r_cg_cw, r_cg_ccw_m=u.r_cg_ccw, e_max_syst_m=u.e_max_syst,
            e_max_syst_predicted_after_m=u.e_max_syst_predicted_after,
            runs_cw=len(cw_a), runs_ccw=len(ccw_a), square_side_m=L, calibrated=True,
            wheel_diameter_left_m=u.wheel_diameter_left,
            wheel_diameter_right_m=u.wheel_diameter_right, wheelbase_m=u.wheelbase)
        plot_square_path(rf.path("square_path.png"), cw_a, ccw_a, u.centroid_cw, u.centroid_ccw,
                         f"UMBmark: E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}\n"
                         f"E_max,syst = {1000 * u.e_max_syst:.1f} mm")
    echo(f"E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}; E_max,syst {1000 * u.e_max_syst:.1f} mm → "
         f"{1000 * u.e_max_syst_predicted_after:.1f} mm predicted; {out}/calibration.yaml")


@calibrate.command("odometry")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True, path_type=Path))
@stage_options
def odometry_cal(logs, configs, overrides, out, seed, force) -> None:
    """Least-squares wheel diameters, wheelbase, k_r and k_l from logs with ground truth."""
    cfg = resolve_config(CalibrateStage, configs, overrides)
    paths = _expand(logs)
    with run_folder(out, "calibrate-odometry", cfg, inputs=paths, seed=seed, force=force) as rf:
        runs = []
        for p in paths:
            ds = load_dataset(p, ReadOptions(cfg.ingest, cfg.robot))
            w = ds.require("wheels", " (calibrate odometry needs wheel encoders)")
            gt = ds.require("ground_truth", " (calibrate odometry needs ground truth)")
            a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                                  np.array(gt["orientation"]), np.array(w.stamps),
                                  int(cfg.calibrate.max_diff_s * 1e9 * 20))
            ok = a.valid
            if ok.sum() < 10:
                raise DataError(f"{p}: wheel encoders and ground truth do not overlap in time")
            yaw = Rotation.from_quat(a.orientation[ok]).as_euler("ZYX")[:, 0]
            truth = np.column_stack([a.position[ok, :2], yaw])
            runs.append(CalibrationRun(np.array(w.stamps)[ok], np.array(w["position"])[ok],
                                       truth))
        c = calibrate_odometry(runs, cfg.robot, cfg.calibrate.window_m)
        frag = {"robot": {"wheel_diameter_left": c.wheel_diameter_left,
                          "wheel_diameter_right": c.wheel_diameter_right,
                          "wheelbase": c.wheelbase, "k_r": c.k_r, "k_l": c.k_l}}
        rf.path("calibration.yaml").write_text(
            "# loctool calibrate odometry: apply with --config calibration.yaml\n"
            + yaml.safe_dump(frag, sort_keys=False))
        rf.metrics.update(
            wheel_diameter_left_m=c.wheel_diameter_left,
            wheel_diameter_right_m=c.wheel_diameter_right, wheelbase_m=c.wheelbase,
            k_r_m=c.k_r, k_l_m=c.k_l, std={f"{k}_m": v for k, v in c.std.items()},
            windows=c.windows, residual_rms=c.residual_rms, logs=len(paths))
    echo(f"D_L {c.wheel_diameter_left:.6f} m, D_R {c.wheel_diameter_right:.6f} m, "
         f"b {c.wheelbase:.6f} m, k_r {c.k_r:.3g} m, k_l {c.k_l:.3g} m; {out}/calibration.yaml")
