"""The world-family benchmark's seeded subset (benchmarks/global_localization.py --quick):
two generated buildings loctool was not tuned on, simulated and localized from an unknown
start by `loctool simulate`'s and `loctool localize`'s own code, judged against the truth
by metrics.global_run_scores."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.logs_helpers import load_benchmark

REPO = Path(__file__).resolve().parents[2]


def _bench():
    return load_benchmark("global_localization")


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    bench = _bench()
    work = tmp_path_factory.mktemp("family")
    return bench, work, [(c, bench.prepare(c, work / c.name)) for c in bench.quick_cases()]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mcl", "grid"])
def test_global_localization_on_generated_buildings(prepared, method):
    """A 16 × 12 m ring corridor (map_server map, outside unknown) and 14 × 12 m of rooms
    (world file), each with the laser and odometry its seed draws: within 20 cm and 5° by
    10 m of travel and staying there, never converged while 0.5 m off, no recovery."""
    bench, work, cases = prepared
    for case, prep in cases:
        r = bench.localize(case, prep, method, work / case.name / method)
        assert "error" not in r, r
        assert r["success"], r
        assert r["false_convergence_steps"] == 0, r
        assert r["spurious_recoveries"] == 0, r
        assert r["localized"] is True, r


@pytest.mark.slow
@pytest.mark.parametrize("method", ["mcl"])
def test_a_log_in_another_buildings_map_is_not_localized(prepared, loctool, tmp_path, method):
    """A building's log in the other's map: metrics.json says localized: false with its
    reason, one warning line says so, and --strict exits 1 (the run folder written). (grid's
    wrong-map verdict: tests/pipeline/test_real_localization.py, on a real log.)"""
    _, _, cases = prepared
    (_, a), (_, b) = cases
    out = tmp_path / method
    r = loctool("localize", a["log"], "--method", method, "--map", b["map"], "-o", out,
                "--snapshots", "", "--strict")
    assert r.code == 1, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["localized"] is False and m["localized_reason"], m
    assert f"{method} did not localize the robot in" in r.err and "(--strict)" in r.err
    assert sum(f"{method} did not localize:" in x for x in r.err.splitlines()) == 1, r.err
