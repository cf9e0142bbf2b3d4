"""MCL speed and accuracy. (1) The likelihood-field model with 10,000 particles x 60 beams:
target >= 50 updates/s. (2) The peer, side by side: the `amcl` package (Nav2's AMCL core;
beam model, tracking from a given pose) and loctool's MCL on the same simulated log (the
office sample's second run), both tracking from the true initial pose with the beam model
and the same fixed particle count: ATE RMSE and time per update of each."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from loctool.formats.gridmap import grid_from_map_file
from loctool.pipeline.gridmap import select_beams
from loctool.pipeline.mapfit import ConvergenceConfig
from loctool.pipeline.mcl import MclConfig, run_mcl
from loctool.pipeline.odometry import integrate
from loctool.pipeline.stages import LocalizeStage

sys.path.insert(0, str(Path(__file__).parent))
from _common import load_run

REPO = Path(__file__).resolve().parents[1]
LOG = REPO / "samples/office/run_001/log.mcap"
WORLD = REPO / "samples/office/world.yaml"
MOUNT = (0.1, 0.0)   # the simulated laser's mounting (robot profile default)
N_FIXED = 2000


def load():
    scans, stamps, deltas, truth, inc = load_run(LOG, LocalizeStage)
    dr = integrate(inc)
    odo = np.column_stack([np.interp(stamps, dr.stamps, dr.poses[:, 0]),
                           np.interp(stamps, dr.stamps, dr.poses[:, 1]),
                           np.interp(stamps, dr.stamps, np.unwrap(dr.poses[:, 2]))])
    return scans, stamps, deltas, truth, odo


def ate(poses, truth):
    return float(np.sqrt(np.mean(np.sum((poses[:, :2] - truth[:, :2]) ** 2, axis=1))))


def run_amcl(scans, grid, deltas, truth, odo, cfg: MclConfig, mount=MOUNT):
    import amcl

    mp = amcl.MotionParameters(alpha1=cfg.alpha[0], alpha2=cfg.alpha[1], alpha3=cfg.alpha[2],
                               alpha4=cfg.alpha[3], alpha5=0.0)
    lp = amcl.LaserParameters(z_hit=cfg.z_hit, z_short=cfg.z_short, z_max=cfg.z_max,
                              z_rand=cfg.z_rand, sigma_hit=cfg.sigma_hit,
                              lambda_short=cfg.lambda_short, chi_outlier=0.0,
                              max_beams=cfg.beams)
    loc = amcl.AMCL(min_particles=N_FIXED, max_particles=N_FIXED, alpha_slow=0.0,
                    alpha_fast=0.0, motion_params=mp, laser_params=lp,
                    robot_model_type="differential")
    cells = grid.cells.tolist()
    loc.set_map(amcl.create_occupancy_grid_from_list(cells, grid.resolution, grid.origin[0],
                                                     grid.origin[1]))
    cov = amcl.Matrix3D()
    loc.set_initial_pose(amcl.Vector3D(*truth[0]), cov)
    loc.set_laser_pose(amcl.Vector3D(mount[0], mount[1], 0.0))
    off = np.asarray(scans["offsets"])
    amin = np.asarray(scans["angle_min"])
    inc = np.asarray(scans["angle_increment"])
    rmax = float(np.asarray(scans["range_max"])[0])
    R = scans["ranges"]
    poses = np.zeros((len(truth), 3))
    t_upd, n_upd = 0.0, 0
    for k in range(len(truth)):
        r = np.asarray(R[off[k]:off[k + 1]], float)
        b = amin[k] + inc[k] * np.arange(r.size)
        r = np.where(np.isfinite(r), r, rmax)
        scan = amcl.create_laser_scan_from_list(np.column_stack([r, b]).tolist(), rmax)
        t0 = time.perf_counter()
        loc.update(scan, amcl.Vector3D(*odo[k]))
        t_upd += time.perf_counter() - t0
        n_upd += 1
        p = loc.get_pose_mean()
        poses[k] = (p.x, p.y, p.theta)
    return poses, t_upd / n_upd


def main() -> None:
    scans, stamps, deltas, truth, odo = load()
    grid = grid_from_map_file(WORLD, "world", 0.05)
    # (1) throughput: likelihood field, 10,000 particles x 60 beams
    lf = MclConfig(particles_fixed=10000, beams=60,
                   convergence=ConvergenceConfig(recovery="off"))
    A, R, rmax = select_beams(scans, np.arange(len(scans)), lf.beams, 0.0)
    res = run_mcl(deltas, A, R, float(rmax[0]), grid, lf, np.random.default_rng(0),
                  (truth[0], np.array(lf.initial_sigma)), MOUNT)
    ups = res.updated.sum() / res.work_s
    print(f"MCL likelihood field, 10000 particles x 60 beams: {ups:.0f} updates/s "
          f"(target >= 50), ATE {ate(res.poses, truth):.3f} m")
    # (2) beam model against AMCL, same particle count, tracking from the true pose
    bm = MclConfig(model="beam", particles_fixed=N_FIXED, beams=60,
                   convergence=ConvergenceConfig(recovery="off"),
                   update_min_d=0.0, update_min_a=0.0)
    res = run_mcl(deltas, A, R, float(rmax[0]), grid, bm, np.random.default_rng(0),
                  (truth[0], np.array([0.02, 0.02, 0.01])), MOUNT)
    ours = res.work_s / max(res.updated.sum(), 1)
    try:
        poses, theirs = run_amcl(scans, grid, deltas, truth, odo, bm)
    except ImportError:
        print("amcl is not installed (pip install -e '.[bench]'): the peer is skipped")
        return
    print(f"beam model, {N_FIXED} particles, tracking from the true pose on {LOG.name}: "
          f"loctool ATE {ate(res.poses, truth):.3f} m, {ours * 1e3:.1f} ms/update; "
          f"AMCL ATE {ate(poses, truth):.3f} m, {theirs * 1e3:.1f} ms/update call; "
          f"time ratio loctool/AMCL {ours / theirs:.2f}")


if __name__ == "__main__":
    main()
