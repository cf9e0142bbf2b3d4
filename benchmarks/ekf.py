"""EKF speed: filter steps per second on the office sample's line map (~20 lines in view),
with line extraction excluded and included. Target >= 1000 steps/s excluding extraction
(100x a 10 Hz laser). The floor printed beside it: the odometry prediction alone."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import best_of

from loctool.cli.main import run
from loctool.formats import load_dataset
from loctool.formats.maps import read_line_map
from loctool.pipeline.ekf import EkfConfig, run_ekf
from loctool.pipeline.lines import LinesConfig, lines_of_scans
from loctool.pipeline.odometry import relative_motion, wheel_increments
from loctool.pipeline.robot import RobotProfile

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    tmp = Path(tempfile.mkdtemp())
    assert run(["-q", "build-map", str(REPO / "samples/office/run_000/log.mcap"), "--type",
                "lines", "-o", str(tmp / "map")]) == 0
    m, cred, _ = read_line_map(tmp / "map/map_lines.yaml")
    ds = load_dataset(REPO / "samples/office/run_001/log.mcap")
    scans, w = ds.require("scan"), ds.require("wheels")
    robot = RobotProfile()
    stamps = np.array(scans.stamps)
    inc = wheel_increments(np.array(w.stamps), np.array(w["position"]), robot)
    stamps = stamps[(stamps >= inc.stamps[0]) & (stamps <= inc.stamps[-1])]
    deltas, dcov = relative_motion(inc, stamps)
    L = lines_of_scans(scans, LinesConfig())
    x0 = np.array([18.5, 10.5, np.pi])
    P0 = np.diag([0.01, 0.01, 0.0025])
    cfg = EkfConfig()
    mount = (0.1, 0.0, 0.0)
    n = stamps.size
    t_ekf = best_of(lambda: run_ekf(stamps, deltas, dcov, L, m, cred, mount, x0, P0, cfg), 3)
    t_all = best_of(lambda: run_ekf(stamps, deltas, dcov, lines_of_scans(scans, LinesConfig()),
                                    m, cred, mount, x0, P0, cfg), 3)
    t_pred = best_of(lambda: relative_motion(inc, stamps), 3)
    print(f"ekf: {len(m)} map lines, {n} steps: {n / t_ekf:.0f} steps/s excluding line "
          f"extraction (target >= 1000), {n / t_all:.0f} steps/s including it; the odometry "
          f"prediction alone {n / t_pred:.0f} steps/s ({t_ekf / t_pred:.1f}x)")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
