"""Offline 2D SLAM: accuracy against ground truth, no false loops in look-alike corridors,
map files other tools read, the classic CARMEN logs."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from loctool.formats.gridmap import read_grid_map
from loctool.formats.trajectory import read_tum
from loctool.pipeline.slam2d import IcpConfig, Target, icp, transform

REPO = Path(__file__).resolve().parents[1]


def test_icp_recovers_a_known_offset():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 4, 400)
    room = np.vstack([np.column_stack([t, np.zeros_like(t)]),
                      np.column_stack([np.zeros_like(t), t * 0.75]),
                      np.column_stack([t, np.full_like(t, 3.0)])])
    true = np.array([0.3, -0.2, 0.08])
    # the source is the room seen from `true`: points in the source frame
    c, s = np.cos(true[2]), np.sin(true[2])
    d = room - true[:2]
    src = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    src += rng.normal(0, 0.005, src.shape)
    m = icp(src[::3], Target(room, 6), np.zeros(3), IcpConfig())
    assert m.ok and m.inliers > 0.95
    assert np.allclose(m.pose, true, atol=[0.01, 0.01, 0.003])
    assert np.allclose(transform(m.pose, src[::3]), room[::3], atol=0.03)


def _room_scan(true, noise=0.005, seed=0):
    """An L-shaped room with a pillar, and its points seen from pose ``true``."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, 300)
    segs = [((0, 0), (8, 0)), ((8, 0), (8, 3)), ((8, 3), (3, 3)), ((3, 3), (3, 6)),
            ((3, 6), (0, 6)), ((0, 6), (0, 0)), ((5, 1), (5.6, 1)), ((5.6, 1), (5.6, 1.5))]
    room = np.vstack([np.outer(1 - t, p0) + np.outer(t, p1) for p0, p1 in segs])
    c, s = np.cos(true[2]), np.sin(true[2])
    d = room - true[:2]
    src = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])
    return room, src[::3] + rng.normal(0, noise, (len(src[::3]), 2))


def test_correlative_search_is_exhaustive():
    """Branch and bound returns the same best offset as scoring every offset of the
    window (the coarse blocks' maxima bound every offset in them), and recovers a pose
    2 m and 0.3 rad from the guess."""
    from loctool.pipeline.slam2d import correlative_search
    from scipy import ndimage

    true = np.array([2.3, 1.1, 0.3])
    room, src = _room_scan(true)
    guess = true + np.array([-1.6, 1.3, -0.25])
    p = correlative_search(src, room, guess, 2.5, 0.4)
    assert np.hypot(*(p[:2] - true[:2])) < 0.15 and abs(p[2] - true[2]) < 0.01   # cells 0.1
    # brute force on the same score grid, at p's θ
    res = 0.1
    lo = room.min(axis=0) - 2.5 - 2.0
    W, H = np.ceil((room.max(axis=0) + 4.5 - lo) / res).astype(int) + 1
    occ = np.zeros((H, W), bool)
    c = np.floor((room - lo) / res).astype(int)
    occ[c[:, 1], c[:, 0]] = True
    g0 = np.exp(-0.5 * (ndimage.distance_transform_edt(~occ)) ** 2)
    sub = src[np.linspace(0, len(src) - 1, 150).astype(int)]
    q = transform(np.array([guess[0], guess[1], p[2]]), sub)
    ci = np.floor((q - lo) / res).astype(int)
    n = int(np.ceil(2.5 / res))
    scores = {(dx, dy): g0[ci[:, 1] + dy, ci[:, 0] + dx].sum()
              for dx in range(-n, n + 1) for dy in range(-n, n + 1)}
    bx, by = max(scores, key=scores.get)
    assert np.allclose(p[:2], guess[:2] + res * np.array([bx, by]), atol=1e-9)


@pytest.mark.parametrize("uncertain", [True, False])
def test_loop_gate_follows_the_uncertainty(uncertain):
    """A keyframe whose estimate is 1.9 m and 0.2 rad off, beyond the multi-start grid:
    with an uncertainty that covers the error the wide search finds the true relative
    pose and the closure is accepted; with a small one the correction is refused."""
    from loctool.pipeline.slam2d import SlamConfig, _verify

    true = np.array([2.3, 1.1, 0.3])
    room, src = _room_scan(true)
    b_pts = _room_scan(np.zeros(3), seed=1)[1]
    pose = np.array([[0.0, 0.0, 0.0], true + [1.5, -1.2, 0.2]])
    S = np.diag([1.0, 1.0, 0.04]) if uncertain else np.diag([0.01, 0.01, 0.001])
    cfg = SlamConfig()
    cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop, submap=0))  # b alone
    c = _verify(1, 0, pose, [b_pts, src], np.array([0, 1]), cfg, S)
    if uncertain:
        assert c.accepted, c.reason
        assert "wide search" in c.reason
        assert np.hypot(*(c.rel[:2] - true[:2])) < 0.03 and abs(c.rel[2] - true[2]) < 0.005
    else:
        assert not c.accepted


def _metrics(out):
    return json.loads((out / "metrics.json").read_text())


