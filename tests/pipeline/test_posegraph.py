"""Pose-graph back end: GTSAM's error definitions number for number, its final errors on
the standard graphs, the file formats, `loctool optimize`."""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from loctool.formats.graphio import read_graph, write_graph
from loctool.pipeline.errors import DataError
from loctool.pipeline.posegraph import (
    OptimizeConfig,
    PoseGraph,
    _normal_equations,
    _Pattern,
    _weights,
    check_connected,
    graph_error,
    initialize_rotations_2d,
    initialize_rotations_3d,
    nearest_psd,
    optimize,
    relative_covariances,
    se2_between,
    se2_compose,
    se2_exp,
    se2_log,
    se3_exp,
    se3_log,
)
from tests.oracles import central

gtsam = pytest.importorskip("gtsam", reason="gtsam is in the test extra")

angles = st.floats(-3.1, 3.1)
coords = st.floats(-20, 20)


@settings(max_examples=60, deadline=None)
@given(coords, coords, angles)
def test_pose2_logmap_and_expmap_are_gtsams(x, y, th):
    ours = se2_log(np.array([x, y, th]))
    # GTSAM's (c−1)/det form cancels for 0 < |θ| < 1e-6; ours (half-angle) does not
    if th == 0 or abs(th) > 1e-6:
        theirs = gtsam.Pose2.Logmap(gtsam.Pose2(x, y, th))
        assert np.allclose(ours, theirs, atol=1e-9)
    back = se2_exp(ours)
    assert np.allclose(back[:2], [x, y], atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
       st.lists(coords, min_size=3, max_size=3))
def test_pose3_logmap_and_expmap_are_gtsams(w, t):
    w, t = np.array(w), np.array(t)
    R, _ = se3_exp(np.concatenate([w, np.zeros(3)]))
    ours = se3_log(R, t)
    theirs = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), t))
    assert np.allclose(ours, theirs, atol=1e-8)
    R2, t2 = se3_exp(ours)
    assert np.allclose(R2, R, atol=1e-9) and np.allclose(t2, t, atol=1e-7)


#: the standard graphs loctool must optimise as well as GTSAM does (dimension 3: SE(3))
GTSAM_GRAPHS = ("CSAIL.g2o", "intel.g2o", "kitti_00.g2o", "manhattan.g2o", "sphere2500.g2o")


@functools.cache
def _gtsam_final(path: Path) -> float:
    """The yardstick: GTSAM's Levenberg–Marquardt from the file's initial values, the first
    pose fixed (the data README's figures), its final error 0.5·Σ rᵀΩr."""
    is3d = read_graph(path).dim == 3
    graph, initial = gtsam.readG2o(str(path), is3d)
    k0 = min(initial.keys())
    if is3d:
        graph.add(gtsam.PriorFactorPose3(k0, initial.atPose3(k0),
                                         gtsam.noiseModel.Constrained.All(6)))
    else:
        graph.add(gtsam.PriorFactorPose2(k0, initial.atPose2(k0),
                                         gtsam.noiseModel.Constrained.All(3)))
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial,
                                               gtsam.LevenbergMarquardtParams()).optimize()
    return float(graph.error(result))


@pytest.mark.parametrize("name", sorted(GTSAM_GRAPHS) + ["MIT.g2o", "M3500.toro"])
def test_initial_error_equals_gtsams(shared_data, name):
    """Residuals and information conversions exactly as GTSAM's readers make them (a file
    without vertices composes its consecutive edges, as readG2o does)."""
    path = shared_data / "g2o" / name
    g = read_graph(path)
    if name.endswith(".toro"):
        graph, initial = gtsam.load2D(str(path), None, 0, False, True,
                                      gtsam.NoiseFormat.NoiseFormatTORO)
    else:
        graph, initial = gtsam.readG2o(str(path), g.dim == 3)
    assert graph_error(g) == pytest.approx(graph.error(initial), rel=1e-9)


@pytest.mark.parametrize("name", GTSAM_GRAPHS)
def test_reaches_gtsams_final_error(shared_data, name):
    res = optimize(read_graph(shared_data / "g2o" / name))
    assert res.converged
    assert res.final_error <= _gtsam_final(shared_data / "g2o" / name) * 1.001


def test_mit_goes_below_gtsams_local_minimum(shared_data):
    g = read_graph(shared_data / "g2o" / "MIT.g2o")
    from_file = optimize(g, OptimizeConfig(initialization="file"))
    gtsam_minimum = _gtsam_final(shared_data / "g2o" / "MIT.g2o")     # a local one: 385.1
    assert from_file.final_error == pytest.approx(gtsam_minimum, rel=2e-3)
    # 297.2: g2o's LM (g2opy 2.3, 100 iterations) from the same values, measured by
    # benchmarks/posegraph.py (the README's table: 297.232); g2opy is no test dependency
    assert optimize(g).final_error < 297.2


def test_g2o_round_trip_keeps_every_double(tmp_path, shared_data):
    for name in ("intel.g2o", "sphere2500.g2o"):
        g = read_graph(shared_data / "g2o" / name)
        write_graph(tmp_path / "out.g2o", g)
        back = read_graph(tmp_path / "out.g2o")
        if g.dim == 2:      # every double as it was
            assert np.array_equal(back.poses, g.poses) and graph_error(back) == graph_error(g)
        else:               # quaternion ↔ matrix costs the last bit, no more
            assert graph_error(back) == pytest.approx(graph_error(g), rel=1e-12)


def _toro(tmp_path, body: str):
    p = tmp_path / "g.toro"
    p.write_text(body)
    return p


def test_toro_orderings_and_equiv(tmp_path):
    """EDGE2's information is I11 I12 I22 I33 I13 I23; EQUIV merges two poses."""
    p = _toro(tmp_path, "VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nVERTEX2 2 2 0 0\n"
                        "EDGE2 0 1 1 0 0 10 1 20 30 2 3\nEDGE2 1 2 1 0 0 10 0 10 10 0 0\n"
                        "EQUIV 1 2\n")
    g = read_graph(p)
    assert g.n == 2 and len(g.i) == 1
    assert np.array_equal(g.info[0], [[10, 1, 2], [1, 20, 3], [2, 3, 30]])
    gg, v = gtsam.load2D(str(_toro(tmp_path, "VERTEX2 0 0 0 0\nVERTEX2 1 1.2 0.1 0.1\n"
                                              "EDGE2 0 1 1 0 0 10 1 20 30 2 3\n")),
                         None, 0, False, True, gtsam.NoiseFormat.NoiseFormatTORO)
    assert graph_error(read_graph(tmp_path / "g.toro")) == pytest.approx(gg.error(v))


