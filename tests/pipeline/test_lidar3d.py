"""3D LiDAR SLAM: kiss-icp odometry, loop closure, SE(3) graph, map.ply and the 2D
projection, on the simulated lidar3d log (PointCloud2 with per-point times)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from loctool.cli.main import run
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.config import load_config
from loctool.formats.graphio import read_graph
from loctool.formats.gridmap import read_grid_map
from loctool.formats.trajectory import read_tum
from loctool.pipeline.lidar3d import (
    KissConfig,
    cloud_frames,
    context_distance,
    kiss_config,
    run_slam3d,
    scan_context,
)
from loctool.pipeline.stages import BuildMapStage
from tests.pipeline.test_slam import Bars

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def lidar_run(tmp_path_factory):
    """The simulated lidar3d run mapped with build-map's automatic choice (no --lidar)."""
    base = tmp_path_factory.mktemp("lidar3d")
    assert run(["-q", "simulate", "lidar3d", "-o", str(base / "sim")]) == 0
    out = base / "map"
    # the simulated sensor reaches 40 m: kiss-icp's voxel rule (max_range / 100) follows
    assert run(["-q", "build-map", str(base / "sim" / "run_000" / "log.mcap"), "-o", str(out),
                "--set", "lidar3d.kiss.max_range=40"]) == 0
    return base, out


