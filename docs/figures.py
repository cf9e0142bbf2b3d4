"""Regenerates the README's figures: `python docs/figures.py` (uses loctool's pipeline)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

HERE = Path(__file__).parent


def square_path(alpha: float, beta: float, L: float, direction: int, n: int = 200):
    """The true path of a square driven on odometry: legs curving by beta, corners short by
    alpha (the conventions of loctool.pipeline.calibration)."""
    x = y = th = 0.0
    pts = [(0.0, 0.0)]
    for _ in range(4):
        for _ in range(n):
            x += L / n * math.cos(th + beta / n / 2)
            y += L / n * math.sin(th + beta / n / 2)
            th += beta / n
            pts.append((x, y))
        th += direction * (math.pi / 2 - alpha)
    return np.array(pts)


def umbmark_signs() -> None:
    L = 4.0
    fig, axes = plt.subplots(1, 2, figsize=(10, 5), dpi=100)
    for ax, (a, b, name) in zip(axes, [(0.05, 0.0, "wheelbase too large (E_b > 1): α > 0"),
                                       (0.0, 0.05, "D_R > D_L (E_d > 1): β > 0")]):
        for d, col, lab in ((-1, "tab:blue", "clockwise"), (1, "tab:red", "counter-clockwise")):
            ideal = square_path(0, 0, L, d)
            p = square_path(a, b, L, d)
            ax.plot(ideal[:, 0], ideal[:, 1], ":", color=col, lw=1)
            ax.plot(p[:, 0], p[:, 1], "-", color=col, lw=1.5, label=f"{lab}, ends at "
                    f"({p[-1, 0]:+.2f}, {p[-1, 1]:+.2f})")
            ax.plot(*p[-1], "o", color=col)
        ax.plot(0, 0, "k^", ms=10, label="start (0, 0) heading +x")
        ax.set_title(name, fontsize=10)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.06))
    fig.suptitle("UMBmark conventions (errors exaggerated): error = absolute − odometric "
                 "final position, start frame", fontsize=10)
    fig.tight_layout()
    fig.savefig(HERE / "umbmark_signs.png")


if __name__ == "__main__":
    umbmark_signs()
