"""The `loctool optimize` stage as one call: a pose graph (read by formats/) optimised with
Levenberg–Marquardt, its errors and the before/after figure as a StageResult.

(Not in posegraph.py: results.py imports PoseGraph from there.)
"""

from __future__ import annotations

from pathlib import PurePath
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import DataError
from .posegraph import OptimizeConfig, PoseGraph, optimize
from .progress import Progress, no_progress
from .results import Figure, StageResult

F64 = NDArray[np.float64]


def optimize_graph(g: PoseGraph, cfg: OptimizeConfig, source: str,
                   progress: Progress = no_progress) -> StageResult:
    """`loctool optimize`: the graph ``g`` read from ``source`` (named in errors and the
    figure), optimised with the first pose fixed; graph.g2o, metrics and optimize.png."""
    notes = [f"{source}: {g.dim}D graph, {g.n} poses, {len(g.i)} edges"]
    try:
        res = optimize(g, cfg, progress)
    except DataError as err:
        raise DataError(f"{source}: {err}") from err
    warnings = [] if not res.not_psd_edges else [
        f"{res.not_psd_edges} edge information matrices were not positive semi-definite; "
        "their negative eigenvalues were set to 0"]
    metrics: dict[str, Any] = {
        "dimension": g.dim, "poses": g.n, "edges": int(len(g.i)),
        "initial_error": res.initial_error, "start_error": res.start_error,
        "final_error": res.final_error, "iterations": res.iterations,
        "converged": res.converged, "time_s": res.time_s,
        "initialization": cfg.initialization,
        "not_psd_edges": res.not_psd_edges, "error_history": res.history,
    }
    name = PurePath(source).name
    figure = Figure("pose_graph", {
        "before": _positions(g), "after": _positions(res.graph),
        "edges": np.column_stack([g.i, g.j]),
        "title": f"{name}: error {res.initial_error:.6g} → {res.final_error:.6g}"})
    summary = (f"{name}: error {res.initial_error:.6g} -> {res.final_error:.6g} in "
               f"{res.iterations} iterations, {res.time_s:.2f} s")
    return StageResult(metrics, summary, graph=res.graph, figures={"optimize.png": figure},
                       notes=notes, warnings=warnings)


def _positions(g: PoseGraph) -> F64:
    """The poses' x, y (the top view of a 3D graph)."""
    return g.poses[:, :2] if g.dim == 2 else g.t[:, :2]
