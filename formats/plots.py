"""Figures people look at instead of reading numbers (matplotlib, written as PNG)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from loctool.pipeline.results import Figure


def _plt() -> Any:
    """matplotlib's pyplot on the Agg backend (imported on first use: it is slow to load)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ellipse_xy(mean: np.ndarray, cov: np.ndarray, sigma: float = 3.0, n: int = 64) -> np.ndarray:
    """Points of the sigma-ellipse of a 2D Gaussian (for drawing)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.sqrt(np.maximum(w, 0.0))
    t = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (v @ (sigma * w[:, None] * circle)).T + mean


def plot_trajectory(path: Path, est_xy: np.ndarray, covs: np.ndarray | None,
                    truth_xy: np.ndarray | None, every_m: float, title: str,
                    label: str = "odometry", map_segments: np.ndarray | None = None) -> None:
    """Trajectory against ground truth, with 3σ ellipses at regular distances (and the map's
    segments, (K, 4) as x0 y0 x1 y1, when given)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    if map_segments is not None:
        for x0, y0, x1, y1 in map_segments:
            ax.plot([x0, x1], [y0, y1], "-", color="0.75", lw=2.5, zorder=0)
    if truth_xy is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], "k-", lw=1.2, label="ground truth")
    ax.plot(est_xy[:, 0], est_xy[:, 1], "-", color="tab:blue", lw=1.2, label=label)
    if covs is not None and len(est_xy) > 1:
        dist = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(est_xy, axis=0), axis=1))])
        marks = np.searchsorted(dist, np.arange(every_m, dist[-1] + 1e-9, every_m))
        marks = marks[marks < len(est_xy)]
        for i in marks:
            e = ellipse_xy(est_xy[i], covs[i, :2, :2])
            ax.plot(e[:, 0], e[:, 1], "-", color="tab:red", lw=0.8, alpha=0.8)
        ax.plot([], [], "-", color="tab:red", lw=0.8, label=f"3σ every {every_m:g} m")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_square_path(path: Path, cw: np.ndarray, ccw: np.ndarray, c_cw: np.ndarray | None,
                     c_ccw: np.ndarray | None, title: str) -> None:
    """Return positions of both directions with their centroids (Borenstein's figure)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    if len(cw):
        ax.plot(cw[:, 0] * 1000, cw[:, 1] * 1000, "o", color="tab:blue", mfc="none",
                label="clockwise runs")
    if len(ccw):
        ax.plot(ccw[:, 0] * 1000, ccw[:, 1] * 1000, "s", color="tab:red", mfc="none",
                label="counter-clockwise runs")
    for c, col, name in ((c_cw, "tab:blue", "c.g. cw"), (c_ccw, "tab:red", "c.g. ccw")):
        if c is not None:
            ax.plot(c[0] * 1000, c[1] * 1000, "x", color=col, ms=12, mew=2, label=name)
    ax.axhline(0, color="k", lw=0.5)
    ax.axvline(0, color="k", lw=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x error (absolute − odometric) [mm]")
    ax.set_ylabel("y error [mm]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_lines(path: Path, scans: list[tuple[str, np.ndarray, np.ndarray]],
               lines: list[np.ndarray]) -> None:
    """A few scans (points) with their extracted line segments, laser frame."""
    plt = _plt()
    n = len(scans)
    cols = min(2, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 5 * rows), dpi=100, squeeze=False)
    for ax, (title, x, y), segs in zip(axes.flat, scans, lines):
        ax.plot(x, y, ".", ms=2, color="0.5")
        for x0, y0, x1, y1 in segs:
            ax.plot([x0, x1], [y0, y1], "-", lw=2)
        ax.plot(0, 0, "k^")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(title, fontsize=9)
        ax.grid(True, alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_line_map(path: Path, p0: np.ndarray, p1: np.ndarray, credibility: np.ndarray,
                  trajectory_xy: np.ndarray | None, world_segments: np.ndarray | None = None
                  ) -> None:
    """The line map, each feature coloured by its credibility."""
    plt = _plt()
    from matplotlib import cm
    from matplotlib.colors import Normalize

    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    if world_segments is not None:
        for x0, y0, x1, y1 in world_segments:
            ax.plot([x0, x1], [y0, y1], "-", color="0.85", lw=4, zorder=0)
    if trajectory_xy is not None:
        ax.plot(trajectory_xy[:, 0], trajectory_xy[:, 1], "-", color="0.6", lw=0.8,
                label="poses")
    norm = Normalize(0, 1)
    cmap = cm.viridis
    for a, b, c in zip(p0, p1, credibility):
        ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=cmap(norm(c)), lw=2)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, label="credibility")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"line map: {len(p0)} features")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_belief(path: Path, cells: np.ndarray, resolution: float, origin: tuple,
                belief_xy: np.ndarray | None, particles: np.ndarray | None,
                truth: np.ndarray | None, estimate: np.ndarray | None, title: str) -> None:
    """A belief over the occupancy grid: a heat map of the x-y marginal (grid Markov) or
    the particles (MCL), the true pose and the estimate marked."""
    plt = _plt()
    h, w = cells.shape
    ext = (origin[0], origin[0] + w * resolution, origin[1], origin[1] + h * resolution)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=110)
    img = np.where(cells == 100, 0.0, np.where(cells == 0, 1.0, 0.8))
    ax.imshow(img, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=1,
              interpolation="nearest")
    if belief_xy is not None:
        b = np.ma.masked_less_equal(belief_xy / max(belief_xy.max(), 1e-300), 1e-4)
        ax.imshow(np.ma.log10(b), origin="lower", extent=ext, cmap="magma", alpha=0.75,
                  vmin=-4, vmax=0, interpolation="nearest")
    if particles is not None:
        ax.plot(particles[:, 0], particles[:, 1], ",", color="tab:orange", alpha=0.6)
    if truth is not None:
        ax.plot(truth[0], truth[1], "o", mfc="none", mec="tab:green", ms=10, mew=2,
                label="true pose")
        ax.arrow(truth[0], truth[1], 0.6 * np.cos(truth[2]), 0.6 * np.sin(truth[2]),
                 color="tab:green", width=0.04)
    if estimate is not None:
        ax.plot(estimate[0], estimate[1], "x", color="tab:cyan", ms=10, mew=2,
                label="estimate")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    if truth is not None or estimate is not None:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_topological(path: Path, beliefs: np.ndarray, names: list[str], t: np.ndarray,
                     true_node: np.ndarray, labels: list[str]) -> None:
    """Belief over the nodes (rows) after each percept event (columns), truth marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(6, 0.25 * len(t) + 2), max(3, 0.3 * len(names) + 1.5)),
                           dpi=110)
    ax.imshow(beliefs.T, aspect="auto", origin="lower", cmap="viridis", vmin=0, vmax=1,
              interpolation="nearest")
    ok = true_node >= 0
    ax.plot(np.nonzero(ok)[0], true_node[ok], "o", mfc="none", mec="tab:red", ms=6,
            label="true node")
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_xticks(range(len(t)), [f"{v:.0f}" for v in t], fontsize=6, rotation=90)
    ax.set_xlabel("percept event (time, s)")
    ax.set_title("topological belief after each percept")
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_pose_graph(path: Path, before: np.ndarray, after: np.ndarray, edges: np.ndarray,
                    title: str) -> None:
    """A pose graph's positions (top view) before and after optimisation; loop edges
    (between non-consecutive poses) drawn thin."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), dpi=110)
    loops = edges[np.abs(edges[:, 1] - edges[:, 0]) > 1]
    for ax, xy, name in ((axes[0], before, "initial"), (axes[1], after, "optimised")):
        if len(loops):
            seg = np.stack([xy[loops[:, 0]], xy[loops[:, 1]]], axis=1)
            from matplotlib.collections import LineCollection
            ax.add_collection(LineCollection(cast(Any, seg), colors="tab:orange",
                                             linewidths=0.3, alpha=0.4))
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:blue", lw=0.7)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_slam(path: Path, grid: Any, traj_xy: np.ndarray, closures: np.ndarray,
              truth_xy: np.ndarray | None, title: str) -> None:
    """The built map with the trajectory and the accepted loop closures."""
    plt = _plt()
    h, w = grid.shape
    res, (ox, oy, _) = grid.resolution, grid.origin
    ext = (ox, ox + w * res, oy, oy + h * res)
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.8), dpi=110)
    img = np.where(grid.cells == 100, 0.0, np.where(grid.cells == 0, 1.0, 0.8))
    ax.imshow(img, origin="lower", extent=ext, cmap="gray", vmin=0, vmax=1,
              interpolation="nearest")
    if truth_xy is not None:
        ax.plot(truth_xy[:, 0], truth_xy[:, 1], "-", color="tab:green", lw=0.8,
                label="ground truth")
    ax.plot(traj_xy[:, 0], traj_xy[:, 1], "-", color="tab:blue", lw=0.6, label="estimate")
    for x0, y0, x1, y1 in closures:
        ax.plot([x0, x1], [y0, y1], "-", color="tab:red", lw=0.6, alpha=0.7)
    ax.plot([], [], "-", color="tab:red", label=f"{len(closures)} loop closures")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_evaluation(path: Path, est_xyz: np.ndarray, ref_xyz: np.ndarray, t: np.ndarray,
                    err: np.ndarray, title: str) -> None:
    """The aligned estimate coloured by its APE over the reference (top view), and the
    error over time."""
    plt = _plt()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5), dpi=100)
    ax.plot(ref_xyz[:, 0], ref_xyz[:, 1], "--", color="0.5", lw=0.8, label="reference")
    sc = ax.scatter(est_xyz[:, 0], est_xyz[:, 1], c=err, s=3, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="APE [m]")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=7)
    bx.plot(t - t[0], err, lw=0.8)
    bx.set_xlabel("time [s]")
    bx.set_ylabel("APE [m]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


#: Figure.kind → its drawing (the keyword arguments are the Figure's args)
DRAWINGS: dict[str, Callable[..., None]] = {
    "trajectory": plot_trajectory, "square_path": plot_square_path, "lines": plot_lines,
    "line_map": plot_line_map, "belief": plot_belief, "topological": plot_topological,
    "pose_graph": plot_pose_graph, "slam": plot_slam, "evaluation": plot_evaluation,
}


def draw(path: Path, fig: Figure) -> None:
    """Draw a stage's Figure into the PNG ``path``."""
    DRAWINGS[fig.kind](path, **fig.args)
