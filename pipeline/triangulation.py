"""Three-beacon triangulation: the closed-form ToTal method.

V. Pierlot and M. Van Droogenbroeck, "A New Three Object Triangulation Algorithm for Mobile
Robot Positioning", IEEE Transactions on Robotics 30(3), 2014 (algorithm 1, "ToTal").
Given three beacons at known positions and the bearings φ_i under which the robot sees them
(angles in the robot frame), it returns the robot's position and heading without iteration.
The covariance is propagated from the bearing noise through the numerical Jacobian.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from .errors import DataError
from .geometry import wrap_angle

F64 = NDArray[np.float64]

_COT_LIMIT = 1e8  # cot of a bearing difference of 0 or π (the paper's limit case)


def _cot(a: float) -> float:
    """cot a, bounded by ±_COT_LIMIT (the sign of cos a / sin a) where sin a is 0."""
    s = math.sin(a)
    if abs(s) < 1.0 / _COT_LIMIT:
        s = math.copysign(1.0 / _COT_LIMIT, s)
    return math.cos(a) / s


def total(beacons: F64, bearings: F64) -> F64:
    """Robot pose (x, y, θ) from three beacons (3, 2) and their bearings (3,) in the robot
    frame (ToTal, Pierlot & Van Droogenbroeck 2014, algorithm 1).

    Raises DataError when the robot is on the circle through the three beacons (D = 0),
    where the position is undetermined.
    """
    (x1, y1), (x2, y2), (x3, y3) = np.asarray(beacons, float)
    a1, a2, a3 = (float(v) for v in bearings)
    # 1. coordinates relative to beacon 2
    x1p, y1p, x3p, y3p = x1 - x2, y1 - y2, x3 - x2, y3 - y2
    # 2. the three cot(.)
    T12 = _cot(a2 - a1)
    T23 = _cot(a3 - a2)
    den = T12 + T23
    T31 = (1.0 - T12 * T23) / den if abs(den) > 1e-300 else _COT_LIMIT
    # 3. the modified circle centres
    x12p, y12p = x1p + T12 * y1p, y1p - T12 * x1p
    x23p, y23p = x3p - T23 * y3p, y3p + T23 * x3p
    x31p, y31p = (x3p + x1p) + T31 * (y3p - y1p), (y3p + y1p) - T31 * (x3p - x1p)
    # 4. k'31
    k31p = x1p * x3p + y1p * y3p + T31 * (x1p * y3p - x3p * y1p)
    # 5. the denominator
    D = (x12p - x23p) * (y23p - y31p) - (y12p - y23p) * (x23p - x31p)
    if abs(D) < 1e-12:
        raise DataError("the robot is on the circle through the three beacons: no unique fix")
    # 6. the robot position
    xR = x2 + k31p * (y12p - y23p) / D
    yR = y2 + k31p * (x23p - x12p) / D
    theta = wrap_angle(math.atan2(y1 - yR, x1 - xR) - a1)
    return np.array([xR, yR, float(theta)])


def total_with_covariance(beacons: F64, bearings: F64, sigma_bearing: float
                          ) -> tuple[F64, F64]:
    """ToTal's fix and its covariance J diag(σ²) Jᵀ (J by central differences)."""
    x = total(beacons, bearings)
    J = np.zeros((3, 3))
    h = 1e-7
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        d = total(beacons, bearings + e) - total(beacons, bearings - e)
        d[2] = wrap_angle(d[2])
        J[:, i] = d / (2 * h)
    return x, J @ J.T * sigma_bearing ** 2