@pytest.mark.slow
def test_loop_closed_map_is_accurate(lidar_run):
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    from tests.pipeline.test_evaluate import _log_poses

    base, out = lidar_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["type"] == "lidar3d" and m["deskew"] is True     # chosen automatically
    assert m["ate_rmse_m"] < 0.10                                # the target
    # the figure is evo's APE (SE(3)-aligned) of trajectory.tum against the log's truth
    t, p = _log_poses(base / "sim" / "run_000" / "log.mcap", "/ground_truth")
    ref = PoseTrajectory3D(p[:, :3], p[:, [6, 3, 4, 5]], t)
    est = file_interface.read_tum_trajectory_file(str(out / "trajectory.tum"))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert m["ate_rmse_m"] == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse),
                                            rel=0.05)
    # kiss-icp's odometry alone, reported beside it: the closures made it no worse (0.0734
    # against 0.0751 m when the README's figures were taken; 5% for kiss-icp's threads)
    assert m["ate_rmse_m"] <= 1.05 * m["ate_rmse_odometry_m"] and m["ate_rmse_odometry_m"] < 0.15
    assert m["closures_accepted"] >= 5
    # the closures found the odometry's loop error, and the graph absorbed it
    assert m["loop_drift_after_m"] < m["loop_drift_before_m"]
    with open(out / "loop_closures.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sum(r["accepted"] == "1" for r in rows) == m["closures_accepted"]


def test_outputs_other_tools_read(lidar_run):
    _, out = lidar_run
    m = json.loads((out / "metrics.json").read_text())
    pc = o3d.io.read_point_cloud(str(out / "map.ply"))
    pts = np.asarray(pc.points)
    assert len(pts) == m["map_points"] > 10_000
    # walls 3 m high on a floor at z = 0 (base_link): the map spans the floor to the ceiling
    assert np.percentile(pts[:, 2], 1) < 0.2 and np.percentile(pts[:, 2], 99) > 2.5
    stamps, pos, quat = read_tum(out / "trajectory.tum")
    assert stamps.size == m["frames"]
    kitti = np.loadtxt(out / "trajectory_kitti.txt")
    assert kitti.shape == (m["frames"], 12)
    assert np.allclose(kitti[:, [3, 7, 11]], pos, atol=1e-6)
    g = read_graph(out / "graph.g2o")
    assert g.dim == 3 and g.n == m["keyframes"]
    assert len(g.i) == m["keyframes"] - 1 + m["closures_accepted"]
    grid = read_grid_map(out / "map.yaml")
    assert (grid.cells == 100).sum() > 500 and (grid.cells == 0).sum() > 5000
    assert (out / "build_map.png").is_file()


def test_lidar_3d_on_a_log_without_clouds(loctool, tmp_path):
    r = loctool("build-map", REPO / "samples/office/run_000/log.mcap", "--lidar", "3d",
                "-o", tmp_path / "x")
    assert r.code == 1 and "PointCloud2" in r.err
    assert not (tmp_path / "x").exists()


def test_kiss_config_maps_ours(tmp_path):
    """kiss_config against kiss-icp's own loader given the same settings as a YAML file:
    the voxel size it derives (its max_range / 100 rule) and every field set."""
    from kiss_icp.config import load_config

    k = kiss_config(KissConfig(max_range=40.0, min_range=1.0, deskew=False,
                               max_points_per_voxel=7))
    path = tmp_path / "kiss.yaml"
    path.write_text("data:\n  max_range: 40.0\n  min_range: 1.0\n  deskew: false\n"
                    "mapping:\n  max_points_per_voxel: 7\n")
    theirs = load_config(path)
    assert k.data == theirs.data
    assert k.mapping.voxel_size == theirs.mapping.voxel_size
    assert k.mapping.max_points_per_voxel == theirs.mapping.max_points_per_voxel == 7
    assert kiss_config(KissConfig(voxel_size=0.25)).mapping.voxel_size == 0.25


def test_scan_context_finds_the_yaw_between_two_views():
    rng = np.random.default_rng(0)
    # an irregular room: boxes of different heights around the sensor
    pts = []
    for _ in range(40):
        a, r = rng.uniform(-np.pi, np.pi), rng.uniform(3, 25)
        h = rng.uniform(0.5, 4)
        for z in np.linspace(0, h, 8):
            pts.append([r * np.cos(a), r * np.sin(a), z])
    P = np.array(pts) + rng.normal(0, 0.01, (len(pts), 3))
    yaw = 2 * np.pi * 12 / 60                                    # 12 sectors
    c, s = np.cos(yaw), np.sin(yaw)
    Q = P @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T      # the same place, turned
    A, B = scan_context(Q, 20, 60, 30.0), scan_context(P, 20, 60, 30.0)
    d, shift = context_distance(A, B)
    assert d < 0.1 and shift == 12
    other = scan_context(P[:, [1, 0, 2]] * [1.7, 0.6, 1.0], 20, 60, 30.0)
    assert context_distance(A, other)[0] > d + 0.1


@pytest.fixture(scope="module")
def lidar_clouds(lidar_run):
    """The simulated run's pointcloud stream and its clouds as the 3D runner takes them."""
    base, _ = lidar_run
    cfg = load_config(BuildMapStage, [], ["lidar3d.kiss.max_range=40"])
    ds = load_dataset(base / "sim" / "run_000" / "log.mcap", ReadOptions(cfg.ingest, cfg.robot))
    pc = ds.require("pointcloud")
    return cfg, pc, cloud_frames(pc)


def test_clouds_at_once_equal_each_cloud_alone(lidar_clouds):
    """The stream's clouds converted in one pass are, bit for bit, each cloud's finite
    points and per-point times read alone."""
    _, pc, (frames, times, tname) = lidar_clouds
    assert tname == "t" and len(frames) == len(times) == len(pc)
    for i in range(0, len(pc), 97):
        p = np.asarray(pc.ragged("points", i))
        xyz = np.column_stack([p["x"], p["y"], p["z"]]).astype(np.float64)
        ok = np.all(np.isfinite(xyz), axis=1)
        assert np.array_equal(frames[i], xyz[ok])
        assert np.array_equal(times[i], np.asarray(p["t"], np.float64)[ok])


def test_every_3d_stage_has_a_bar_that_ends_full(lidar_clouds):
    """The odometry over its frames, the loop search over the keyframes (candidates and
    closures beside it), the odometry edges' information over the edges: each bar ends
    exactly at its total."""
    cfg, _, (frames, times, _) = lidar_clouds
    bars = Bars()
    n = 120
    res = run_slam3d(frames[:n], times[:n], cfg.lidar3d, bars)
    k = len(res.odometry.keyframes)
    got = {b["label"]: b for b in bars.bars}
    assert list(got)[:3] == ["lidar odometry", "loop candidates", "odometry edges"]
    assert got["lidar odometry"]["total"] == got["lidar odometry"]["done"] == n
    assert got["lidar odometry"]["counters"]["keyframes"] == k > 3
    assert got["loop candidates"]["total"] == got["loop candidates"]["done"] == k
    assert got["loop candidates"]["counters"] == {"candidates": len(res.closures),
                                                  "closures": sum(c.accepted
                                                                  for c in res.closures)}
    assert got["odometry edges"]["total"] == got["odometry edges"]["done"] == k - 1
