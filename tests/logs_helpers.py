"""Helpers that write small real logs with the libraries' own writers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml
from loctool.cli.main import run

TINY_WORLD = {
    "segments": [[-1, -1, 4, -1], [4, -1, 4, 3], [4, 3, -1, 3], [-1, 3, -1, -1],
                 [1.5, 1.0, 2.0, 1.0]],
    "beacons": [{"x": 3.5, "y": 2.5, "radius": 0.05}],
}
SMALL = ["--set", "simulate.laser.beams=90", "--set", "simulate.laser.range_max=3.0", "--set", "simulate.laser.dropout=0.05",
         "--set", "simulate.imu.rate_hz=50", "--set", "simulate.odometry_rate_hz=20",
         "--set", "simulate.ground_truth_rate_hz=20"]


def tiny_scenario(folder: Path) -> Path:
    """A 5 m x 4 m room, one beacon, a short L-shaped route."""
    p = folder / "tiny.yaml"
    p.write_text(yaml.safe_dump({"world": TINY_WORLD, "runs": [
        {"start": [0, 0, 0], "waypoints": [[2.5, 0], [2.5, 2]]}]}))
    return p


def simulate(folder: Path, fmt: str, seed: int = 1, extra: tuple[str, ...] = ()) -> Path:
    """Simulate the tiny scenario into ``folder/sim_<fmt>``; return the run's log path."""
    out = folder / f"sim_{fmt}"
    code = run(["-q", "simulate", str(tiny_scenario(folder)), "-o", str(out), "--format", fmt,
                "--seed", str(seed), *SMALL, *extra])
    assert code == 0
    name = {"mcap": "log.mcap", "ros1": "log.bag", "ros2": "log", "ros2-mcap": "log"}[fmt]
    return out / "run_000" / name


def write_carmen(path: Path, n: int = 20, with_odom: bool = True, timed: bool = True) -> None:
    """A small CARMEN log: FLASER lines (180 beams), ODOM lines, a PARAM line."""
    rng = np.random.default_rng(0)
    lines = ["# CARMEN log written by the test", "PARAM robot_frontlaser_offset 0.1 nohost 0"]
    for i in range(n):
        t = 1000.0 + 0.2 * i
        x, y, th = 0.05 * i, 0.0, 0.01 * i
        r = " ".join(f"{v:.3f}" for v in 2.0 + rng.random(180))
        tail = f" {t:.6f} nohost {t - 1000:.6f}" if timed else ""
        lines.append(f"FLASER 180 {r} {x:.6f} {y:.6f} {th:.6f} {x:.6f} {y:.6f} {th:.6f}{tail}")
        if with_odom:
            lines.append(f"ODOM {x:.6f} {y:.6f} {th:.6f} 0.25 0.05 0.0 {t + 0.1:.6f} nohost 0")
    path.write_text("\n".join(lines) + "\n")
