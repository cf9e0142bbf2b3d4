"""3D LiDAR. (1) Odometry speed: loctool's `lidar_odometry` against kiss-icp's own
`KissICP.register_frame` loop on the same in-memory clouds, interleaved in this process
(data loading excluded on both sides); target ratio fps(loctool) / fps(kiss-icp) ≥ 0.9.
(2) Loop-closed accuracy against KISS-SLAM (kiss-slam on PyPI) on the same simulated
lidar3d log: APE (SE(3)-aligned) of both; KISS-SLAM at its default local-map splitting
distance (100 m, longer than this loop) and at 20 m, short enough for this loop
(each KISS-SLAM run takes minutes on this log, so the sweep is kept to two settings).
KISS-SLAM runs in its own environment (.venv-kiss-slam, `make bench-peers`); without it
part (2) prints loctool's figure alone and says so."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from loctool.cli.main import run
from loctool.formats import ReadOptions, load_dataset
from loctool.pipeline.lidar3d import (
    cloud_frames,
    kiss_config,
    lidar_odometry,
    run_slam3d,
    transform_poses,
)
from loctool.pipeline.metrics import rmse, umeyama
from loctool.pipeline.sensors import lidar_mount, truth_base_poses
from loctool.pipeline.stages import BuildMapStage

sys.path.insert(0, str(Path(__file__).parent))
from _common import side_by_side

REPO = Path(__file__).resolve().parents[1]
PEER = REPO / ".venv-kiss-slam" / "bin" / "python"
MAX_RANGE = 40.0          # the simulated sensor's range


def ape(P, ref):
    """APE of poses P (SE(3)-aligned to the reference first), as evo's --align."""
    return rmse(umeyama(P[:, :3, 3], ref[:, :3, 3]).apply(P[:, :3, 3]) - ref[:, :3, 3])


def speed(frames, times, cfg, n: int = 600) -> None:
    """(1) loctool's odometry against kiss-icp's own loop, on the first n frames, three
    interleaved rounds."""
    from kiss_icp.kiss_icp import KissICP  # lazily: the heavy dependency

    fr, ti = frames[:n], times[:n]

    def bare():
        k = KissICP(kiss_config(cfg.kiss))
        for f, t in zip(fr, ti):
            k.register_frame(f, t)

    t_ours, t_kiss, r = side_by_side(lambda: lidar_odometry(fr, ti, cfg), bare, repeat=3)
    print(f"odometry, {n} frames of {len(frames[0])} points: loctool {n / t_ours:.0f} "
          f"frames/s, KissICP.register_frame {n / t_kiss:.0f} frames/s, "
          f"ratio {1 / r:.3f} (target >= 0.9)")


def peer(tmp: Path, frames, times, M, ref) -> float | None:
    """(2b) KISS-SLAM's best APE over its two splitting distances (None: not installed)."""
    if not PEER.is_file():
        print(f"KISS-SLAM: not run ({PEER} missing; `make bench-peers` creates it)")
        return None
    off = np.r_[0, np.cumsum([len(f) for f in frames])]
    np.savez(tmp / "clouds.npz", points=np.vstack(frames), offsets=off,
             times=np.concatenate(times))
    best = None
    for split in (100.0, 20.0):
        out = tmp / f"ks_{split:.0f}.npz"
        subprocess.run([str(PEER), str(Path(__file__).parent / "_kiss_slam_peer.py"),
                        str(tmp / "clouds.npz"), str(out),
                        json.dumps({"max_range": MAX_RANGE, "splitting_distance": split})],
                       check=True, capture_output=True)
        d = np.load(out)
        e = ape(transform_poses(M, d["poses"]), ref)
        print(f"KISS-SLAM splitting_distance {split:.0f} m: APE {e:.4f} m, "
              f"{int(d['closures'])} closures, {float(d['time_s']):.1f} s")
        best = e if best is None else min(best, e)
    return best


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    assert run(["-q", "simulate", "lidar3d", "-o", str(tmp / "sim")]) == 0
    log = tmp / "sim" / "run_000" / "log.mcap"
    stage = BuildMapStage()
    cfg = dataclasses.replace(stage.lidar3d, kiss=dataclasses.replace(
        stage.lidar3d.kiss, max_range=MAX_RANGE))
    ds = load_dataset(log, ReadOptions(stage.ingest, stage.robot))
    pc = ds.require("pointcloud")
    frames, times, _ = cloud_frames(pc)
    M = lidar_mount(ds, stage.robot, pc.frame_id)
    ref = truth_base_poses(ds, np.array(pc.stamps, np.int64))
    speed(frames, times, cfg)
    # (2) accuracy with loop closure
    res = run_slam3d(frames, times, cfg)
    ours = ape(transform_poses(M, res.poses), ref)
    odo = ape(transform_poses(M, res.odometry.poses), ref)
    acc = sum(c.accepted for c in res.closures)
    print(f"loctool: APE {ours:.4f} m after {acc} closures (kiss-icp odometry alone "
          f"{odo:.4f} m), {sum(res.times.values()):.1f} s")
    best = peer(tmp, frames, times, M, ref)
    if best is not None:
        print(f"loctool / KISS-SLAM best APE: {ours / best:.3f} (below 1: loctool lower)")


if __name__ == "__main__":
    main()
