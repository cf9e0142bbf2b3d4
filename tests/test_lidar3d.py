"""3D LiDAR SLAM: kiss-icp odometry, loop closure, SE(3) graph, map.ply and the 2D
projection, on the simulated lidar3d log (PointCloud2 with per-point times)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from loctool.formats.graphio import read_graph
from loctool.formats.gridmap import read_grid_map
from loctool.formats.trajectory import read_tum
from loctool.pipeline.lidar3d import KissConfig, context_distance, kiss_config, scan_context

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lidar_run(tmp_path_factory):
    """The simulated lidar3d run mapped with build-map's automatic choice (no --lidar)."""
    from loctool.cli.main import run

    base = tmp_path_factory.mktemp("lidar3d")
    assert run(["-q", "simulate", "lidar3d", "-o", str(base / "sim")]) == 0
    out = base / "map"
    # the simulated sensor reaches 40 m: kiss-icp's voxel rule (max_range / 100) follows
    assert run(["-q", "build-map", str(base / "sim" / "run_000" / "log.mcap"), "-o", str(out),
                "--set", "lidar3d.kiss.max_range=40"]) == 0
    return base, out


def test_loop_closed_map_is_accurate(lidar_run):
    _, out = lidar_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["type"] == "lidar3d" and m["deskew"] is True     # chosen automatically
    assert m["ate_rmse_m"] < 0.10                                # the target
    assert m["ate_rmse_odometry_m"] > 0                          # reported beside it
    assert m["closures_accepted"] >= 5
    # the closures found the odometry's loop error, and the graph absorbed it
    assert m["loop_drift_after_m"] < m["loop_drift_before_m"]
    with open(out / "loop_closures.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert sum(r["accepted"] == "1" for r in rows) == m["closures_accepted"]


def test_outputs_other_tools_read(lidar_run):
    import open3d as o3d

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


def test_kiss_config_maps_ours():
    k = kiss_config(KissConfig(max_range=40.0, min_range=1.0, deskew=False,
                               max_points_per_voxel=7))
    assert k.data.max_range == 40.0 and k.data.min_range == 1.0 and k.data.deskew is False
    assert k.mapping.voxel_size == pytest.approx(0.4)          # kiss-icp's rule
    assert k.mapping.max_points_per_voxel == 7
    assert kiss_config(KissConfig(voxel_size=0.25)).mapping.voxel_size == 0.25


def test_scan_context_finds_the_yaw_between_two_views():
    rng = np.random.default_rng(0)
    # an irregular room: boxes of different heights around the sensor
    pts = []
    for k in range(40):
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