def test_optimize_command(loctool, tmp_path, shared_data):
    out = tmp_path / "o"
    r = loctool("optimize", shared_data / "g2o" / "intel.g2o", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    graph, initial = gtsam.readG2o(str(shared_data / "g2o" / "intel.g2o"), False)
    assert m["initial_error"] == pytest.approx(graph.error(initial), rel=1e-9)
    assert m["final_error"] <= _gtsam_final(shared_data / "g2o" / "intel.g2o") * 1.001
    assert m["iterations"] >= 1
    assert (out / "optimize.png").is_file()
    assert graph_error(read_graph(out / "graph.g2o")) == pytest.approx(m["final_error"],
                                                                       rel=1e-12)


def test_bad_graph_files(loctool, tmp_path):
    (tmp_path / "empty.g2o").write_text("# nothing\n")
    r = loctool("optimize", tmp_path / "empty.g2o", "-o", tmp_path / "a")
    assert r.code == 1 and "no pose-graph edges" in r.err and not (tmp_path / "a").exists()
    (tmp_path / "bad.g2o").write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0\n")
    r = loctool("optimize", tmp_path / "bad.g2o", "-o", tmp_path / "b")
    assert r.code == 1 and "line 2" in r.err
    (tmp_path / "mixed.g2o").write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n")
    r = loctool("optimize", tmp_path / "mixed.g2o", "-o", tmp_path / "c")
    assert r.code == 1 and "mixes 2D and 3D" in r.err


def test_robust_kernel_resists_a_false_loop():
    """A wrong loop edge drags the plain least-squares solution; Cauchy mostly ignores it."""
    n = 20
    truth = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
    i = np.r_[np.arange(n - 1), 0]
    j = np.r_[np.arange(1, n), n - 1]
    z = np.tile([1.0, 0, 0], (n, 1))
    z[-1] = [5.0, 3.0, 0.5]                         # the false loop: 0 → 19 claimed at (5, 3)
    info = np.tile(np.diag([100.0, 100.0, 100.0]), (n, 1, 1))
    g = PoseGraph(2, np.arange(n), poses=truth.copy(), i=i, j=j, z=z, info=info)
    plain = optimize(g, OptimizeConfig(initialization="file")).graph.poses
    robust = optimize(g, OptimizeConfig(initialization="file", robust="cauchy",
                                        robust_width=1.0)).graph.poses

    def odo_dev(p):     # how far the chain's steps are bent away from the odometry
        return np.abs(se2_between(p[:-1], p[1:]) - [1.0, 0.0, 0.0]).max()
    assert odo_dev(plain) > 0.1 and np.abs(plain - truth).max() > 1.0
    assert odo_dev(robust) < 0.005


def test_relative_covariance_of_a_chain_matches_monte_carlo():
    """The marginal covariance of b⁻¹·a from the normal equations equals the spread of the
    relative pose when each edge's measurement is drawn from its noise (a chain: the
    posterior is the composition), and the block-wise inverse does not depend on the
    block size (a loop edge added)."""
    rng = np.random.default_rng(3)
    K = 12
    z = np.column_stack([np.full(K - 1, 1.0), rng.normal(0, 0.2, K - 1),
                         rng.normal(0, 0.3, K - 1)])
    sig = np.array([0.05, 0.02, 0.03])
    info = np.broadcast_to(np.diag(1 / sig ** 2), (K - 1, 3, 3)).copy()
    poses = np.zeros((K, 3))
    for k in range(1, K):
        poses[k] = se2_compose(poses[k - 1], z[k - 1])
    g = PoseGraph(2, np.arange(K), poses=poses, i=np.arange(K - 1), j=np.arange(1, K),
                  z=z, info=info)
    a, b = np.array([9, 11, 5]), np.array([2, 0, 4])
    S = relative_covariances(g, a, b)
    n = 20000
    for k in range(len(a)):
        rel = np.zeros((n, 3))
        for e in range(b[k], a[k]):
            rel = se2_compose(rel, se2_compose(np.broadcast_to(z[e], (n, 3)),
                                               se2_exp(rng.normal(0, sig, (n, 3)))))
        nominal = se2_between(poses[b[k]], poses[a[k]])
        xi = se2_log(se2_between(np.broadcast_to(nominal, (n, 3)), rel))
        emp = np.cov(xi.T)
        assert np.allclose(S[k], emp, rtol=0.08, atol=0.03 * np.abs(emp).max())
    # a loop edge lowers the uncertainty; the result is the same for any block size
    g.i, g.j = np.r_[g.i, 1], np.r_[g.j, 10]
    g.z = np.vstack([g.z, se2_between(poses[1], poses[10])])
    g.info = np.concatenate([g.info, np.diag(1 / sig ** 2)[None]])
    S2 = relative_covariances(g, a, b)
    assert np.trace(S2[0]) < 0.5 * np.trace(S[0])
    assert np.allclose(S2, relative_covariances(g, a, b, chunk_columns=3), atol=1e-12)


def test_a_graph_has_the_fields_of_its_dimension_only():
    """A 2D graph's poses and a 3D graph's rotations and translations are always arrays;
    asking a graph for the other dimension's fields (or for ones never set) raises, where
    it used to hand out None for the caller to fail on later."""
    g2 = PoseGraph(2, np.arange(3), poses=np.zeros((3, 3)), i=np.arange(2), j=np.arange(1, 3),
                   z=np.tile([1.0, 0.0, 0.0], (2, 1)), info=np.tile(np.eye(3), (2, 1, 1)))
    R = np.tile(np.eye(3), (3, 1, 1))
    g3 = PoseGraph(3, np.arange(3), R=R, t=np.zeros((3, 3)))
    for name in ("R", "t", "zR", "zt"):
        with pytest.raises(AttributeError, match=f"a 2D pose graph has no `{name}`"):
            getattr(g2, name)
    for name in ("poses", "z"):
        with pytest.raises(AttributeError, match=f"a 3D pose graph has no `{name}`"):
            getattr(g3, name)
    with pytest.raises(AttributeError, match="a 3D pose graph has no `poses`"):
        g3.poses = np.zeros((3, 3))
    with pytest.raises(AttributeError, match="`zR` is not set"):
        _ = g3.zR
    with pytest.raises(ValueError, match="2D or 3D"):
        PoseGraph(4, np.arange(2))
    assert g3.info.shape == (0, 6, 6) and g3.i.dtype == np.int64
    # a copy's poses are its own, its edges shared
    c = g2.copy()
    c.poses[1, 0] = 5.0
    assert g2.poses[1, 0] == 0.0 and c.z is g2.z


@settings(max_examples=80, deadline=None)
@given(st.floats(0.0, 50.0), st.floats(0.1, 10.0))
def test_robust_kernels_are_gtsams(d, k):
    """_loss and _weights of a squared Mahalanobis distance d² are GTSAM's Huber and Cauchy
    m-estimators' loss and weight of the whitened distance d (and the plain ½ d², 1)."""
    from loctool.pipeline.posegraph import _loss, _weights

    est = gtsam.noiseModel.mEstimator
    m = np.array([d * d])
    for kind, model in (("huber", est.Huber.Create(k)), ("cauchy", est.Cauchy.Create(k))):
        assert _loss(m, kind, k)[0] == pytest.approx(model.loss(d), rel=1e-9, abs=1e-12), kind
        assert _weights(m, kind, k)[0] == pytest.approx(model.weight(d), rel=1e-9), kind
    # abs: below 2.2e-308 (d < 1.5e-154) d² is subnormal, its relative precision gone
    assert _loss(m, "none", k)[0] == pytest.approx(0.5 * d * d, rel=1e-12, abs=1e-300)
    assert _weights(m, "none", k).tolist() == [1.0]


def test_huber_at_its_width_and_zero():
    """At d = k the two branches of Huber meet (½ k², weight 1); at d = 0, weight 1."""
    from loctool.pipeline.posegraph import _loss, _weights

    assert _loss(np.array([4.0]), "huber", 2.0).tolist() == [2.0]
    assert _weights(np.array([4.0, 0.0]), "huber", 2.0).tolist() == [1.0, 1.0]


def test_graph_error_with_a_kernel_is_gtsams():
    """graph_error of a small 2D graph with a Huber or Cauchy kernel equals GTSAM's
    NonlinearFactorGraph error with the same robust noise models."""
    rng = np.random.default_rng(4)
    n = 6
    poses = np.column_stack([np.arange(n, dtype=float), rng.normal(0, 0.3, n),
                             rng.normal(0, 0.3, n)])
    i, j = np.r_[np.arange(n - 1), 0], np.r_[np.arange(1, n), n - 1]
    z = np.column_stack([np.ones(len(i)), rng.normal(0, 0.5, len(i)), rng.normal(0, 0.5,
                                                                                  len(i))])
    info = np.tile(np.diag([40.0, 20.0, 80.0]), (len(i), 1, 1))
    g = PoseGraph(2, np.arange(n), poses=poses, i=i, j=j, z=z, info=info)
    est = gtsam.noiseModel.mEstimator
    for kind, mk in (("huber", est.Huber.Create), ("cauchy", est.Cauchy.Create),
                     ("none", None)):
        fg, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for k in range(n):
            vals.insert(k, gtsam.Pose2(*poses[k]))
        for e in range(len(i)):
            noise = gtsam.noiseModel.Gaussian.Information(info[e])
            if mk is not None:
                noise = gtsam.noiseModel.Robust.Create(mk(1.5), noise)
            fg.add(gtsam.BetweenFactorPose2(int(i[e]), int(j[e]), gtsam.Pose2(*z[e]), noise))
        assert graph_error(g, kind, 1.5) == pytest.approx(fg.error(vals), rel=1e-9), kind


def test_nearest_psd_clips_only_the_indefinite():
    """nearest_psd: a positive definite information is returned as it is; an indefinite one
    becomes the nearest positive semidefinite matrix in the Frobenius norm, whose distance
    from it is the norm of its negative eigenvalues (Higham 1988), with the positive
    eigenpairs kept; a tiny negative eigenvalue (−1e-10 of the largest) is not counted."""
    from loctool.pipeline.posegraph import nearest_psd

    rng = np.random.default_rng(2)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    good = Q @ np.diag([4.0, 2.0, 1.0]) @ Q.T
    bad = Q @ np.diag([4.0, 2.0, -0.5]) @ Q.T
    almost = Q @ np.diag([4.0, 2.0, -4e-10]) @ Q.T
    out, n = nearest_psd(np.stack([good, almost]))
    assert n == 0
    np.testing.assert_array_equal(out, np.stack([good, almost]))
    out, n = nearest_psd(np.stack([good, bad, almost]))
    assert n == 1
    np.testing.assert_array_equal(out[[0, 2]], np.stack([good, almost]))
    assert np.linalg.eigvalsh(out[1]).min() > -1e-12
    assert np.linalg.norm(out[1] - bad) == pytest.approx(0.5, rel=1e-9)
    np.testing.assert_allclose(out[1] @ Q[:, :2], Q[:, :2] * [4.0, 2.0], atol=1e-12)


def test_a_graph_in_two_parts_is_refused_naming_a_vertex():
    """check_connected, optimize and relative_covariances refuse a graph whose edges leave
    vertices 13–14 apart from the fixed vertex 10 with one DataError naming them."""
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.posegraph import check_connected, relative_covariances

    poses = np.zeros((5, 3))
    z = np.tile([1.0, 0.0, 0.0], (3, 1))
    info = np.tile(np.eye(3), (3, 1, 1))
    ids = np.array([10, 11, 12, 13, 14])
    g = PoseGraph(2, ids, poses=poses, i=np.array([0, 1, 3]), j=np.array([1, 2, 4]), z=z,
                  info=info)
    with pytest.raises(DataError, match=r"falls into 2 disconnected parts: no chain of edges "
                                        r"links vertex 13 to vertex 10 \(the fixed"):
        check_connected(g)
    for call in (lambda: optimize(g), lambda: relative_covariances(g, [1], [3])):
        with pytest.raises(DataError, match=r"2 disconnected parts.* vertex 13 to vertex 10"):
            call()
    g.i, g.j = np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4])
    g.z, g.info = np.tile([1.0, 0.0, 0.0], (4, 1)), np.tile(np.eye(3), (4, 1, 1))
    check_connected(g)


