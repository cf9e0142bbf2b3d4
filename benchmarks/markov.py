"""Grid Markov localization speed. One full dense update (uniform belief, nothing pruned;
action + perception with 60 beams) over 200 x 200 x 360 cells (30 m x 30 m at 15 cm, 1 deg):
target <= 0.5 s; printed beside one elementwise numpy pass over the belief array (the
memory-bandwidth floor), measured in the same run. Then how the dense update grows with
cells and beams; the pyramid of a 60 x 90 m floor (BeliefPyramid): its update against the
window carrying the mass at each level, beside one dense update of the whole floor; and the
pruned update while tracking on the office sample."""

from __future__ import annotations

import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import best_of

from loctool.pipeline.gridmap import rasterise_segments
from loctool.pipeline.markov import (
    BeliefPyramid,
    GridMarkov,
    GridMarkovConfig,
    Window,
    make_belief,
)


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


def building(w: float, h: float) -> np.ndarray:
    """A w × h m floor: outer walls, rooms of 10 m × 15 m with a doorway each, short walls at
    random (no two rooms alike)."""
    rng = np.random.default_rng(2)
    s = [[0, 0, w, 0], [w, 0, w, h], [w, h, 0, h], [0, h, 0, 0]]
    for x in np.arange(10.0, w, 10.0):
        for y0 in np.arange(0.0, h, 15.0):
            door = y0 + rng.uniform(2.0, 13.0)
            s += [[x, y0, x, door - 0.6], [x, door + 0.6, x, y0 + 15.0]]
    for y in np.arange(15.0, h, 15.0):
        for x0 in np.arange(0.0, w, 10.0):
            door = x0 + rng.uniform(2.0, 8.0)
            s += [[x0, y, door - 0.6, y], [door + 0.6, y, x0 + 10.0, y]]
    for _ in range(int(w * h / 20)):
        x, y = rng.uniform(1, w - 2), rng.uniform(1, h - 2)
        a = rng.uniform(0.0, np.pi)
        d = rng.uniform(0.4, 1.5)
        s.append([x, y, x + d * np.cos(a), y + d * np.sin(a)])
    return np.array(s, float)


def pyramid_windows() -> None:
    """The update (predict, perceive with 60 beams, estimate) of the 60 × 90 m floor's
    BeliefPyramid against the window that carries the mass, at each level; beside it one
    dense full-resolution update of the whole map (plain GridMarkov), what the pyramid
    avoids."""
    cfg = GridMarkovConfig()
    grid = rasterise_segments(building(60.0, 90.0), cfg.resolution, margin=0.0)
    pm = make_belief(grid, cfg, 12.0)
    assert isinstance(pm, BeliefPyramid)
    a = np.linspace(-np.pi, np.pi, 60, endpoint=False)
    ex, ey = 3.0 * np.cos(a), 3.0 * np.sin(a)
    delta = np.array([0.2, 0.0, 0.05])
    H, W, T = pm.H, pm.W, pm.T
    print(f"pyramid, {W * cfg.resolution:.0f} x {H * cfg.resolution:.0f} m floor "
          f"({H * W * T / 1e6:.0f} M fine cells; coarse level {pm.coarse.W} x {pm.coarse.H} x "
          f"{pm.coarse.T} = {pm.coarse.W * pm.coarse.H * pm.coarse.T / 1e6:.2f} M), 60 beams:")

    def box(level: int, n: int, h: int, w: int) -> Window:
        gm = pm.coarse if level else pm.fine
        r0, c0 = (gm.H - h) // 2, (gm.W - w) // 2
        free = (pm.nfree if level else pm.free)[r0:r0 + h, c0:c0 + w]
        p = np.broadcast_to(free.astype(np.float32), (n, h, w)).copy()
        return Window(p / p.sum(), 0, r0, c0, level)

    hc, wc, tc = pm.coarse.H, pm.coarse.W, pm.coarse.T
    cases = [(1, tc, hc, wc), (1, tc, hc // 2, wc // 2), (1, tc // 4, hc // 4, wc // 4),
             (1, 8, 12, 12), (0, 32, 250, 250), (0, 20, 160, 160), (0, 10, 100, 100),
             (0, 6, 40, 40), (0, 4, 16, 16)]
    for level, n, h, w in cases:
        win = box(level, n, h, w)

        def update(win: Window = win) -> None:
            moved = pm.predict(win, delta)
            post, _ = pm.perceive(moved, ex, ey)
            pm.estimate(post)
        t = best_of(update, 3)
        print(f"  level {level}: window {n:3d} x {h:3d} x {w:3d}, {np.count_nonzero(win.p):9d} "
              f"cells with mass ({pm.fine_cells(win) / 1e6:7.3f} M fine cells): "
              f"{t * 1e3:7.1f} ms ({1 / t:6.0f} updates/s)")
    dense_gm = GridMarkov(grid, replace(cfg, coarse_beams=0, prune=0.0), 12.0)
    full = dense_gm.uniform()
    t0 = time.perf_counter()
    moved = dense_gm.predict(full, delta)
    dense_gm.perceive(moved, ex, ey)
    print(f"  one dense full-resolution update of the whole floor ({full.p.size / 1e6:.0f} M "
          f"cells, plain GridMarkov): {time.perf_counter() - t0:.1f} s")


def main() -> None:
    t, floor, cells = dense(29.85, 60)
    print(f"dense update, {cells / 1e6:.1f} M cells, 60 beams: {t:.3f} s (target <= 0.5 s); "
          f"one numpy pass over the belief {floor * 1e3:.1f} ms; ratio {t / floor:.0f}x")
    for size, beams in ((15.0, 60), (29.85, 30), (29.85, 120)):
        t2, f2, c2 = dense(size, beams)
        print(f"  {c2 / 1e6:5.1f} M cells, {beams:3d} beams: {t2:.3f} s ({t2 / f2:.0f}x its "
              f"numpy pass)")
    pyramid_windows()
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
