"""`loctool evaluate EST --ref REF -o OUT`: APE and RPE against a reference, as evo computes
them."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from loctool.formats.plots import plot_evaluation
from loctool.formats.trajectory import read_relations, read_trajectory, write_errors_csv
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.evaluate import (
    align,
    ape,
    associate,
    kitti_drift,
    planar_nees,
    relations_metric,
    rpe,
    statistics,
)
from loctool.pipeline.stages import EvaluateStage

from .common import echo, log, resolve_config, run_folder, stage_options

FORMATS = click.Choice(["auto", "tum", "kitti", "euroc", "g2o"])


@click.command()
@click.argument("est_path", metavar="EST", type=click.Path(path_type=Path))
@click.option("--ref", "ref_path", type=click.Path(path_type=Path), default=None,
              help="The reference trajectory (ground truth).")
@click.option("--relations", "relations_path", type=click.Path(path_type=Path), default=None,
              help="A relations file (t1 t2 x y z roll pitch yaw): Kümmerle's metric.")
@click.option("--est-format", default="auto", type=FORMATS, show_default=True)
@click.option("--ref-format", default="auto", type=FORMATS, show_default=True)
@click.option("--est-times", type=click.Path(path_type=Path), default=None,
              help="KITTI: the estimate's stamps, one per line.")
@click.option("--ref-times", type=click.Path(path_type=Path), default=None,
              help="KITTI: the reference's stamps, one per line.")
@click.option("--topic", default=None, help="EST is a log: the estimate from this topic "
              "(PoseStamped, PoseWithCovarianceStamped, Odometry).")
@click.option("--ref-topic", default=None, help="REF is a log: the reference from this topic.")
@click.option("--tf", "est_tf", nargs=2, default=None, metavar="PARENT CHILD",
              help="EST is a log: the estimate from tf, CHILD's pose in PARENT.")
@click.option("--ref-tf", nargs=2, default=None, metavar="PARENT CHILD",
              help="REF is a log: the reference from tf.")
@click.option("--covariances", "cov_path", type=click.Path(path_type=Path), default=None,
              help="(N, 3, 3) x, y, θ covariances of EST's poses (.npy): NEES. Default: "
              "covariances.npy next to EST when it has one per pose.")
@click.option("--align", "align_mode",
              type=click.Choice(["none", "se2", "se3", "sim3", "origin"]),
              default=None, help="Shorthand for --set evaluate.align=...")
@click.option("--max-diff", type=float, default=None, help="Shorthand for evaluate.max_diff.")
@click.option("--offset", type=float, default=None, help="Shorthand for evaluate.offset.")
@click.option("--delta", type=float, default=None, help="Shorthand for evaluate.rpe_delta.")
@click.option("--delta-unit", type=click.Choice(["frames", "m"]), default=None,
              help="Shorthand for evaluate.rpe_delta_unit.")
@click.option("--keep-duplicate-stamps", is_flag=True,
              help="Keep two different poses at one stamp, as evo does (default: refused "
              "with the line).")
@stage_options
def evaluate(est_path: Path, ref_path: Path | None, relations_path: Path | None, est_format,
             ref_format, est_times, ref_times, topic, ref_topic, est_tf, ref_tf, cov_path,
             align_mode, max_diff, offset, delta, delta_unit, keep_duplicate_stamps, configs,
             overrides, out, seed, force) -> None:
    """APE and RPE of EST against --ref (TUM, KITTI with optional times files, EuRoC CSV):
    evo's association, alignment and statistics; and/or the relations metric of EST against
    --relations. OUT gets metrics.json, errors.csv (per associated pose) and evaluate.png."""
    if ref_path is None and relations_path is None:
        raise UsageError("evaluate needs --ref REF, --relations FILE, or both")
    extra = tuple(f"evaluate.{k}={v}" for k, v in (
        ("align", align_mode), ("max_diff", max_diff), ("offset", offset),
        ("rpe_delta", delta), ("rpe_delta_unit", delta_unit)) if v is not None)
    cfg = resolve_config(EvaluateStage, configs, overrides + extra).evaluate
    inputs = [p for p in (est_path, ref_path, relations_path, est_times, ref_times) if p]
    with run_folder(out, "evaluate", cfg, inputs=inputs + ([cov_path] if cov_path else []),
                    seed=seed, force=force) as rf:
        est_st, est, est_fmt = _source(est_path, est_format, est_times, topic, est_tf,
                                       keep_duplicate_stamps)
        line = ""
        if relations_path is not None:
            rel = relations_metric(est_st, est, read_relations(relations_path),
                                   cfg.relations_order)
            rf.metrics["relations"] = rel
            line = (f"relations: {rel['translation_m']['mean']:.5f} +/- "
                    f"{rel['translation_m']['std']:.5f} m, {rel['rotation_deg']['mean']:.5f} "
                    f"+/- {rel['rotation_deg']['std']:.5f} deg ({rel['relations']}); ")
            if rel["stamps_outside_trajectory"]:
                log.warning("%d relation stamps lie outside %s's time range (the nearest "
                            "end pose is used)", rel["stamps_outside_trajectory"], est_path)
        if ref_path is None:
            rf.metrics.update({"estimate": {"path": str(est_path), "format": est_fmt,
                                            "poses": len(est)}})
            echo(line + str(out))
            return
        ref_st, ref, ref_fmt = _source(ref_path, ref_format, ref_times, ref_topic, ref_tf,
                                       keep_duplicate_stamps)
        pair = associate(est_st, est, ref_st, ref, cfg.max_diff, cfg.offset)
        n_short = min(len(est), len(ref))
        if len(pair.est) < 0.5 * n_short:
            log.warning("only %d of %d poses associated within %s s", len(pair.est), n_short,
                        cfg.max_diff)
        aligned, scale = align(pair.est, pair.ref, cfg.align, cfg.align_n)
        t_err, r_err = ape(aligned, pair.ref)
        rt, rr, ri = rpe(aligned, pair.ref, cfg.rpe_delta, cfg.rpe_all_pairs,
                         cfg.rpe_delta_unit)
        rpe_t = np.full(len(t_err), np.nan)
        rpe_r = np.full(len(t_err), np.nan)
        rpe_t[ri], rpe_r[ri] = rt, np.degrees(rr)
        write_errors_csv(rf.path("errors.csv"), pair.stamps, t_err, np.degrees(r_err), rpe_t,
                         rpe_r)
        m = {"estimate": {"path": str(est_path), "format": est_fmt, "poses": len(est)},
             "reference": {"path": str(ref_path), "format": ref_fmt, "poses": len(ref)},
             "associated": int(len(pair.est)), "align": cfg.align, "scale": scale,
             "ape_translation_m": statistics(t_err),
             "ape_rotation_deg": statistics(np.degrees(r_err)),
             "rpe_delta": cfg.rpe_delta, "rpe_delta_unit": cfg.rpe_delta_unit,
             "rpe_translation_m": statistics(rt),
             "rpe_rotation_deg": statistics(np.degrees(rr))}
        m["ate_rmse_m"] = m["ape_translation_m"]["rmse"]
        cov = _covariances(cov_path, est_path, len(est))
        if cov is not None:
            m["consistency"] = planar_nees(aligned, pair.ref, cov[pair.est_index])
        drift = kitti_drift(aligned, pair.ref)
        if drift is not None:
            m["kitti_drift"] = drift
        rf.metrics.update(m)
        plot_evaluation(rf.path("evaluate.png"), aligned[:, :3, 3], pair.ref[:, :3, 3],
                        pair.stamps, t_err, f"{est_path.name} vs {ref_path.name}")
    echo(line + f"{len(pair.est)} poses associated; APE RMSE {m['ate_rmse_m']:.6g} m, RPE RMSE "
         f"{m['rpe_translation_m']['rmse']:.6g} m / {cfg.rpe_delta:g} {cfg.rpe_delta_unit}; "
         f"{out}")


def _source(path: Path, fmt: str, times, topic: str | None, tf,
            keep_duplicates: bool = False) -> tuple:
    """A trajectory file, or a log's topic or tf edge: (stamps s, poses 4 × 4, origin)."""
    if topic is None and not tf:
        return read_trajectory(path, fmt, times, keep_duplicates)
    from loctool.formats import load_dataset
    from loctool.pipeline.geometry import pose_matrices
    from loctool.pipeline.streams import TfBuffer

    ds = load_dataset(path)
    if topic is not None:
        s = ds.streams.get(topic)
        if s is None or "position" not in s.columns:
            have = [t for t, x in ds.streams.items() if "position" in x.columns]
            raise DataError(f"{path}: no pose topic {topic}; pose topics: "
                            f"{', '.join(have) or 'none'}")
        stamps = np.asarray(s.stamps, np.int64)
        pos, quat = np.asarray(s["position"]), np.asarray(s["orientation"])
        origin = f"topic {topic} ({s.msgtype})"
    else:
        buf = TfBuffer(ds.streams.get("tf"), ds.frames)
        tfs = ds.streams.get("tf")
        if tfs is None:
            raise DataError(f"{path}: no tf messages; use --topic")
        stamps = np.unique(np.asarray(tfs.stamps, np.int64))
        pos, quat, ok = buf.lookup(tf[0], tf[1], stamps)
        stamps, pos, quat = stamps[ok], pos[ok], quat[ok]
        if stamps.size == 0:
            raise DataError(f"{path}: tf {tf[0]} -> {tf[1]} has no pose at any tf stamp")
        origin = f"tf {tf[0]} -> {tf[1]}"
    stamps, pos, quat = _usable_poses(path, origin, stamps, pos, quat)
    return stamps / 1e9, pose_matrices(pos, quat), origin


