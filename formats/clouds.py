"""Point-cloud files: PCD and PLY through open3d, KITTI .bin (float32 x y z intensity)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loctool.pipeline.errors import FormatError


def read_cloud(path: Path) -> np.ndarray:
    """The (N, 3) points of a .pcd, .ply or KITTI .bin file."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".bin":
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size == 0 or raw.size % 4:
            raise FormatError(f"{path}: a KITTI .bin holds float32 x y z intensity records; "
                              f"{raw.size * 4} bytes is not a whole number of them")
        return raw.reshape(-1, 4)[:, :3].astype(np.float64)
    if suffix not in (".pcd", ".ply"):
        raise FormatError(f"{path}: unknown point-cloud format {suffix or '(none)'}; use .pcd, "
                          ".ply or a KITTI .bin")
    import open3d as o3d  # lazily: it needs libusb and takes a second to import

    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, float)
    if len(pts) == 0:
        raise FormatError(f"{path}: open3d read no points (not a valid {suffix[1:].upper()} "
                          "file?)")
    return pts


def write_kitti_bin(path: Path, points: np.ndarray) -> None:
    """(N, 3) or (N, 4) points as a KITTI .bin (intensity 0 when not given)."""
    p = np.asarray(points, np.float32)
    if p.shape[1] == 3:
        p = np.column_stack([p, np.zeros(len(p), np.float32)])
    p.astype(np.float32).tofile(path)


def write_ply(path: Path, points: np.ndarray, voxel: float = 0.0) -> int:
    """(N, 3) points as a binary PLY through open3d (Open3D, CloudCompare, Foxglove and
    PCL read it), thinned to one per voxel first when voxel > 0; returns the count."""
    import open3d as o3d  # lazily

    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    if voxel > 0:
        pc = pc.voxel_down_sample(voxel)
    if not o3d.io.write_point_cloud(str(path), pc, write_ascii=False):
        raise FormatError(f"{path}: open3d could not write the point cloud")
    return len(pc.points)