# -- the formulas and the optimiser's bookkeeping against yardsticks ----------------------

#: a loop graph's edges: a chain and four loop closures
_EDGES = (np.r_[0:5, 0, 1, 2, 0], np.r_[1:6, 3, 4, 5, 5])


def _info(rng, k: int, d: int, scale: float) -> np.ndarray:
    """k random positive definite d × d information matrices with off-diagonal terms."""
    A = rng.normal(size=(k, d, d))
    return scale * (A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(d))


def _graph_2d(seed: int = 0, noise: float = 0.02, scale: float = 50.0) -> PoseGraph:
    """Six poses, nine edges with measurements off the truth by ``noise``; the poses start
    off the truth too, the first one away from the origin."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((6, 3))
    truth[0] = [0.7, -0.4, 0.9]
    for k in range(1, 6):
        truth[k] = se2_compose(truth[k - 1],
                               np.array([1.0, rng.normal(0, 0.3), rng.normal(0, 0.5)]))
    i, j = _EDGES
    z = se2_between(truth[i], truth[j]) + rng.normal(0, noise, (len(i), 3))
    poses = truth + np.vstack([np.zeros(3), rng.normal(0, noise, (5, 3))])
    return PoseGraph(2, np.arange(6), poses=poses, i=i, j=j, z=z,
                     info=_info(rng, len(i), 3, scale))


def _graph_3d(seed: int = 0, noise: float = 0.02, scale: float = 50.0) -> PoseGraph:
    """The same in 3D: random rotations, measurements and poses off by ``noise``."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(6, random_state=seed).as_matrix()
    t = rng.normal(0, 2.0, (6, 3))
    i, j = _EDGES
    zR = np.swapaxes(R[i], 1, 2) @ R[j] @ Rotation.from_rotvec(
        rng.normal(0, noise, (len(i), 3))).as_matrix()
    zt = np.einsum("eji,ej->ei", R[i], t[j] - t[i]) + rng.normal(0, noise, (len(i), 3))
    R0 = R @ Rotation.from_rotvec(np.vstack([np.zeros(3), rng.normal(0, noise, (5, 3))])
                                  ).as_matrix()
    t0 = t + np.vstack([np.zeros(3), rng.normal(0, noise, (5, 3))])
    return PoseGraph(3, np.arange(6), R=R0, t=t0, i=i, j=j, zR=zR, zt=zt,
                     info=_info(rng, len(i), 6, scale))


