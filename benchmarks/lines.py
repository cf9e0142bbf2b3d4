"""Line extraction speed: scans per second per extractor, against the floor.

The floor is one vectorised polar→Cartesian conversion of the same scans (what any
extractor must at least do). Target: split-and-merge >= 2000 scans/s of 360 beams.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import best_of

from loctool.pipeline.lines import LinesConfig, lines_of_ranges
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import LaserSim, SimulateConfig, simulate_run
from loctool.pipeline.worlds import office


def scans(beams: int, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    sc = office()
    cfg = SimulateConfig(laser=LaserSim(beams=beams, rate_hz=20.0))
    run = simulate_run(sc.world, sc.runs[0], cfg, RobotProfile(), np.random.default_rng(0))
    R = run.ranges[:n].astype(float)
    A = np.broadcast_to(run.angle_min + run.angle_increment * np.arange(beams), R.shape)
    return R, np.ascontiguousarray(A)


def main() -> None:
    for beams in (360, 1080):
        R, A = scans(beams)
        B = R.shape[0]
        rmax = np.full(B, 12.0)
        with np.errstate(invalid="ignore"):
            floor = best_of(lambda R=R, A=A: (R * np.cos(A), R * np.sin(A)), 5)
        for ex in ("split_and_merge", "incremental", "ransac"):
            cfg = LinesConfig(extractor=ex)
            t = best_of(lambda R=R, A=A, rmax=rmax, cfg=cfg: lines_of_ranges(
                R, A, rmax, cfg, np.random.default_rng(0)), 3)
            target = " (target >= 2000)" if ex == "split_and_merge" and beams == 360 else ""
            print(f"lines {ex:16s} {beams:5d} beams: {B / t:8.0f} scans/s{target}, "
                  f"{t / floor:6.1f}x the polar->Cartesian floor ({B / floor:.0f} scans/s)")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