def test_office_loop_is_closed_to_a_few_centimetres(loctool, tmp_path):
    out = tmp_path / "map"
    r = loctool("build-map", REPO / "samples/office/run_000/log.mcap", "-o", out)
    assert r.code == 0, r
    m = _metrics(out)
    assert m["ate_rmse_m"] < 0.05 and m["ate_rmse_odometry_m"] > 10 * m["ate_rmse_m"]
    assert m["closures_accepted"] >= 3
    # outputs other tools read: map_server's map.yaml + PGM, TUM with a pose per scan
    doc = yaml.safe_load((out / "map.yaml").read_text())
    assert doc["image"] == "map.pgm" and doc["resolution"] == 0.05
    g = read_grid_map(out / "map.yaml")
    assert (g.cells == 100).sum() > 1000 and (g.cells == 0).sum() > 10000
    stamps, _, _ = read_tum(out / "trajectory.tum")
    assert stamps.size == m["scans"]
    for name in ("map.png", "build_map.png", "graph.g2o", "loop_closures.csv"):
        assert (out / name).is_file()
    assert m["occupied_near_endpoint_share"] > 0.9 and m["endpoint_to_wall_mean_m"] < 0.03


@pytest.fixture(scope="module")
def parallel_sim(tmp_path_factory):
    from loctool.cli.main import run

    sim = tmp_path_factory.mktemp("parallel") / "sim"
    assert run(["-q", "simulate", "parallel", "-o", str(sim)]) == 0
    return sim


def _false_loops(out, sim):
    """Accepted closures whose relative pose disagrees with the truth by more than 30 cm."""
    from loctool.formats import load_dataset
    from loctool.pipeline.posegraph import se2_between
    from scipy.spatial.transform import Rotation

    ds = load_dataset(sim / "run_000" / "log.mcap")
    gt = ds.get("ground_truth")
    st = np.array(gt.stamps)
    yaw = Rotation.from_quat(np.array(gt["orientation"])).as_euler("ZYX")[:, 0]
    truth = np.column_stack([np.array(gt["position"])[:, :2], yaw])
    bad = 0
    with open(out / "loop_closures.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["accepted"] == "1"]
    for r in rows:
        a = truth[np.searchsorted(st, int(r["stamp_a_ns"]))]
        b = truth[np.searchsorted(st, int(r["stamp_b_ns"]))]
        rel = se2_between(b, a)
        bad += np.hypot(rel[0] - float(r["x"]), rel[1] - float(r["y"])) > 0.3
    return int(bad), len(rows)


@pytest.mark.parametrize("trap", [False, True])
def test_no_false_loop_between_identical_corridors(loctool, tmp_path, parallel_sim, trap):
    """Two look-alike corridors side by side. With the trap set, the search reaches across
    the dividing wall, finds the matches that fit as well as true ones, and the
    consistency check must reject every one of them."""
    out = tmp_path / "map"
    extra = ["--set", "slam.loop.search_radius=6", "--set", "slam.loop.starts=5",
             "--set", "slam.loop.start_step=[1.3,0.2]"] if trap else []
    r = loctool("build-map", parallel_sim / "run_000" / "log.mcap", "-o", out, *extra)
    assert r.code == 0, r
    bad, accepted = _false_loops(out, parallel_sim)
    assert bad == 0 and accepted >= 3
    m = _metrics(out)
    assert m["ate_rmse_m"] < 0.05
    assert m["uncertainty_scale"] == 1.0     # a good front end: the model is not widened
    if trap:
        with open(out / "loop_closures.csv") as fh:
            reasons = [r["reason"] for r in csv.DictReader(fh)]
        assert sum(x.startswith("moves") for x in reasons) >= 20


def test_mit_csail_map_has_single_walls(loctool, tmp_path, shared_data):
    """A CARMEN log with odometry only inside its laser lines: a consistent map."""
    out = tmp_path / "mit"
    r = loctool("build-map", shared_data / "carmen" / "mit-csail.clf.bz2", "-o", out)
    assert r.code == 0, r
    m = _metrics(out)
    # end points on the walls (the mean carries people and glass), walls one or two cells
    assert m["endpoint_to_wall_median_m"] < 0.02 and m["endpoint_to_wall_mean_m"] < 0.05
    # its front end drifts far more than the model says: the closures calibrate that
    assert m["uncertainty_scale"] > 2
    assert m["wall_thickness_m"] < 0.15
    assert m["occupied_near_endpoint_share"] > 0.9
    assert m["closures_accepted"] >= 10


def test_chain_equals_composing_one_step_at_a_time():
    from loctool.pipeline.geometry import chain2, compose2

    rng = np.random.default_rng(1)
    d = rng.normal(0, 0.4, (300, 3))
    step = np.zeros((300, 3))
    step[0] = d[0]
    for k in range(1, 300):
        step[k] = compose2(step[k - 1], d[k])
    assert np.allclose(chain2(d), step, atol=1e-12)


def test_map_frame_anchored_to_the_ground_truth(loctool, tmp_path):
    """slam.anchor=ground_truth: the trajectory and map are in the truth's frame, so the
    trajectory compares with the truth without alignment."""
    from loctool.formats import load_dataset
    from loctool.pipeline.streams import interpolate_poses

    log = REPO / "samples/office/run_000/log.mcap"
    out = tmp_path / "m"
    r = loctool("build-map", log, "-o", out, "--set", "slam.anchor=ground_truth")
    assert r.code == 0, r
    m = _metrics(out)
    assert m["map_frame"] == "ground_truth"
    st, pos, _ = read_tum(out / "trajectory.tum")
    gt = load_dataset(log).get("ground_truth")
    a = interpolate_poses(np.array(gt.stamps), np.array(gt["position"]),
                          np.array(gt["orientation"]), st, 10**9)
    err = np.hypot(*(pos[a.valid, :2] - a.position[a.valid, :2]).T)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(m["ate_rmse_m"], abs=0.005)
    g = read_grid_map(out / "map.yaml")
    assert g.origin[0] < pos[:, 0].min() and g.origin[1] < pos[:, 1].min()
