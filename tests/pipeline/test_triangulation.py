"""ToTal three-beacon triangulation: exact without noise, consistent with it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loctool.pipeline.errors import DataError
from loctool.pipeline.metrics import chi2_interval, nees
from loctool.pipeline.triangulation import bearings_of, total, total_with_covariance

BEACONS = np.array([[0.0, 0.0], [10.0, 0.5], [4.0, 8.0]])


@settings(max_examples=200, deadline=None)
@given(st.floats(1.0, 9.0), st.floats(1.0, 6.0), st.floats(-3.1, 3.1))
def test_exact_on_noise_free_bearings(x, y, th):
    pose = np.array([x, y, th])
    # skip poses too close to the circle through the beacons (no unique fix there)
    c = np.linalg.solve(2 * (BEACONS[1:] - BEACONS[0]),
                        (BEACONS[1:] ** 2).sum(1) - (BEACONS[0] ** 2).sum())
    if abs(np.hypot(x - c[0], y - c[1]) - np.hypot(*(BEACONS[0] - c))) < 0.3:
        return
    got = total(BEACONS, bearings_of(BEACONS, pose))
    np.testing.assert_allclose(got[:2], pose[:2], atol=1e-9)
    assert abs(np.arctan2(np.sin(got[2] - th), np.cos(got[2] - th))) < 1e-9


def test_degrades_gracefully_and_covariance_is_consistent():
    pose = np.array([4.0, 3.0, 0.4])
    rng = np.random.default_rng(0)
    errs = []
    for sigma in (0.001, 0.005, 0.02):
        b = bearings_of(BEACONS, pose)
        e, v = [], []
        for _ in range(500):
            fix, P = total_with_covariance(BEACONS, b + sigma * rng.standard_normal(3), sigma)
            d = fix - pose
            d[2] = np.arctan2(np.sin(d[2]), np.cos(d[2]))
            e.append(np.hypot(d[0], d[1]))
            v.append(nees(d[None], P[None])[0])
        errs.append(np.mean(e))
        lo, hi = chi2_interval(3, 500)
        # three bearings fix three unknowns: the covariance is singular-free but tight; the
        # run-averaged NEES must sit in Bar-Shalom's interval
        assert lo <= np.mean(v) <= hi * 1.05, (sigma, np.mean(v))
    assert errs[0] < errs[1] < errs[2]  # error grows with the noise
    assert errs[2] / errs[0] == pytest.approx(20, rel=0.3)  # and in proportion to it


def test_on_the_beacon_circle_there_is_no_fix():
    c = np.linalg.solve(2 * (BEACONS[1:] - BEACONS[0]),
                        (BEACONS[1:] ** 2).sum(1) - (BEACONS[0] ** 2).sum())
    R = np.hypot(*(BEACONS[0] - c))
    pose = np.array([c[0] + R * np.cos(2.0), c[1] + R * np.sin(2.0), 0.0])
    with pytest.raises(DataError, match="circle through the three beacons"):
        total(BEACONS, bearings_of(BEACONS, pose))


def test_triangulation_command_on_the_office(loctool, tmp_path, office720):
    """Beacons detected by their intensities give ToTal fixes close to the truth."""
    import json

    sim = office720
    out = tmp_path / "tri"
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "triangulation", "--map",
                sim / "world.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["fixes"] > 100
    assert m["ate_rmse_fixes_m"] < 0.15
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "triangulation", "--map",
                tmp_path / "nope.yaml", "-o", tmp_path / "x")
    assert r.code == 2
