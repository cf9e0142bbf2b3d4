"""2D SLAM. (1) Front end against OpenKarto's scan matcher (`karto-scanmatcher`), side by
side on a simulated log with ground truth: each keyframe matched to the previous ones,
seeded by odometry, no loop closure; ATE of the keyframes and time per match. (2) End to
end on intel.clf (LOCTOOL_DATA): wall time (target ≤ 180 s; Cartographer took 179 s on a
2016 desktop), scans per second, the split between the stages."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from loctool.pipeline.geometry import chain2
from loctool.pipeline.linemap import scan_beams
from loctool.pipeline.posegraph import se2_between, se2_compose
from loctool.pipeline.slam2d import LoopConfig, SlamConfig, run_slam, stream_scan_points
from loctool.pipeline.stages import BuildMapStage

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_run

REPO = Path(__file__).resolve().parents[1]
LOG = REPO / "samples/office/run_000/log.mcap"
MOUNT = (0.1, 0.0, 0.0)


def load(log):
    return load_run(log, BuildMapStage)[:4]


def ate(p, t):
    p = se2_compose(np.broadcast_to(t[0], p.shape), p)
    return float(np.sqrt(np.mean(np.sum((p[:, :2] - t[:, :2]) ** 2, axis=1))))


def front_ends() -> None:
    """(1) loctool's front end against Karto's scan matcher on the same keyframes."""
    scans, stamps, deltas, truth = load(LOG)
    sc = SlamConfig(loop=LoopConfig(rounds=1, search_radius=1e-6))
    pts = stream_scan_points(scans, np.arange(len(stamps)), MOUNT, sc)
    t0 = time.perf_counter()
    res = run_slam(deltas, pts, sc)
    t_ours = time.perf_counter() - t0
    kf = res.keyframes
    ours = ate(res.kf_front, truth[kf])
    try:
        import karto_scanmatcher as K  # an optional peer (the bench extra)
    except ImportError:
        print(f"front end: loctool ATE {ours:.4f} m; karto-scanmatcher not installed")
        return
    est, t_k = karto_front_end(K, scans, stamps, deltas, kf, sc.submap_keyframes)
    theirs = ate(est, truth[kf])
    odo_ate = ate(chain2(deltas)[kf], truth[kf])
    print(f"front end on {LOG.parent.name}/{LOG.name} ({len(kf)} keyframes, no loop closure): "
          f"loctool ATE {ours:.4f} m, {1e3 * res.times['front_end_s'] / len(kf):.2f} ms per "
          f"keyframe; Karto ATE {theirs:.4f} m, {1e3 * t_k / max(len(kf) - 1, 1):.2f} ms per "
          f"match; odometry {odo_ate:.3f} m (loctool total {t_ours:.1f} s)")


def karto_front_end(K, scans, stamps, deltas, kf, submap: int):
    """Karto's matcher over the same keyframes, each seeded by odometry from the previous
    match and matched to the last ``submap`` scans: the base poses and the time matching."""
    amin, ainc = np.asarray(scans["angle_min"]), np.asarray(scans["angle_increment"])
    rmax = float(np.asarray(scans["range_max"])[0])
    beams = scan_beams(scans)                     # (angles, ranges) of each scan
    # (min_angle, max_angle, angular_resolution, min_range, max_range, range_threshold)
    lc = K.LaserScanConfig(float(amin[0]), float(beams[0][0][-1]), float(ainc[0]), 0.1, rmax,
                           rmax, "laser")
    wrap = K.Wrapper(K.ScanMatcherConfig())
    cum = chain2(deltas)
    mount = np.array(MOUNT)
    prev, est = [], np.zeros((len(kf), 3))
    t_k = 0.0
    for m, k in enumerate(kf):
        odo = se2_compose(cum[k], mount)              # Karto works on the sensor's pose
        seed = odo if m == 0 else se2_compose(
            se2_compose(est[m - 1], se2_between(cum[kf[m - 1]], cum[k])), mount)
        r = np.where(np.isfinite(beams[k][1]), beams[k][1], rmax).tolist()
        scan = K.LocalizedRangeScan(lc, r, K.Pose2(*odo), K.Pose2(*seed), m, float(stamps[k]))
        sensor = seed
        if prev:
            t1 = time.perf_counter()
            bp = wrap.match_scan(scan, prev[-submap:], True, True).best_pose
            t_k += time.perf_counter() - t1
            scan.corrected_pose = K.Pose2(bp.x, bp.y, bp.yaw)
            sensor = np.array([bp.x, bp.y, bp.yaw])
        est[m] = se2_compose(sensor, se2_between(mount, np.zeros(3)))
        prev.append(scan)
    return est, t_k


def intel() -> None:
    env = os.environ.get("LOCTOOL_DATA", "../shared/data")
    d = Path(env) if Path(env).is_absolute() else (REPO / env).resolve()
    log = d / "carmen" / "intel.clf.bz2"
    if not log.is_file():
        print(f"no {log}: set LOCTOOL_DATA")
        return
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "loctool.cli.main", "-q", "build-map", str(log),
                        "-o", str(Path(tmp) / "m")], check=True)
        wall = time.perf_counter() - t0
        m = json.loads((Path(tmp) / "m" / "metrics.json").read_text())
    split = ", ".join(f"{k.replace('_s', '')} {v:.1f} s" for k, v in m["time_s"].items())
    print(f"intel.clf end to end: {wall:.1f} s wall (target ≤ 180 s), {m['scans']} scans, "
          f"{m['scans'] / wall:.0f} scans/s overall; {split}; {m['keyframes']} keyframes, "
          f"{m['closures_accepted']} closures accepted, {m['closures_rejected']} rejected")


if __name__ == "__main__":
    front_ends()
    intel()
