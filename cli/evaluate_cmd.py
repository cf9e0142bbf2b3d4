"""`loctool evaluate EST --ref REF -o OUT`: APE and RPE against a reference, as evo computes
them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from loctool.formats.evaluation import read_covariances, read_pose_track
from loctool.formats.trajectory import read_relations
from loctool.pipeline.errors import UsageError
from loctool.pipeline.evaluate import evaluate as run_evaluate
from loctool.pipeline.stages import EvaluateStage

from .common import resolve_config, run_folder, stage_options, write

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
def evaluate(est_path: Path, ref_path: Path | None, relations_path: Path | None,
             est_format: str, ref_format: str, est_times: Path | None, ref_times: Path | None,
             topic: str | None, ref_topic: str | None, est_tf: tuple[str, str] | None,
             ref_tf: tuple[str, str] | None, cov_path: Path | None, align_mode: str | None,
             max_diff: float | None, offset: float | None, delta: float | None,
             delta_unit: str | None, keep_duplicate_stamps: bool, configs: tuple[Path, ...],
             overrides: tuple[str, ...], out: Path, seed: int, force: bool) -> None:
    """APE and RPE of EST against --ref (TUM, KITTI with optional times files, EuRoC CSV):
    evo's association, alignment and statistics; and/or the relations metric of EST against
    --relations. OUT gets metrics.json, errors.csv (per associated pose) and evaluate.png."""
    if ref_path is None and relations_path is None:
        raise UsageError("evaluate needs --ref REF, --relations FILE, or both")
    shorthands: dict[str, Any] = {"align": align_mode, "max_diff": max_diff, "offset": offset,
                                  "rpe_delta": delta, "rpe_delta_unit": delta_unit}
    extra = tuple(f"evaluate.{k}={v}" for k, v in shorthands.items() if v is not None)
    cfg = resolve_config(EvaluateStage, configs, overrides + extra).evaluate
    inputs = [p for p in (est_path, ref_path, relations_path, est_times, ref_times, cov_path)
              if p]
    with run_folder(out, "evaluate", cfg, inputs=inputs, seed=seed, force=force) as rf:
        est = read_pose_track(est_path, est_format, est_times, topic, est_tf,
                              keep_duplicate_stamps)
        relations = read_relations(relations_path) if relations_path is not None else None
        ref = None if ref_path is None else read_pose_track(
            ref_path, ref_format, ref_times, ref_topic, ref_tf, keep_duplicate_stamps)
        cov = None if ref is None else read_covariances(cov_path, est_path, len(est.poses))
        write(rf, run_evaluate(est, ref, cfg, relations, cov))
