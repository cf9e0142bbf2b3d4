"""`loctool register`: the real scan pair against its reference, KITTI .bin, bad files."""

from __future__ import annotations

import json

import numpy as np

from loctool.formats.clouds import read_cloud, write_kitti_bin
from loctool.pipeline.register3d import transform_error


def test_real_pair_reproduces_the_reference(loctool, tmp_path, shared_data):
    """fast_gicp's own test pair: source 251371071, target 251370668."""
    d = shared_data / "lidar3d"
    out = tmp_path / "reg"
    r = loctool("register", d / "251371071.pcd", d / "251370668.pcd", "-o", out)
    assert r.code == 0, r
    assert "T_target_source" in r.out
    T = np.loadtxt(out / "transform.txt")
    dt, dr = transform_error(T, np.loadtxt(d / "relative.txt"))
    assert dt < 0.05 and dr < 0.5
    m = json.loads((out / "metrics.json").read_text())
    assert m["fitness"] > 0.8 and np.allclose(m["T_target_source"], T, atol=1e-8)


def test_kitti_bin_with_a_known_transform(loctool, tmp_path, shared_data):
    pts = read_cloud(shared_data / "lidar3d" / "251370668.pcd")
    a = np.radians(4.0)
    T = np.array([[np.cos(a), -np.sin(a), 0, 0.6], [np.sin(a), np.cos(a), 0, -0.3],
                  [0, 0, 1, 0.05], [0, 0, 0, 1]])
    # source points are the target's seen from T: p_target = T p_source
    src = (np.linalg.inv(T) @ np.column_stack([pts, np.ones(len(pts))]).T).T[:, :3]
    write_kitti_bin(tmp_path / "s.bin", src)
    write_kitti_bin(tmp_path / "t.bin", pts)
    assert np.allclose(read_cloud(tmp_path / "s.bin"), src, atol=1e-4)
    r = loctool("register", tmp_path / "s.bin", tmp_path / "t.bin", "-o", tmp_path / "o")
    assert r.code == 0, r
    dt, dr = transform_error(np.loadtxt(tmp_path / "o" / "transform.txt"), T)
    assert dt < 0.01 and dr < 0.1


def test_bad_cloud_files(loctool, tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3\n")
    r = loctool("register", tmp_path / "a.xyz", tmp_path / "a.xyz", "-o", tmp_path / "o1")
    assert r.code == 1 and "unknown point-cloud format" in r.err
    (tmp_path / "b.bin").write_bytes(b"\0" * 10)
    r = loctool("register", tmp_path / "b.bin", tmp_path / "b.bin", "-o", tmp_path / "o2")
    assert r.code == 1 and "KITTI .bin" in r.err
    r = loctool("register", tmp_path / "none.pcd", tmp_path / "b.bin", "-o", tmp_path / "o3")
    assert r.code == 1 and "does not exist" in r.err
    assert not any((tmp_path / n).exists() for n in ("o1", "o2", "o3"))