def _gtsam(g: PoseGraph, robust: str = "none", width: float = 3.0):
    """The graph as GTSAM's factors and values (robust noise models for a kernel)."""
    fg, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    est = gtsam.noiseModel.mEstimator
    for k in range(g.n):
        vals.insert(k, gtsam.Pose2(*g.poses[k]) if g.dim == 2
                    else gtsam.Pose3(gtsam.Rot3(g.R[k]), g.t[k]))
    for e in range(len(g.i)):
        noise = gtsam.noiseModel.Gaussian.Information(g.info[e])
        if robust != "none":
            mk = est.Huber.Create if robust == "huber" else est.Cauchy.Create
            noise = gtsam.noiseModel.Robust.Create(mk(width), noise)
        if g.dim == 2:
            fg.add(gtsam.BetweenFactorPose2(int(g.i[e]), int(g.j[e]), gtsam.Pose2(*g.z[e]),
                                            noise))
        else:
            fg.add(gtsam.BetweenFactorPose3(int(g.i[e]), int(g.j[e]),
                                            gtsam.Pose3(gtsam.Rot3(g.zR[e]), g.zt[e]), noise))
    return fg, vals


def test_normal_equations_are_gtsams_linearisation():
    """The Gauss–Newton matrix and right-hand side (first pose left out), damped by λ on the
    diagonal, equal GTSAM's Hessian Λ and η of the linearised graph (robust reweighting
    included); with residuals of ~0.01 the first-order Logmap Jacobian's error (second
    order in r) stays below the 1e-4 tolerance, the ½ ad(r) term it keeps (first order,
    ~1e-2) far above it."""
    for dim, robust in ((2, "none"), (2, "huber"), (3, "none"), (3, "huber")):
        _check_normal_equations(dim, robust)


def _check_normal_equations(dim, robust):
    g = (_graph_2d if dim == 2 else _graph_3d)(seed=1, noise=0.005)
    width = 0.1
    d = 3 if dim == 2 else 6
    cfg = OptimizeConfig(robust=robust, robust_width=width)
    pat = _Pattern(g, d)
    vals, b = _normal_equations(g, pat, cfg)
    lam = 0.25
    H = pat.matrix(vals, lam).toarray()
    fg, v = _gtsam(g, robust, width)
    order = gtsam.Ordering()
    for k in range(g.n):
        order.push_back(k)
    Lam, eta = fg.linearize(v).hessian(order)
    Lam, eta = Lam[d:, d:] + lam * np.eye(len(b)), eta[d:]
    scale = np.abs(Lam).max()
    assert np.abs(H - Lam).max() < 1e-4 * scale
    assert np.abs(b - eta).max() < 1e-4 * np.abs(eta).max()
    # and λ is added on the diagonal only, exactly
    np.testing.assert_array_equal(pat.matrix(vals, lam).toarray() - pat.matrix(vals, 0.0)
                                  .toarray(), lam * np.eye(len(b)))


def _pose_matrix(p):
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def _twist(v):
    return np.array([[0.0, -v[2], v[0]], [v[2], 0.0, v[1]], [0.0, 0.0, 0.0]])


