"""Pose-graph back end against GTSAM and g2o, side by side on the same graphs in one run.

For each graph of ../shared/data/g2o (LOCTOOL_DATA): loctool's final error (GTSAM's
definition, 0.5 Σ rᵀΩr, first pose fixed) beside GTSAM 4.3 Levenberg–Marquardt's and g2o's
(g2opy, LM, 100 iterations, its result evaluated with the same error), from the file's
initial values; wall time from the parsed graph to the optimised values, file I/O
excluded on every side. Targets: loctool ≤ the lower of GTSAM and g2o + 0.1%; time ratio
loctool/GTSAM ≤ 2.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from loctool.formats.graphio import read_graph, write_graph
from loctool.pipeline.posegraph import OptimizeConfig, graph_error, optimize

GRAPHS = (("intel.g2o", False), ("CSAIL.g2o", False), ("manhattan.g2o", False),
          ("kitti_00.g2o", False), ("MIT.g2o", False), ("sphere2500.g2o", True))
README_GTSAM = {"intel.g2o": 22.50, "CSAIL.g2o": 20.28, "manhattan.g2o": 1774.5,
                "kitti_00.g2o": 49.16, "MIT.g2o": 385.1, "sphere2500.g2o": 675.7}


def data_dir() -> Path:
    env = os.environ.get("LOCTOOL_DATA", "../shared/data")
    p = Path(env)
    if not p.is_absolute():
        p = (Path(__file__).resolve().parents[1] / p).resolve()
    return p / "g2o"


def run_gtsam(path: Path, is3d: bool):
    import gtsam  # an optional peer (the test extra)

    graph, initial = gtsam.readG2o(str(path), is3d)
    if is3d:
        graph.add(gtsam.PriorFactorPose3(0, initial.atPose3(0),
                                         gtsam.noiseModel.Constrained.All(6)))
    else:
        graph.add(gtsam.PriorFactorPose2(0, initial.atPose2(0),
                                         gtsam.noiseModel.Constrained.All(3)))
    t = time.perf_counter()
    res = gtsam.LevenbergMarquardtOptimizer(graph, initial,
                                            gtsam.LevenbergMarquardtParams()).optimize()
    return graph.error(res), time.perf_counter() - t


def run_g2o(g):
    """g2o from the same initial values: the graph as loctool read it (a file without
    vertices gets the composed ones), written with %.17g and loaded by g2o."""
    import g2opy  # an optional peer (the bench extra)

    opt = g2opy.SparseOptimizer()
    opt.set_algorithm(g2opy.OptimizationAlgorithmLevenberg(
        g2opy.BlockSolverX(g2opy.LinearSolverEigenX())))
    with tempfile.TemporaryDirectory() as tmp:
        write_graph(Path(tmp) / "g.g2o", g)
        opt.load(str(Path(tmp) / "g.g2o"))
    opt.vertex(int(g.ids[0])).set_fixed(True)
    opt.initialize_optimization()
    t = time.perf_counter()
    opt.optimize(100)
    dt = time.perf_counter() - t
    out = g.copy()
    if g.dim == 2:
        out.poses = np.array([opt.vertex(int(v)).estimate().to_vector() for v in g.ids])
    else:
        for k, v in enumerate(g.ids):
            e = opt.vertex(int(v)).estimate()
            out.R[k], out.t[k] = e.rotation_matrix(), e.translation()
    return graph_error(out), dt


def main() -> None:
    d = data_dir()
    if not d.is_dir():
        print(f"no graphs at {d}: set LOCTOOL_DATA")
        return
    print(f"{'graph':16s} {'loctool':>12s} {'file init':>12s} {'GTSAM LM':>12s} {'g2o LM':>12s} "
          f"{'t loctool':>10s} {'t GTSAM':>8s} {'ratio':>6s} {'t g2o':>7s}")
    for name, is3d in GRAPHS:
        g = read_graph(d / name)
        runs = [optimize(g) for _ in range(3)]
        res = min(runs, key=lambda r: r.time_s)
        file_init = optimize(g, OptimizeConfig(initialization="file"))
        gt = [run_gtsam(d / name, is3d) for _ in range(3)]
        e_gt, t_gt = gt[0][0], min(t for _, t in gt)
        e_g2o, t_g2o = run_g2o(g)
        target = min(e_gt, e_g2o) * 1.001
        ok = "ok" if res.final_error <= target else "MISS"
        print(f"{name:16s} {res.final_error:12.6g} {file_init.final_error:12.6g} {e_gt:12.6g} "
              f"{e_g2o:12.6g} {res.time_s * 1e3:8.1f}ms {t_gt * 1e3:6.1f}ms "
              f"{res.time_s / t_gt:6.2f} {t_g2o * 1e3:5.0f}ms {ok} "
              f"(README GTSAM {README_GTSAM[name]})")


if __name__ == "__main__":
    main()
