"""What the grid Markov and Monte Carlo filters share: the per-scan result, augmented MCL's
recovery monitor, and when an update runs (AMCL's update_min_d / update_min_a)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .geometry import compose2

F64 = NDArray[np.float64]


@dataclass
class FilterResult:
    """Per scan: the estimate, its spread, what the filter did."""

    poses: F64                      # (S, 3) estimate (mean of the heaviest cluster)
    spread: F64                     # (S, 2) position spread (m), heading spread (rad)
    count: NDArray[np.int64]        # (S,) particles (MCL) or cells updated (grid)
    updated: NDArray[np.bool_]      # (S,) a sensor update ran at this scan
    converged: NDArray[np.bool_]    # (S,)
    recoveries: list[int] = field(default_factory=list)   # scans where recovery kicked in
    covariances: F64 | None = None  # (S, 3, 3)
    snapshots: dict[int, object] = field(default_factory=dict)
    work_s: float = 0.0             # time in the filter, excluding set-up

    @classmethod
    def blank(cls, updated: NDArray[np.bool_]) -> FilterResult:
        S = len(updated)
        return cls(np.zeros((S, 3)), np.zeros((S, 2)), np.zeros(S, np.int64), updated,
                   np.zeros(S, bool), covariances=np.zeros((S, 3, 3)))


class RecoveryMonitor:
    """Augmented MCL's w_slow / w_fast over the average per-beam likelihood, with a dead
    band; the slow average never stays below the fast one (a global start's low
    likelihoods would otherwise hold it down for hundreds of updates, hiding a kidnapping
    that follows soon after)."""

    def __init__(self, alpha_slow: float, alpha_fast: float, ratio: float):
        self.a_s, self.a_f, self.ratio = alpha_slow, alpha_fast, ratio
        self.slow = self.fast = 0.0

    def update(self, w_avg: float) -> None:
        self.slow = w_avg if self.slow == 0 else self.slow + self.a_s * (w_avg - self.slow)
        self.fast = w_avg if self.fast == 0 else self.fast + self.a_f * (w_avg - self.fast)
        self.slow = max(self.slow, self.fast)

    def share(self) -> float:
        """The share of random particles (uniform belief) to add now."""
        if self.a_s <= 0 or self.slow <= 0:
            return 0.0
        return max(0.0, 1.0 - self.fast / (self.ratio * self.slow))


def accumulate_updates(deltas: F64, min_d: float, min_a: float) -> NDArray[np.bool_]:
    """Scans at which a filter update runs: the first, then whenever the motion since the
    last update exceeds ``min_d`` or ``min_a`` (AMCL's update_min_d / update_min_a)."""
    upd = np.zeros(len(deltas), bool)
    upd[0] = True
    acc = np.zeros(3)
    for k in range(1, len(deltas)):
        acc = compose2(acc, deltas[k])
        if np.hypot(acc[0], acc[1]) >= min_d or abs(acc[2]) >= min_a:
            upd[k] = True
            acc = np.zeros(3)
    return upd