def test_pose2_logmap_near_zero_is_the_matrix_logarithm():
    """se2_log inverts the matrix exponential of the twist (scipy's expm) to 1e-13 at the
    angles where its series branch (|θ| < 1e-4) and its cot branch meet, where GTSAM's own
    form cancels; at θ = 0 exactly it is the translation, with no floating-point warning."""
    for th in (1e-8, 3e-5, 9.9e-5, 1.01e-4, 0.3, -9.9e-5):
        p = np.array([7.0, -4.0, th])
        v = se2_log(p)
        np.testing.assert_allclose(scipy.linalg.expm(_twist(v)), _pose_matrix(p),
                                   rtol=0, atol=1e-13)
    with np.errstate(all="raise"):
        np.testing.assert_array_equal(se2_log(np.array([[7.0, -4.0, 0.0]])), [[7.0, -4.0, 0.0]])


def test_pose3_expmap_and_logmap_of_stacks_and_tiny_angles_are_gtsams():
    """se3_exp and se3_log of a stack of twists (each rotation angle its own: 0, 5e-11, one
    well inside the small-angle branch, and ordinary ones) equal GTSAM's Pose3 Expmap and
    Logmap one by one; a single twist keeps its shape (6,); ω = 0 gives no floating-point
    warning."""
    rng = np.random.default_rng(5)
    w = np.vstack([np.zeros(3), [3e-11, -4e-11, 0.0], rng.normal(0, 1.0, (3, 3))])
    xi = np.hstack([w, rng.normal(0, 5.0, (5, 3))])
    with np.errstate(all="raise"):
        R, t = se3_exp(xi)
        back = se3_log(R, t)
    for k in range(len(xi)):
        P = gtsam.Pose3.Expmap(xi[k])
        np.testing.assert_allclose(R[k], P.rotation().matrix(), rtol=0, atol=1e-14)
        np.testing.assert_allclose(t[k], P.translation(), rtol=1e-13, atol=1e-14)
        # the first-order part of t − v, ½ ω × v, at the tiny angle (GTSAM: 1e-10 · |v|)
        np.testing.assert_allclose(t[k] - xi[k, 3:], P.translation() - xi[k, 3:],
                                   rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(back[k], gtsam.Pose3.Logmap(P), rtol=1e-9, atol=1e-12)
    R1, t1 = se3_exp(xi[3])
    assert R1.shape == (3, 3) and t1.shape == (3,) and se3_log(R1, t1).shape == (6,)
    np.testing.assert_allclose(se3_log(R1, t1), back[3], rtol=1e-14)


def test_a_graph_keeps_its_arrays_and_dtypes():
    """A graph made of int32 indices and integer arrays holds int64 indices and float64
    poses and information; without edges it has empty int64 edge lists and a (0, d, d)
    information; a 3D graph's four fields read back as set; a copy's R and t are its own;
    asking for the other dimension's field names the ones the graph has."""
    i32 = np.array([0, 1], np.int32)
    g = PoseGraph(2, np.arange(3, dtype=np.int32), poses=np.zeros((3, 3), int), i=i32,
                  j=i32 + 1, z=np.ones((2, 3), int), info=np.tile(np.eye(3, dtype=int),
                                                                  (2, 1, 1)))
    for a in (g.ids, g.i, g.j):
        assert a.dtype == np.int64
    for a in (g.poses, g.z, g.info):
        assert a.dtype == np.float64
    g.poses = np.ones((3, 3), int)
    assert g.poses.dtype == np.float64
    e = PoseGraph(2, np.arange(2), poses=np.zeros((2, 3)))
    assert e.i.shape == e.j.shape == (0,) and e.i.dtype == e.j.dtype == np.int64
    assert e.info.shape == (0, 3, 3)
    R, t = np.tile(np.eye(3), (2, 1, 1)), np.arange(6.0).reshape(2, 3)
    g3 = PoseGraph(3, np.arange(2), R=R, t=t, i=[0], j=[1], zR=R[:1], zt=t[:1],
                   info=np.eye(6)[None])
    for name, want in (("R", R), ("t", t), ("zR", R[:1]), ("zt", t[:1])):
        np.testing.assert_array_equal(getattr(g3, name), want)
    c = g3.copy()
    c.R[1, 0, 0], c.t[1, 0] = 5.0, 9.0
    assert g3.R[1, 0, 0] == 1.0 and g3.t[1, 0] == 3.0
    with pytest.raises(AttributeError, match=r"a 2D pose graph has no `R` \(it has poses, z\)"):
        _ = g.R
    with pytest.raises(AttributeError, match=r"has no `z` \(it has R, t, zR, zt\)"):
        _ = g3.z


def test_a_disconnected_graph_names_a_vertex_outside_the_first_ones_part():
    """Poses 0–2 and 1–3 linked: vertex 1 (id 11) is the first outside pose 0's part."""
    g = PoseGraph(2, np.array([10, 11, 12, 13]), poses=np.zeros((4, 3)), i=np.array([0, 1]),
                  j=np.array([2, 3]), z=np.zeros((2, 3)), info=np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(DataError, match="2 disconnected parts: no chain of edges links vertex "
                                        "11 to vertex 10"):
        check_connected(g)
    # edges given only one way round (j → i) still connect
    g.i, g.j = np.array([2, 3, 1]), np.array([0, 1, 2])
    g.z, g.info = np.zeros((3, 3)), np.tile(np.eye(3), (3, 1, 1))
    check_connected(g)


def test_nearest_psd_judges_each_matrix_by_its_own_scale():
    """An eigenvalue −1e-5 is negative for a matrix whose largest is 1 (below −1e-9 of it)
    whatever the scale of the other matrices in the stack (one with 1e6 here)."""
    big, small = np.diag([1e6, 1.0, 1.0]), np.diag([1.0, 1.0, -1e-5])
    out, n = nearest_psd(np.stack([big, small]))
    assert n == 1
    np.testing.assert_array_equal(out, np.stack([big, np.diag([1.0, 1.0, 0.0])]))


def test_huber_weight_between_the_width_and_one():
    """Huber's weight is k/d for k < d < 1 as well (k = 0.5, d = 0.8: 0.625), GTSAM's."""
    w = _weights(np.array([0.64]), "huber", 0.5)[0]
    assert w == pytest.approx(0.625, rel=1e-15)
    assert w == pytest.approx(gtsam.noiseModel.mEstimator.Huber.Create(0.5).weight(0.8),
                              rel=1e-12)


def test_graph_errors_default_kernel_width_is_three():
    """graph_error with a kernel and no width uses 3 Mahalanobis units, as OptimizeConfig
    does: GTSAM's Huber(3) and Cauchy(3) errors of the same graph."""
    g = _graph_2d(seed=2, noise=0.3)
    for kind in ("huber", "cauchy"):
        fg, v = _gtsam(g, kind, 3.0)
        assert graph_error(g, kind) == pytest.approx(fg.error(v), rel=1e-12)
        assert graph_error(g, kind) < 0.99 * graph_error(g)


def _consistent_2d() -> PoseGraph:
    """The loop graph with measurements taken from its own poses, all headings 0 (a step of
    exactly 0 then leaves every pose as it is): at its optimum, error 0."""
    g = _graph_2d(seed=4)
    g.poses = np.column_stack([np.arange(6.0), np.arange(6.0) % 2, np.zeros(6)])
    g.z = se2_between(g.poses[g.i], g.poses[g.j])
    return g


def test_a_graph_at_its_optimum_comes_back_unchanged_after_one_iteration(progress_log):
    """Error 0 at the start: the one iteration finds no damping up to 1e10 that lowers it,
    so the optimiser stops converged, its history the single error 0, its poses the given
    ones to the bit, one "back end" bar with no tick, and it says how long it took."""
    g = _consistent_2d()
    assert graph_error(g) == 0.0
    t0 = time.perf_counter()
    res = optimize(g, OptimizeConfig(initialization="file"), progress=progress_log)
    t1 = time.perf_counter()
    assert (res.iterations, res.converged, res.history) == (1, True, [0.0])
    assert res.initial_error == res.start_error == res.final_error == 0.0
    assert res.not_psd_edges == 0 and isinstance(res.not_psd_edges, int)
    np.testing.assert_array_equal(res.graph.poses, g.poses)
    assert res.graph is not g
    assert progress_log.bars == [{"label": "back end", "total": None, "done": 0,
                                  "counters": {}}]
    assert 0.0 <= res.time_s <= t1 - t0


def test_the_iterations_tick_the_bar_with_each_error_reached(progress_log):
    """Each accepted step ticks the "back end" bar once with the error reached, which is
    the history's next entry, graph_error of the poses it stops at; max_iterations=1 stops
    after one step, not converged."""
    g = _graph_2d(seed=3, noise=0.05)
    res = optimize(g, OptimizeConfig(initialization="file"), progress=progress_log)
    h = res.history
    assert len(h) >= 3 and all(np.diff(h) < 0) and res.converged
    assert h[0] == res.initial_error == res.start_error == graph_error(g)
    assert h[-1] == res.final_error == graph_error(res.graph)
    assert progress_log.ticks == [("back end", None, 1, {"error": e}) for e in h[1:]]
    assert res.iterations in (len(h) - 1, len(h))
    one = optimize(g, OptimizeConfig(initialization="file", max_iterations=1))
    assert (one.iterations, one.converged, one.history) == (1, False, h[:2])
    assert res.not_psd_edges == one.not_psd_edges == 0
    # an indefinite information matrix is counted (and projected) before the iterations
    g.info = g.info.copy()
    ev, V = np.linalg.eigh(g.info[4])
    g.info[4] = V @ np.diag([-1.0, *ev[1:]]) @ V.T
    assert optimize(g, OptimizeConfig(initialization="file")).not_psd_edges == 1


def test_the_stopping_rule_is_the_decrease_below_either_tolerance():
    """With both tolerances 0 the optimiser runs until no step lowers the error (history
    H). With a tolerance it stops after the first step whose decrease H[k−1] − H[k] is
    strictly below the absolute tolerance or below the relative one times H[k−1]: set
    to a decrease seen, it stops at the first smaller one, not at that one."""
    g = _graph_2d(seed=3, noise=0.05, scale=5e4)     # errors of 10³–10⁴: the rule is relative
    full = optimize(g, OptimizeConfig(initialization="file", absolute_tolerance=0.0,
                                      relative_tolerance=0.0))
    H = np.array(full.history)
    dec = H[:-1] - H[1:]
    assert full.converged and len(H) >= 4 and all(dec[:3] > 0)
    for k in (0, 1):
        for kind in ("absolute", "relative"):
            if kind == "absolute":
                tol = dec[k]
                stop = np.nonzero(dec < tol)[0]
                cfg = OptimizeConfig(initialization="file", absolute_tolerance=tol,
                                     relative_tolerance=0.0)
            else:
                tol = dec[k] / H[k]
                stop = np.nonzero(dec < tol * H[:-1])[0]
                cfg = OptimizeConfig(initialization="file", absolute_tolerance=0.0,
                                     relative_tolerance=tol)
            res = optimize(g, cfg)
            assert stop.size and stop[0] > k, (kind, k)
            assert res.history == list(H[:stop[0] + 2]), (kind, k)
            assert res.iterations == stop[0] + 1 and res.converged


def test_a_robust_run_reports_robust_errors():
    """With a kernel (Cauchy, width 0.7) every error the optimiser reports is the kernel's:
    the given poses', the start's, each step's and the final one, as graph_error computes
    them with that kernel and width; the rotation start is judged by the kernel too."""
    g = _graph_2d(seed=6, noise=0.3)
    for kind in ("cauchy", "huber"):
        res = optimize(g, OptimizeConfig(initialization="file", robust=kind, robust_width=0.7))
        e = graph_error(g, kind, 0.7)
        assert e < 0.9 * graph_error(g)
        assert res.initial_error == res.start_error == res.history[0] == e
        assert res.final_error == res.history[-1] == graph_error(res.graph, kind, 0.7)
        rot = optimize(g, OptimizeConfig(robust=kind, robust_width=0.7))
        assert rot.initial_error == e and rot.start_error <= e


def test_the_rotation_start_is_taken_when_its_robust_error_is_lower():
    """The rotation initialisation replaces poses far off (0.3) when the kernel's error of
    its poses is below the given poses' (though its plain least-squares error is not)."""
    g = _graph_2d(seed=0, noise=0.3)
    g.poses = g.poses + np.vstack([np.zeros(3), np.random.default_rng(0).normal(0, 0.3, (5, 3))])
    init = g.copy()
    initialize_rotations_2d(init)
    for kind, width in (("huber", 0.3), ("cauchy", 1.0)):
        e_init = graph_error(init, kind, width)
        assert e_init < graph_error(g, kind, width) < graph_error(init)
        res = optimize(g, OptimizeConfig(robust=kind, robust_width=width, max_iterations=1))
        assert res.initial_error == graph_error(g, kind, width)
        assert res.start_error == res.history[0] == e_init


def test_two_poses_and_one_edge_meet_the_measurement():
    """The smallest graph: X₁ = X₀ · Z after optimising (GTSAM's compose); fewer poses or
    no edge are refused."""
    z = np.array([[1.5, -0.5, 0.4]])
    g = PoseGraph(2, np.arange(2), poses=np.array([[0.3, 0.2, 0.1], [0.0, 0.0, 0.0]]),
                  i=[0], j=[1], z=z, info=np.eye(3)[None])
    res = optimize(g, OptimizeConfig(initialization="file"))
    want = gtsam.Pose2(*g.poses[0]).compose(gtsam.Pose2(*z[0]))
    np.testing.assert_allclose(res.graph.poses[1], [want.x(), want.y(), want.theta()],
                               atol=1e-9)
    np.testing.assert_allclose(res.graph.poses[0], g.poses[0], rtol=0, atol=1e-15)
    for bad in (PoseGraph(2, np.arange(2), poses=np.zeros((2, 3))),
                PoseGraph(2, np.arange(1), poses=np.zeros((1, 3)), i=[0], j=[0], z=z,
                          info=np.eye(3)[None])):
        with pytest.raises(DataError, match="at least two poses and one edge"):
            optimize(bad)


def _lstsq(residual, n_unknowns: int) -> np.ndarray:
    """The least-squares minimiser of a linear (affine) residual function, its matrix read
    off column by column as residual(e_k) − residual(0)."""
    r0 = residual(np.zeros(n_unknowns))
    A = np.column_stack([residual(e) - r0 for e in np.eye(n_unknowns)])
    return np.linalg.lstsq(A, -r0, rcond=None)[0]


def _with_a_faint_pose(g: PoseGraph, infos) -> PoseGraph:
    """g with a pose 6 hung on poses 2 and 4 by two edges of the given (faint) information
    and disagreeing measurements (its place is their weighted compromise)."""
    d = 3 if g.dim == 2 else 6
    i, j = np.r_[g.i, 2, 4], np.r_[g.j, 6, 6]
    info = np.concatenate([g.info, np.array(infos)[:, None, None] * np.eye(d)])
    if g.dim == 2:
        z = np.vstack([g.z, [1.0, 0.5, 0.3], [-1.0, 0.4, -0.2]])
        return PoseGraph(2, np.arange(7), poses=np.vstack([g.poses, np.zeros(3)]), i=i, j=j,
                         z=z, info=info)
    zR = np.concatenate([g.zR, Rotation.from_rotvec([[0.3, 0.1, 0.0], [0.0, -0.2, 0.5]])
                         .as_matrix()])
    zt = np.vstack([g.zt, [1.0, 0.5, 0.3], [-1.0, 0.4, -0.2]])
    return PoseGraph(3, np.arange(7), R=np.concatenate([g.R, np.eye(3)[None]]),
                     t=np.vstack([g.t, np.zeros(3)]), i=i, j=j, zR=zR, zt=zt, info=info)


def _noisy_weights(g: PoseGraph, seed: int) -> PoseGraph:
    """Information matrices scaled by factors 0.05–5 (some entries well below 1)."""
    g.info = g.info * np.random.default_rng(seed).uniform(0.05, 5.0, len(g.i))[:, None, None]
    return g


def test_rotation_initialisation_2d_is_the_weighted_chordal_least_squares():
    """initialize_rotations_2d: the rotations' (cos, sin) minimise Σ I_θθ |u_j − Rot(z_θ) u_i|²
    with the first pose's held, θ = atan2(u); then the positions minimise
    Σ ½(I_xx + I_yy) |t_j − t_i − Rot(θ_i) z_xy|² with the first pose's held; information
    below 1e-12 counts as 1e-12 (pose 6 hangs on a 1e-13 and a 3e-12 edge). The yardstick:
    dense least squares of those residuals."""
    for g in (_noisy_weights(_graph_2d(seed=7, noise=0.1), 7),
              _with_a_faint_pose(_noisy_weights(_graph_2d(seed=8, noise=0.1), 8),
                                 [1e-13, 3e-12])):
        n = g.n
        w2 = np.maximum(g.info[:, 2, 2], 1e-12)
        wt2 = np.maximum(0.5 * (g.info[:, 0, 0] + g.info[:, 1, 1]), 1e-12)
        u0 = np.array([np.cos(g.poses[0, 2]), np.sin(g.poses[0, 2])])

        def rot_res(x, w2=w2, g=g, u0=u0):
            u = np.vstack([u0, x.reshape(-1, 2)])
            return np.concatenate([np.sqrt(w2[e]) * (u[g.j[e]] - _rot(g.z[e, 2]) @ u[g.i[e]])
                                   for e in range(len(g.i))])

        u = np.vstack([u0, _lstsq(rot_res, 2 * (n - 1)).reshape(-1, 2)])
        theta = np.arctan2(u[:, 1], u[:, 0])

        def pos_res(x, wt2=wt2, g=g, theta=theta):
            t = np.vstack([g.poses[0, :2], x.reshape(-1, 2)])
            return np.concatenate([np.sqrt(wt2[e]) * (t[g.j[e]] - t[g.i[e]]
                                                      - _rot(theta[g.i[e]]) @ g.z[e, :2])
                                   for e in range(len(g.i))])

        xy = np.vstack([g.poses[0, :2], _lstsq(pos_res, 2 * (n - 1)).reshape(-1, 2)])
        got = g.copy()
        initialize_rotations_2d(got)
        np.testing.assert_allclose(got.poses[:, 2], theta, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.poses[:, :2], xy, rtol=0, atol=1e-8)
        np.testing.assert_array_equal(got.poses[0], g.poses[0])


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_rotation_initialisation_3d_is_the_projected_chordal_least_squares():
    """initialize_rotations_3d: the matrices minimising Σ (tr I_ωω / 3) ‖R_j − R_i Z‖²_F (the
    first held), each projected onto SO(3) (its polar factor, scipy), then the translations
    minimising Σ (tr I_vv / 3) |t_j − t_i − R_i z_t|² (the first held); information below
    1e-12 counts as 1e-12. The yardstick: dense least squares of those residuals."""
    for g in (_noisy_weights(_graph_3d(seed=7, noise=0.1), 7),
              _with_a_faint_pose(_noisy_weights(_graph_3d(seed=8, noise=0.1), 8),
                                 [1e-13, 3e-12])):
        n = g.n
        w2 = np.maximum(np.trace(g.info[:, :3, :3], axis1=1, axis2=2) / 3, 1e-12)
        wt2 = np.maximum(np.trace(g.info[:, 3:, 3:], axis1=1, axis2=2) / 3, 1e-12)

        def rot_res(x, w2=w2, g=g):
            M = np.concatenate([g.R[:1], x.reshape(-1, 3, 3)])
            return np.concatenate([np.sqrt(w2[e]) * (M[g.j[e]] - M[g.i[e]] @ g.zR[e]).ravel()
                                   for e in range(len(g.i))])

        M = _lstsq(rot_res, 9 * (n - 1)).reshape(-1, 3, 3)
        R = np.concatenate([g.R[:1], [scipy.linalg.polar(m)[0] for m in M]])
        assert np.all(np.linalg.det(R) > 0)

        def pos_res(x, wt2=wt2, g=g, R=R):
            t = np.vstack([g.t[:1], x.reshape(-1, 3)])
            return np.concatenate([np.sqrt(wt2[e]) * (t[g.j[e]] - t[g.i[e]] - R[g.i[e]] @ g.zt[e])
                                   for e in range(len(g.i))])

        t = np.vstack([g.t[:1], _lstsq(pos_res, 3 * (n - 1)).reshape(-1, 3)])
        got = g.copy()
        initialize_rotations_3d(got)
        # (pose 6's 1e-12 weights cost the solvers a few digits)
        np.testing.assert_allclose(got.R, R, rtol=0, atol=1e-7)
        np.testing.assert_allclose(got.t, t, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(got.R[0], g.R[0])
        np.testing.assert_array_equal(got.t[0], g.t[0])


def _relative_log(pa, pb, rel):
    """The right perturbation ξ of b⁻¹·a away from rel: Logmap(rel⁻¹ · b⁻¹ · a), GTSAM's."""
    return gtsam.Pose2.Logmap(rel.between(pb.between(pa)))


def test_relative_covariances_are_the_inverse_of_gtsams_hessian_propagated():
    """relative_covariances equals the yardstick: the dense inverse of GTSAM's Hessian of
    the linearised graph (first pose left out; Huber weights at width 3, the default, or
    Cauchy at 0.4), its 6 × 6 blocks of (a, b) propagated through the Jacobian of
    b⁻¹·a's right perturbation in those of a and b (central differences of GTSAM's Pose2
    between, Expmap and Logmap); pairs touching pose 1 and the fixed pose 0, in
    either order, given as floats too; each covariance exactly symmetric."""
    g = _graph_2d(seed=9, noise=0.005, scale=2e4)
    a = np.array([1, 5, 3, 0, 2, 4])
    b = np.array([4, 1, 0, 2, 1, 3])
    for kind, width in (("huber", None), ("cauchy", 0.4), ("none", None)):
        fg, v = _gtsam(g, kind, 3.0 if width is None else width)
        order = gtsam.Ordering()
        for k in range(g.n):
            order.push_back(k)
        Sigma = np.zeros((3 * g.n, 3 * g.n))
        Sigma[3:, 3:] = np.linalg.inv(fg.linearize(v).hessian(order)[0][3:, 3:])
        if width is None:
            S = relative_covariances(g, a, b, kind) if kind != "none" else \
                relative_covariances(g, a, b)
        else:
            S = relative_covariances(g, a, b, kind, width)
        for k in range(len(a)):
            pa, pb = v.atPose2(int(a[k])), v.atPose2(int(b[k]))
            rel = pb.between(pa)
            J = np.hstack([
                central(lambda d, pa=pa, pb=pb, rel=rel:
                        _relative_log(pa.compose(gtsam.Pose2.Expmap(d)), pb, rel), np.zeros(3)),
                central(lambda d, pa=pa, pb=pb, rel=rel:
                        _relative_log(pa, pb.compose(gtsam.Pose2.Expmap(d)), rel), np.zeros(3))])
            idx = np.r_[3 * a[k]:3 * a[k] + 3, 3 * b[k]:3 * b[k] + 3]
            want = J @ Sigma[np.ix_(idx, idx)] @ J.T
            np.testing.assert_allclose(S[k], want, rtol=0, atol=2e-3 * np.abs(want).max(),
                                       err_msg=f"{kind} pair {k}")
        np.testing.assert_array_equal(S, np.swapaxes(S, 1, 2))
    np.testing.assert_array_equal(relative_covariances(g, a.astype(float), b.astype(float)),
                                  relative_covariances(g, a, b))


def test_gauss_newton_from_no_damping_ends():
    """lambda_initial = 0 (undamped Gauss–Newton) ends: at the optimum the rejected steps
    raise the damping from 0 (it used to stay 0 for ever); a pose held only by an edge of
    zero information leaves the undamped matrix singular (SuperLU refuses it), the damped
    one takes the step: pose 1 meets its measurement (1, 0, 0) from pose 0 at the origin,
    pose 2, which nothing pins, stays where it was."""
    g = _consistent_2d()
    res = optimize(g, OptimizeConfig(initialization="file", lambda_initial=0.0))
    assert (res.iterations, res.converged, res.history) == (1, True, [0.0])
    poses = np.array([[0.0, 0.0, 0.0], [1.2, 0.1, 0.1], [2.0, 0.3, 0.0]])
    g = PoseGraph(2, np.arange(3), poses=poses, i=[0, 1], j=[1, 2],
                  z=[[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], info=[10 * np.eye(3), np.zeros((3, 3))])
    res = optimize(g, OptimizeConfig(initialization="file", lambda_initial=0.0))
    assert res.converged and res.final_error < 1e-20
    np.testing.assert_allclose(res.graph.poses[1], [1.0, 0.0, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(res.graph.poses[2], poses[2])
