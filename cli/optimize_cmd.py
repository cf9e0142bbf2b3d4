"""`loctool optimize GRAPH -o DIR`: sparse pose-graph optimisation of a g2o or TORO file."""

from __future__ import annotations

from pathlib import Path

import click
import numpy as np
from loctool.formats.graphio import read_graph, write_graph
from loctool.formats.plots import plot_pose_graph
from loctool.pipeline.errors import DataError
from loctool.pipeline.posegraph import optimize as run_optimize
from loctool.pipeline.stages import OptimizeStage

from .common import echo, log, resolve_config, run_folder, stage_options


@click.command()
@click.argument("graph_path", metavar="GRAPH", type=click.Path(exists=True, dir_okay=False,
                path_type=Path))
@stage_options
def optimize(graph_path: Path, configs, overrides, out, seed, force) -> None:
    """Optimise the pose graph GRAPH (g2o: VERTEX_SE2/EDGE_SE2, VERTEX_SE3:QUAT/EDGE_SE3:QUAT;
    TORO: VERTEX2/EDGE2, VERTEX3/EDGE3, EQUIV) with Levenberg–Marquardt, the first pose fixed.

    Writes DIR/graph.g2o (%.17g), metrics.json (errors as GTSAM defines them: 0.5 Σ rᵀΩr),
    optimize.png (the graph before and after)."""
    cfg = resolve_config(OptimizeStage, configs, overrides)
    with run_folder(out, "optimize", cfg, inputs=[graph_path], seed=seed, force=force) as rf:
        g = read_graph(graph_path)
        log.info("%s: %dD graph, %d poses, %d edges", graph_path, g.dim, g.n, len(g.i))
        try:
            res = run_optimize(g, cfg.optimize)
        except DataError as err:
            raise DataError(f"{graph_path}: {err}") from err
        if res.not_psd_edges:
            log.warning("%d edge information matrices were not positive semi-definite; their "
                        "negative eigenvalues were set to 0", res.not_psd_edges)
        write_graph(rf.path("graph.g2o"), res.graph)
        rf.metrics.update({
            "dimension": g.dim, "poses": g.n, "edges": int(len(g.i)),
            "initial_error": res.initial_error, "start_error": res.start_error,
            "final_error": res.final_error, "iterations": res.iterations,
            "converged": res.converged, "time_s": res.time_s,
            "initialization": cfg.optimize.initialization,
            "not_psd_edges": res.not_psd_edges, "error_history": res.history,
        })
        xy0 = g.poses[:, :2] if g.dim == 2 else g.t[:, :2]
        xy1 = res.graph.poses[:, :2] if g.dim == 2 else res.graph.t[:, :2]
        plot_pose_graph(rf.path("optimize.png"), xy0, xy1, np.column_stack([g.i, g.j]),
                        f"{graph_path.name}: error {res.initial_error:.6g} → "
                        f"{res.final_error:.6g}")
    echo(f"{graph_path.name}: error {res.initial_error:.6g} -> {res.final_error:.6g} in "
         f"{res.iterations} iterations, {res.time_s:.2f} s; {out}/graph.g2o")
