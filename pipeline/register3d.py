"""Two-cloud registration: coarse-to-fine generalized ICP (open3d), T_target_source.

T_target_source maps the source's points into the target's frame (PCL's and fast_gicp's
convention): p_target = T · p_source. Each level voxel-downsamples both clouds and runs
open3d's GICP (or point-to-plane ICP) from the previous level's result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import DataError
from .results import StageResult
from .schema import check_levels, param

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RegisterConfig:
    """`loctool register` (one voxel >= 0 and one pairing distance > 0 per level;
    max_iterations at most 100000)."""

    method: Literal["gicp", "point_to_plane"] = param(
        "gicp", "generalized ICP (plane-to-plane) or point-to-plane ICP")
    voxels: tuple[float, ...] = param((0.5, 0.25, 0.1), "voxel size of each level, coarse "
                                      "to fine", unit="m")
    max_correspondence: tuple[float, ...] = param((2.0, 1.0, 0.5), "pairing distance of "
                                                  "each level", unit="m")
    max_iterations: int = param(64, "iterations per level", min=1, max=100_000)
    normal_radius_factor: float = param(4.0, "point-to-plane: normals from neighbours "
                                        "within this many voxels", min=1.0)
    threads: int = param(0, "open3d's worker threads (0: every core); 1 makes the result "
                         "repeatable to the last digit", min=0, max=1024)

    def __post_init__(self) -> None:
        check_levels(self, "voxels", "max_correspondence")


def set_open3d_threads(n: int) -> None:
    """Limit open3d's parallel loops to ``n`` threads (0: leave its default, every core).
    Its reductions then sum in one order, so a result repeats to the last digit."""
    import open3d as o3d

    if n > 0:
        o3d.utility.set_max_threads(n)


@dataclass
class Registration:
    """The transform found, how well the clouds then overlap, and each level's figures."""

    T: F64                      # 4 × 4, T_target_source
    fitness: float              # share of source points with a partner (last level)
    inlier_rmse: float          # m
    correspondences: int
    levels: list[dict[str, Any]]
    time_s: float


def register(source: F64, target: F64, cfg: RegisterConfig = RegisterConfig(),
             init: F64 | None = None) -> Registration:
    """Register ``source`` (N, 3) onto ``target`` (M, 3)."""
    import open3d as o3d  # lazily: it needs libusb and takes a second to import

    if len(cfg.voxels) != len(cfg.max_correspondence):
        raise DataError("register: voxels and max_correspondence need one value per level")
    set_open3d_threads(cfg.threads)
    reg = o3d.pipelines.registration
    clouds = []
    for name, pts in (("source", source), ("target", target)):
        pts = np.asarray(pts, float)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) < 10:
            raise DataError(f"the {name} cloud has {len(pts)} finite points; registration "
                            "needs at least 10")
        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(pts)
        clouds.append(pc)
    T = np.eye(4) if init is None else np.asarray(init, float)
    levels: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    r = None
    for v, d in zip(cfg.voxels, cfg.max_correspondence):
        s, t = (c.voxel_down_sample(v) if v > 0 else c for c in clouds)
        crit = reg.ICPConvergenceCriteria(max_iteration=cfg.max_iterations)
        if cfg.method == "gicp":
            r = reg.registration_generalized_icp(
                s, t, d, T, reg.TransformationEstimationForGeneralizedICP(), crit)
        else:
            for c in (s, t):
                c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
                    radius=cfg.normal_radius_factor * max(v, 0.05), max_nn=30))
            r = reg.registration_icp(s, t, d, T, reg.TransformationEstimationPointToPlane(),
                                     crit)
        T = np.asarray(r.transformation)
        levels.append({"voxel_m": v, "max_correspondence_m": d, "fitness": float(r.fitness),
                       "inlier_rmse_m": float(r.inlier_rmse), "source_points": len(s.points),
                       "target_points": len(t.points)})
    if r is None:
        raise DataError("register: no level to register at; give register.voxels and "
                        "register.max_correspondence one value each at least")
    return Registration(T, float(r.fitness), float(r.inlier_rmse),
                        int(len(np.asarray(r.correspondence_set))), levels,
                        time.perf_counter() - t0)


def register_clouds(source: F64, target: F64, cfg: RegisterConfig, init: F64 | None = None,
                    names: tuple[str, str] = ("source", "target")) -> StageResult:
    """`loctool register`: ``source`` onto ``target`` (their file ``names`` in messages);
    transform.txt (T_target_source), the fitness and each level's figures."""
    for name, pts in zip(names, (source, target)):
        check_extent(name, pts, cfg.voxels)
    res = register(source, target, cfg, init)
    metrics = {"fitness": res.fitness, "inlier_rmse_m": res.inlier_rmse,
               "correspondences": res.correspondences, "levels": res.levels,
               "time_s": res.time_s, "T_target_source": res.T.tolist(),
               "source_points": len(source), "target_points": len(target)}
    rows = "\n".join(" ".join(f"{v: .6f}" for v in row) for row in res.T)
    summary = (f"T_target_source =\n{rows}\nfitness {res.fitness:.3f}, inlier RMSE "
               f"{res.inlier_rmse:.3f} m")
    return StageResult(metrics, summary, arrays={"transform.txt": res.T},
                       notes=[f"{names[0]}: {len(source)} points; {names[1]}: {len(target)} "
                              "points"])


def check_extent(name: str, pts: F64, voxels: tuple[float, ...]) -> None:
    """open3d indexes voxels with 32-bit integers: a cloud spanning more than 2^31 voxels
    (corrupt coordinates, or millimetres read as metres) fails inside it."""
    finest = min((v for v in voxels if v > 0), default=0.0)
    span = float(np.ptp(pts, axis=0).max())
    if finest > 0 and span / finest >= 2**31:
        raise DataError(f"{name}: the points span {span:.3g} m, more than 2^31 voxels of "
                        f"{finest:g} m; check the file's coordinates and units")


def transform_error(T: F64, ref: F64) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ref⁻¹ · T."""
    D = np.linalg.inv(ref) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(D[:3, 3])), float(ang)
