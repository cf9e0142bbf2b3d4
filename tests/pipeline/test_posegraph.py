"""Pose-graph back end: GTSAM's error definitions number for number, its final errors on
the standard graphs, the file formats, `loctool optimize`."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loctool.formats.graphio import read_graph, write_graph
from loctool.pipeline.posegraph import (
    OptimizeConfig,
    PoseGraph,
    graph_error,
    optimize,
    relative_covariances,
    se2_between,
    se2_compose,
    se2_exp,
    se2_log,
    se3_exp,
    se3_log,
)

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
    assert _loss(m, "none", k)[0] == pytest.approx(0.5 * d * d, rel=1e-12, abs=0)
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
    from loctool.pipeline.errors import DataError
    from loctool.pipeline.posegraph import check_connected

    poses = np.zeros((5, 3))
    z = np.tile([1.0, 0.0, 0.0], (3, 1))
    info = np.tile(np.eye(3), (3, 1, 1))
    ids = np.array([10, 11, 12, 13, 14])
    g = PoseGraph(2, ids, poses=poses, i=np.array([0, 1, 3]), j=np.array([1, 2, 4]), z=z,
                  info=info)
    with pytest.raises(DataError, match=r"falls into 2 disconnected parts: no chain of edges "
                                        r"links vertex 13 to vertex 10 \(the fixed"):
        check_connected(g)
    g.i, g.j = np.array([0, 1, 2, 3]), np.array([1, 2, 3, 4])
    g.z, g.info = np.tile([1.0, 0.0, 0.0], (4, 1)), np.tile(np.eye(3), (4, 1, 1))
    check_connected(g)
