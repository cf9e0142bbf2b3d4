"""`loctool lines LOG -o OUT`."""

from __future__ import annotations

import time
from pathlib import Path

import click
import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.plots import plot_lines
from loctool.pipeline.lines import lines_of_scans
from loctool.pipeline.stages import LinesStage

from .common import echo, resolve_config, run_folder, stage_options

COLUMNS = "stamp_ns,alpha,r,cov_aa,cov_ar,cov_rr,x0,y0,x1,y1,n_points"


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@stage_options
def lines(log_path: Path, configs, overrides, out, seed, force) -> None:
    """Line features (alpha, r) with covariance from every laser scan of LOG."""
    cfg = resolve_config(LinesStage, configs, overrides)
    with run_folder(out, "lines", cfg, inputs=[log_path], seed=seed, force=force) as rf:
        ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
        scans = ds.require("scan")
        t0 = time.perf_counter()
        L = lines_of_scans(scans, cfg.lines, np.random.default_rng(seed))
        dt = time.perf_counter() - t0
        stamps = np.asarray(scans.stamps)[L.scan]
        table = np.column_stack([L.alpha, L.r, L.cov[:, 0, 0], L.cov[:, 0, 1], L.cov[:, 1, 1],
                                 L.p0, L.p1])
        with open(rf.path("lines.csv"), "w") as fh:
            fh.write(COLUMNS + "\n")
            for s, row, n in zip(stamps, table, L.n_points):
                fh.write(f"{int(s)}," + ",".join(f"{v:.9g}" for v in row) + f",{int(n)}\n")
        per_scan = np.bincount(L.scan, minlength=len(scans))
        rf.metrics.update(extractor=cfg.lines.extractor, scans=len(scans), lines=len(L),
                          lines_per_scan=float(per_scan.mean()),
                          lines_per_scan_max=int(per_scan.max()) if len(scans) else 0,
                          time_per_scan_ms=1000 * dt / max(len(scans), 1),
                          scans_per_second=len(scans) / dt if dt > 0 else None)
        picks = np.unique(np.linspace(0, len(scans) - 1, 4).astype(int)) if len(scans) else []
        shown, segs = [], []
        for k in picks:
            sc = scans.scan(int(k))
            ok = sc.valid
            a = sc.angles[ok]
            shown.append((f"scan {k} ({sc.stamp_ns * 1e-9:.2f} s)", sc.ranges[ok] * np.cos(a),
                          sc.ranges[ok] * np.sin(a)))
            m = L.scan == k
            segs.append(np.column_stack([L.p0[m], L.p1[m]]))
        plot_lines(rf.path("lines.png"), shown, segs)
    echo(f"{len(L)} lines from {len(scans)} scans ({per_scan.mean():.1f} per scan, "
         f"{1000 * dt / max(len(scans), 1):.2f} ms per scan); {out}/lines.csv")
