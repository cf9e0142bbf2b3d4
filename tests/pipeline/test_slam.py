"""Offline 2D SLAM: accuracy against ground truth, no false loops in look-alike corridors,
map files other tools read, the classic CARMEN logs."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap_ros2.reader import read_ros2_messages
from scipy import ndimage
from scipy.spatial import cKDTree

from loctool.cli.main import run
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.config import load_config
from loctool.formats.gridmap import read_grid_map
from loctool.formats.results import write_table
from loctool.formats.trajectory import read_tum
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.geometry import quat_to_yaw
from loctool.pipeline.mapping import PoseSource, build_grid_map, build_line_map, choose_lidar
from loctool.pipeline.posegraph import se2_between
from loctool.pipeline.progress import Tick
from loctool.pipeline.results import Table, Trajectory
from loctool.pipeline.slam2d import (
    IcpConfig,
    SlamConfig,
    Target,
    _verify,
    correlative_search,
    icp,
    scan_point_sets,
    stream_scan_points,
    transform,
)
from loctool.pipeline.stages import BuildMapStage

REPO = Path(__file__).resolve().parents[2]
OFFICE = REPO / "samples/office/run_000/log.mcap"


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
    r = loctool("build-map", OFFICE, "-o", out, "--mcap")
    assert r.code == 0, r
    assert r.out.startswith("map ") and f"; {out}" in r.out and r.err == ""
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
    # result.mcap: the accepted closures between the keyframe scans' trajectory positions
    tum_st, pos, _ = read_tum(out / "trajectory.tum")
    with open(out / "loop_closures.csv", newline="") as fh:
        acc = [r for r in csv.DictReader(fh) if r["accepted"] == "1"]
    k = np.searchsorted(tum_st, [int(r["stamp_a_ns"]) for r in acc])
    j = np.searchsorted(tum_st, [int(r["stamp_b_ns"]) for r in acc])
    msgs = {x.channel.topic: x.ros_msg for x in read_ros2_messages(str(out / "result.mcap"))}
    pts = np.array([[p.x, p.y] for p in msgs["/loop_closures"].markers[0].points])
    assert np.allclose(pts, np.column_stack([pos[k, :2], pos[j, :2]]).reshape(-1, 2),
                       atol=1e-8)
    assert m["result_mcap"]["/tf"] == m["scans"] and m["result_mcap"]["/map"] == 1


@pytest.fixture(scope="module")
def parallel_sim(tmp_path_factory):
    sim = tmp_path_factory.mktemp("parallel") / "sim"
    assert run(["-q", "simulate", "parallel", "-o", str(sim)]) == 0
    return sim


def _false_loops(out, sim):
    """Accepted closures whose relative pose disagrees with the truth by more than 30 cm."""
    ds = load_dataset(sim / "run_000" / "log.mcap")
    gt = ds.get("ground_truth")
    stamps = np.array(gt.stamps)
    truth = np.column_stack([np.array(gt["position"])[:, :2],
                             quat_to_yaw(np.array(gt["orientation"]))])
    bad = 0
    with open(out / "loop_closures.csv") as fh:
        rows = [r for r in csv.DictReader(fh) if r["accepted"] == "1"]
    for r in rows:
        a = truth[np.searchsorted(stamps, int(r["stamp_a_ns"]))]
        b = truth[np.searchsorted(stamps, int(r["stamp_b_ns"]))]
        rel = se2_between(b, a)
        bad += np.hypot(rel[0] - float(r["x"]), rel[1] - float(r["y"])) > 0.3
    return int(bad), len(rows)


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_map_frame_anchored_to_the_ground_truth(loctool, tmp_path):
    """slam.anchor=ground_truth: the trajectory and map are in the truth's frame, so the
    trajectory compares with the truth without alignment: evo's APE (no alignment,
    translation part) of trajectory.tum against the log's ground truth is the run's ATE."""
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    log = OFFICE
    out = tmp_path / "m"
    r = loctool("build-map", log, "-o", out, "--set", "slam.anchor=ground_truth")
    assert r.code == 0, r
    m = _metrics(out)
    assert m["map_frame"] == "ground_truth"
    gt = load_dataset(log).get("ground_truth")
    q = np.array(gt["orientation"])                     # x y z w
    ref = PoseTrajectory3D(positions_xyz=np.array(gt["position"]),
                           orientations_quat_wxyz=q[:, [3, 0, 1, 2]],
                           timestamps=np.array(gt.stamps) * 1e-9)
    est = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    n = est.num_poses
    # the scans are stamped at ground-truth samples: every pose is matched, none interpolated
    ref, est = sync.associate_trajectories(ref, est, max_diff=1e-3)
    assert est.num_poses == n == m["scans"]
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert m["ate_rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse),
                                            rel=1e-6)
    g = read_grid_map(out / "map.yaml")
    pos = est.positions_xyz
    assert g.origin[0] < pos[:, 0].min() and g.origin[1] < pos[:, 1].min()


# -- the runner, as a library call ---------------------------------------------------------

class Bars:
    """A Progress that records every bar: its label, total, the units ticked, the last
    counters shown."""

    def __init__(self) -> None:
        self.bars: list[dict[str, Any]] = []

    @contextlib.contextmanager
    def __call__(self, label: str, total: int | None = None) -> Iterator[Tick]:
        bar: dict[str, Any] = {"label": label, "total": total, "done": 0, "counters": {}}
        self.bars.append(bar)

        def tick(n: int = 1, **counters: Any) -> None:
            bar["done"] += n
            bar["counters"].update(counters)

        yield tick


#: the office sample mapped quickly: fewer keyframes, a coarser grid, a sparser search
FAST = ["slam.loop.rounds=2", "slam.loop.every=6", "slam.loop.max_candidates=1",
        "slam.keyframe_distance=0.8", "slam.keyframe_angle=0.5", "slam.voxel=0.1",
        "slam.resolution=0.1", "slam.anchor=ground_truth"]


@pytest.fixture(scope="module")
def office_map():
    cfg = load_config(BuildMapStage, [], FAST)
    ds = load_dataset(OFFICE, ReadOptions(cfg.ingest, cfg.robot))
    bars = Bars()
    return ds, cfg, build_grid_map(ds, cfg, bars), bars


def test_every_slam_stage_has_a_bar_that_ends_full(office_map):
    """One bar per stage: the front end over every scan, each loop-closure round over its
    searching keyframes (candidates and closures beside it), each back end by iteration,
    the map over its rays; a bar with a total ends exactly there."""
    _, _, res, bars = office_map
    labels = [b["label"] for b in bars.bars]
    assert labels[0] == "front end" and labels[-1] == "map"
    assert labels[1:-1] == [x for r in (1, 2) for x in (f"loop closure, round {r}",
                                                          "back end")][:len(labels) - 2]
    for b in bars.bars:
        if b["total"] is None:
            assert b["label"] == "back end" and b["done"] >= 1 and "error" in b["counters"]
        else:
            assert b["done"] == b["total"] > 0, b
    assert bars.bars[0]["total"] == res.metrics["scans"]
    assert bars.bars[0]["counters"]["keyframes"] == res.metrics["keyframes"]
    rounds = [b for b in bars.bars if b["label"].startswith("loop closure")]
    assert sum(b["counters"]["closures"] for b in rounds) == res.metrics["closures_accepted"]
    assert sum(b["counters"]["candidates"] for b in rounds) == len(
        res.tables["loop_closures.csv"])


def test_grid_map_runner_returns_every_artefact(office_map):
    """build_grid_map hands back what the run folder gets, without touching a file: a pose
    per scan, the grid, the keyframes' graph, loop_closures.csv as a table (csv-module
    line ends) and the accepted closures as markers between the keyframe scans' positions
    (what result.mcap showed when it read them back from the folder's files)."""
    _, _, res, _ = office_map
    tr, m = res.trajectory, res.metrics
    assert len(tr.stamps) == m["scans"] and res.grid.resolution == 0.1
    assert res.graph.dim == 2 and res.graph.n == m["keyframes"]
    t = res.tables["loop_closures.csv"]
    assert list(t.columns) == ["stamp_a_ns", "stamp_b_ns", "x", "y", "theta", "inliers",
                               "rmse_m", "accepted", "reason"] and t.crlf
    acc = np.array(t.columns["accepted"]) == 1
    assert acc.sum() == m["closures_accepted"] >= 3
    k = np.searchsorted(tr.stamps, np.asarray(t.columns["stamp_a_ns"])[acc])
    j = np.searchsorted(tr.stamps, np.asarray(t.columns["stamp_b_ns"])[acc])
    seg = res.markers["/loop_closures"].segments
    assert np.array_equal(seg, np.hstack([tr.positions[k, :2], tr.positions[j, :2]]))
    # the graph's vertices are the keyframe scans' poses, in the map frame
    d, _ = cKDTree(tr.positions[:, :2]).query(res.graph.poses[:, :2])
    assert d.max() < 1e-9
    assert res.figures["build_map.png"].kind == "slam" and m["map_frame"] == "ground_truth"
    assert m["ate_rmse_m"] < 0.05


def test_lidar_choice(office_map):
    ds = office_map[0]
    assert choose_lidar(ds, "auto") == "2d" and choose_lidar(ds, "3d") == "3d"


def test_ground_truth_anchor_without_truth_is_refused_before_the_slam(office_map):
    """slam.anchor ground_truth on a log without ground truth: one DataError naming the
    log and the key, raised before minutes of SLAM rather than after (no bar opened)."""
    ds, cfg, _, _ = office_map
    no_truth = dataclasses.replace(ds, selected={k: v for k, v in ds.selected.items()
                                                 if k != "ground_truth"})
    bars = Bars()
    with pytest.raises(DataError, match=r"log\.mcap: slam\.anchor is ground_truth but the "
                                        r"log has no ground-truth stream; use "
                                        r"slam\.anchor=first_scan"):
        build_grid_map(no_truth, cfg, bars)
    assert bars.bars == []


def _scan_points_one_scan(r, a, mount, rmin, rmax, voxel):
    """The per-scan conversion as build-map did it before (the reference)."""
    ok = np.isfinite(r) & (r >= rmin) & (r <= rmax)
    r, a = r[ok], a[ok] + mount[2]
    p = np.column_stack([mount[0] + r * np.cos(a), mount[1] + r * np.sin(a)])
    if voxel > 0 and len(p):
        key = np.floor(p / voxel).astype(np.int64)
        _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
        p = p[np.sort(first)]
    return p


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.05, 0.3]))
def test_all_scans_at_once_equal_one_scan_at_a_time(seed, voxel):
    """Every scan's points from one vectorised pass are, bit for bit, each scan converted
    alone: NaN, inf and out-of-range beams dropped, empty scans kept empty, the first
    point of each voxel of each scan kept."""
    rng = np.random.default_rng(seed)
    n = rng.integers(0, 40, rng.integers(1, 8))
    bounds = np.r_[0, np.cumsum(n)]
    ranges = rng.uniform(-1, 12, bounds[-1])
    ranges[rng.random(bounds[-1]) < 0.1] = np.nan
    ranges[rng.random(bounds[-1]) < 0.1] = np.inf
    angles = rng.uniform(-np.pi, np.pi, bounds[-1])
    rmax = rng.uniform(2, 11, len(n))
    mount = (0.1, -0.05, 0.2)
    got = scan_point_sets(ranges, angles, bounds, mount, 0.1, rmax, voxel)
    assert len(got) == len(n)
    for k in range(len(n)):
        s = slice(bounds[k], bounds[k + 1])
        want = _scan_points_one_scan(ranges[s], angles[s], mount, 0.1, rmax[k], voxel)
        assert np.array_equal(got[k], want)


