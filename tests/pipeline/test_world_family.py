"""The world-family benchmark's seeded subset (benchmarks/global_localization.py --quick):
two generated buildings loctool was not tuned on, simulated and localized from an unknown
start by `loctool simulate`'s and `loctool localize`'s own code, judged against the truth
by metrics.global_run_scores."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _bench():
    spec = importlib.util.spec_from_file_location(
        "global_localization", REPO / "benchmarks" / "global_localization.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod          # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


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
