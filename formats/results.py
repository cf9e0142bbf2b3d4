"""Writing a stage's result into its run folder: every artefact from one StageResult.

The runner in pipeline/ returns the numbers and figure descriptions; this module is the one
place that turns them into files (trajectory.tum, covariances.npy, map.yaml + map.pgm,
map_lines.yaml, graph.g2o, map.ply, CSV tables, .npy arrays, YAML documents, PNG figures)
and into result.mcap, from the same objects in memory.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline.geometry import pose_matrices
from loctool.pipeline.results import StageResult, Table

from . import plots
from .clouds import write_ply
from .graphio import write_graph
from .gridmap import save_map_png, write_grid_map
from .maps import write_line_map
from .resultmcap import write_result_mcap
from .runfolder import RunFolder
from .trajectory import write_kitti, write_tum

log = logging.getLogger("loctool")


def write_table(path: Path, table: Table) -> None:
    """A Table as CSV: a header line, then one row per record in the columns' formats;
    a field holding a comma, quote or line break is quoted (the csv module's rule)."""
    names = list(table.columns)
    cols = [table.columns[n] for n in names]
    fmts = [table.formats.get(n) for n in names]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\r\n" if table.crlf else "\n")
        w.writerow(names)
        for row in zip(*cols):
            w.writerow([str(v) if f is None else f % v for v, f in zip(row, fmts)])


def write_document(path: Path, comment: str, data: Any) -> None:
    """A YAML document (a robot-profile fragment, a manifest) with a leading comment."""
    head = "".join(f"# {line}\n" for line in comment.splitlines()) if comment else ""
    path.write_text(head + yaml.safe_dump(data, sort_keys=False))


def write_result(rf: RunFolder, res: StageResult, mcap: bool = False) -> None:
    """Every artefact of ``res`` into the run folder, its metrics into metrics.json, its
    notes and warnings into the log; result.mcap too when ``mcap``."""
    for note in res.notes:
        log.info("%s", note)
    for warning in res.warnings:
        log.warning("%s", warning)
    tr = res.trajectory
    if tr is not None:
        write_tum(rf.path("trajectory.tum"), tr.stamps, tr.positions, tr.quaternions)
        if res.kitti:
            write_kitti(rf.path("trajectory_kitti.txt"), tr.matrices if tr.matrices is not None
                        else pose_matrices(tr.positions, tr.quaternions))
    if res.covariances is not None:
        np.save(rf.path("covariances.npy"), res.covariances)
    if res.grid is not None:
        write_grid_map(rf.path("map.yaml"), res.grid, "map.pgm")
        save_map_png(rf.path("map.png"), res.grid)
    if res.line_map is not None:
        write_line_map(rf.path("map_lines.yaml"), res.line_map.map, res.line_map.credibility)
    if res.graph is not None:
        write_graph(rf.path("graph.g2o"), res.graph)
    if res.cloud is not None:
        write_ply(rf.path("map.ply"), res.cloud.points)
    for name, table in res.tables.items():
        write_table(rf.path(name), table)
    for name, arr in res.arrays.items():
        if name.endswith(".npy"):
            np.save(rf.path(name), arr)
        else:
            np.savetxt(rf.path(name), arr, fmt="%.9f")
    for name, (comment, data) in res.documents.items():
        write_document(rf.path(name), comment, data)
    for name, fig in res.figures.items():
        plots.draw(rf.path(name), fig)
    if mcap:
        res.metrics["result_mcap"] = write_result_mcap(rf.path("result.mcap"), res)
    rf.metrics.update(res.metrics)