def test_scan_points_lie_on_the_walls_the_beams_hit():
    """A laser at (0.3, −0.2) in base_link, turned 0.4 rad, in a 4 m × 3 m room around
    base_link's origin (walls x = ±2, y = ±1.5): each beam's range is cast to the walls by
    hand in the laser's frame; the end points scan_point_sets returns lie on the walls in
    base_link to 1e-12, in beam order; beams beyond rmax (2.5 m: the far corners) are
    dropped; a 0.5 m voxel keeps one point per cell, the first of each."""
    mount = (0.3, -0.2, 0.4)
    a = np.linspace(-np.pi, np.pi, 360, endpoint=False)
    world = a + mount[2]                   # each beam's direction in base_link
    dx, dy = np.cos(world), np.sin(world)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (2 - mount[0]) / dx, (-2 - mount[0]) / dx)
        ty = np.where(dy > 0, (1.5 - mount[1]) / dy, (-1.5 - mount[1]) / dy)
    r = np.minimum(tx, ty)
    bounds = np.array([0, a.size])
    (p,) = scan_point_sets(r, a, bounds, mount, 0.1, np.array([2.5]), 0.0)
    kept = r <= 2.5
    assert len(p) == kept.sum() and 0 < kept.sum() < a.size
    on_x = np.isclose(np.abs(p[:, 0]), 2.0, rtol=0, atol=1e-12)
    on_y = np.isclose(np.abs(p[:, 1]), 1.5, rtol=0, atol=1e-12)
    assert np.all(on_x | on_y)
    np.testing.assert_allclose(np.arctan2(p[:, 1] - mount[1], p[:, 0] - mount[0]),
                               np.angle(np.exp(1j * world[kept])), atol=1e-12)
    (v,) = scan_point_sets(r, a, bounds, mount, 0.1, np.array([2.5]), 0.5)
    seen, first = set(), []
    for q in p:                            # the first point met in each 0.5 m cell
        cell = tuple(np.floor(q / 0.5).astype(int))
        if cell not in seen:
            seen.add(cell)
            first.append(q)
    np.testing.assert_array_equal(v, np.array(first))


