"""`loctool optimize GRAPH -o DIR`: sparse pose-graph optimisation of a g2o or TORO file."""

from __future__ import annotations

from pathlib import Path

import click

from loctool.formats.graphio import read_graph
from loctool.pipeline.optimization import optimize_graph
from loctool.pipeline.stages import OptimizeStage

from .common import progress, resolve_config, run_folder, stage_options, write


@click.command()
@click.argument("graph_path", metavar="GRAPH", type=click.Path(exists=True, dir_okay=False,
                path_type=Path))
@stage_options
def optimize(graph_path: Path, configs: tuple[Path, ...], overrides: tuple[str, ...],
             out: Path, seed: int, force: bool) -> None:
    """Optimise the pose graph GRAPH (g2o: VERTEX_SE2/EDGE_SE2, VERTEX_SE3:QUAT/EDGE_SE3:QUAT;
    TORO: VERTEX2/EDGE2, VERTEX3/EDGE3, EQUIV) with Levenberg–Marquardt, the first pose fixed.

    Writes DIR/graph.g2o (%.17g), metrics.json (errors as GTSAM defines them: 0.5 Σ rᵀΩr),
    optimize.png (the graph before and after)."""
    cfg = resolve_config(OptimizeStage, configs, overrides)
    with run_folder(out, "optimize", cfg, inputs=[graph_path], seed=seed, force=force) as rf:
        graph = read_graph(graph_path)
        write(rf, optimize_graph(graph, cfg.optimize, str(graph_path), progress))
