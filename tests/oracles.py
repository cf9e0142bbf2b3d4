"""Yardsticks the tests compare loctool's code with, written without it: angle wrapping by
complex numbers and Jacobians by central differences."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def wrap(a):
    """Angles in (−π, π], as the argument of e^{ia}."""
    return np.angle(np.exp(1j * np.asarray(a, float)))


def central(f: Callable[[np.ndarray], np.ndarray], x, eps: float = 1e-6,
            angle: int | None = None) -> np.ndarray:
    """∂f/∂x by central differences: f(x) of any shape (..., k), the derivatives stacked on
    a new last axis (..., k, x.size); column ``angle`` of the last axis is an angle, its
    differences wrapped."""
    x = np.asarray(x, float)
    cols = []
    for e in np.eye(x.size) * eps:
        d = np.asarray(f(x + e), float) - np.asarray(f(x - e), float)
        if angle is not None:
            d[..., angle] = wrap(d[..., angle])
        cols.append(d / (2 * eps))
    return np.stack(cols, axis=-1)