def test_stream_points_equal_the_scans_one_by_one(office_map):
    ds, cfg, _, _ = office_map
    scans = ds.require("scan")
    idx = np.arange(0, len(scans), 7)
    got = stream_scan_points(scans, idx, (0.1, 0.0, 0.0), cfg.slam)
    for p, k in zip(got, idx):
        sc = scans.scan(int(k))
        want = _scan_points_one_scan(np.asarray(sc.ranges, float), sc.angles, (0.1, 0.0, 0.0),
                                     cfg.slam.range_min,
                                     min(cfg.slam.range_max, sc.range_max - 1e-3),
                                     cfg.slam.voxel)
        assert np.array_equal(p, want)


def test_loop_closure_reasons_with_commas_read_back(tmp_path):
    """loop_closures.csv is CSV the csv module reads back: a rejection reason holding a
    comma or a quote is quoted, rows end in \\r\\n as they always did."""
    reasons = ["accepted", "moves the keyframe 2.10 m 3.0 deg, 4.2 sigma > 3.0 of its "
               "uncertainty", 'registration failed: "no points"']
    write_table(tmp_path / "c.csv", Table({"stamp_a_ns": np.array([1, 2, 3]),
                                           "x": np.array([0.5, 1.0, -2.0]),
                                           "reason": reasons},
                                          {"stamp_a_ns": "%d", "x": "%.6f"}, crlf=True))
    raw = (tmp_path / "c.csv").read_bytes()
    assert raw.count(b"\r\n") == 4 and raw.startswith(b"stamp_a_ns,x,reason\r\n1,0.500000,")
    with open(tmp_path / "c.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["reason"] for r in rows] == reasons and rows[2]["x"] == "-2.000000"


def test_line_map_runner(office_map):
    """--type lines as a library call: the log's ground truth as the poses, a bar over the
    scans, only features at or above the credibility threshold kept; poses that miss every
    scan, or a stream that is no pose stream, refused with the reason."""
    ds, cfg, _, _ = office_map
    bars = Bars()
    res = build_line_map(ds, PoseSource("ground_truth"), cfg, np.random.default_rng(0), bars)
    m = res.metrics
    assert bars.bars[-1]["label"] == "line map"
    assert bars.bars[-1]["done"] == bars.bars[-1]["total"] == m["scans"] == m["scans_used"]
    kept = res.line_map
    assert len(kept.map) == m["features"] > 10 and m["features_dropped"] >= 0
    assert (kept.credibility >= cfg.linemap.min_credibility).all()
    assert res.figures["map_lines.png"].kind == "line_map" and res.warnings == []
    far = Trajectory(np.array([0, 10**9]), np.zeros((2, 3)), np.tile([0, 0, 0, 1.0], (2, 1)))
    with pytest.raises(DataError, match=r"no scan of .*log\.mcap lies inside the poses' time "
                                        r"range \(old\.tum\); check the clocks and --poses"):
        build_line_map(ds, PoseSource("old.tum", far), cfg, np.random.default_rng(0))
    with pytest.raises(UsageError, match=r"--poses 'scan': not a TUM file, nor one of the "
                                         r"log's streams ground_truth, odometry"):
        build_line_map(ds, PoseSource("scan"), cfg, np.random.default_rng(0))