def _usable_poses(path: Path, origin: str, stamps: np.ndarray, pos: np.ndarray,
                  quat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A log's poses without those holding NaN/inf or a zero quaternion (a message cannot
    be fixed by hand as a file's line can: they are left out, with a warning)."""
    pos, quat = np.asarray(pos, float), np.asarray(quat, float)
    ok = (np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1)
          & (np.linalg.norm(np.nan_to_num(quat), axis=1) > 1e-9))
    if not ok.any():
        raise DataError(f"{path}: no pose of {origin} is finite with a nonzero quaternion")
    if not ok.all():
        log.warning("%s: %d of %d poses of %s hold NaN/inf or a zero quaternion and are left "
                    "out", path, int((~ok).sum()), len(ok), origin)
    return stamps[ok], pos[ok], quat[ok]


def _covariances(cov_path: Path | None, est_path: Path, n: int):
    """The estimate's (n, 3, 3) covariances: the given file, or covariances.npy beside it."""
    path = cov_path or est_path.parent / "covariances.npy"
    if cov_path is None and not path.is_file():
        return None
    try:
        C = np.load(path)
    except (OSError, ValueError, EOFError) as err:
        raise DataError(f"cannot read covariances {path}: {err}") from err
    if not isinstance(C, np.ndarray):           # an .npz archive
        raise DataError(f"{path}: covariances must be one .npy array of shape (n, 3, 3)")
    if C.shape != (n, 3, 3):
        if cov_path is None:
            return None
        raise DataError(f"{path}: covariances of shape {C.shape}; the estimate has {n} "
                        "poses, so (n, 3, 3) x, y, θ covariances are needed")
    try:
        _check_covariances(path, np.asarray(C, float))
    except DataError as err:
        if cov_path is not None:
            raise
        log.warning("%s; no NEES computed", err)    # found beside EST, not asked for
        return None
    return C


def _check_covariances(path: Path, C: np.ndarray) -> None:
    """Covariances must be finite, symmetric and positive semi-definite (a singular one,
    such as a dead-reckoning start known exactly, is left out of the NEES)."""
    finite = np.isfinite(C).all(axis=(1, 2))
    if not finite.all():
        raise DataError(f"{path}: covariance {int(np.argmax(~finite))} holds NaN or inf; "
                        "NEES needs finite covariances")
    scale = np.maximum(np.abs(C).max(axis=(1, 2)), 1e-300)
    asym = np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale
    if asym.any():
        raise DataError(f"{path}: covariance {int(np.argmax(asym))} is not symmetric")
    psd = np.linalg.eigvalsh(C).min(axis=1) >= -1e-9 * scale
    if not psd.all():
        raise DataError(f"{path}: covariance {int(np.argmax(~psd))} is not positive "
                        "semi-definite (a negative variance); fix the file or drop "
                        "--covariances")
