"""Grid Markov localization speed. One full dense update (uniform belief, nothing pruned;
action + perception with 60 beams) over 200 x 200 x 360 cells (30 m x 30 m at 15 cm, 1 deg):
target <= 0.5 s; printed beside one elementwise numpy pass over the belief array (the
memory-bandwidth floor), measured in the same run. Then how the dense update grows with
cells and beams, and the pruned update while tracking on the office sample."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import best_of

from loctool.pipeline.gridmap import rasterise_segments
from loctool.pipeline.markov import GridMarkov, GridMarkovConfig


def world(size: float) -> np.ndarray:
    rng = np.random.default_rng(1)
    s = [[0, 0, size, 0], [size, 0, size, size], [size, size, 0, size], [0, size, 0, 0]]
    for _ in range(int(size)):
        x, y = rng.uniform(1, size - 2, 2)
        s.append([x, y, x + rng.uniform(0.5, 2), y])
    return np.array(s, float)


def dense(size_m: float, beams: int) -> tuple[float, float, int]:
    cfg = GridMarkovConfig(coarse_beams=0, prune=0.0)
    grid = rasterise_segments(world(size_m), cfg.resolution, margin=0.0)
    gm = GridMarkov(grid, cfg, 12.0)
    win = gm.uniform()
    a = np.linspace(-np.pi, np.pi, beams, endpoint=False)
    ex, ey = 3.0 * np.cos(a), 3.0 * np.sin(a)

    def update():
        w = gm.predict(win, np.array([0.2, 0.0, 0.05]))
        gm.perceive(w, ex, ey)
    t = best_of(update, 5)
    p = win.p.copy()
    floor = best_of(lambda: np.multiply(p, np.float32(1.0001), out=p), 5)
    return t, floor, win.p.size


def main() -> None:
    t, floor, cells = dense(29.85, 60)
    print(f"dense update, {cells / 1e6:.1f} M cells, 60 beams: {t:.3f} s (target <= 0.5 s); "
          f"one numpy pass over the belief {floor * 1e3:.1f} ms; ratio {t / floor:.0f}x")
    for size, beams in ((15.0, 60), (29.85, 30), (29.85, 120)):
        t2, f2, c2 = dense(size, beams)
        print(f"  {c2 / 1e6:5.1f} M cells, {beams:3d} beams: {t2:.3f} s ({t2 / f2:.0f}x its "
              f"numpy pass)")
    # tracking, pruned: the office sample from its true start
    import json
    import tempfile

    from loctool.cli.main import run
    repo = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "g"
        t0 = time.perf_counter()
        run(["-q", "localize", str(repo / "samples/office/run_001/log.mcap"), "--method",
             "grid", "--map", str(repo / "samples/office/world.yaml"), "-o", str(out),
             "--initial-pose", "18.5,10.5,3.14159", "--snapshots", ""])
        m = json.loads((out / "metrics.json").read_text())
        print(f"tracking (pruned, office sample): {m['cells_per_update_mean']:.0f} cells per "
              f"update on average (max {m['cells_per_update_max']}), "
              f"{m['updates_per_second']:.0f} updates/s, ATE {m['ate_rmse_m']:.3f} m "
              f"({time.perf_counter() - t0:.1f} s with loading)")


if __name__ == "__main__":
    main()
