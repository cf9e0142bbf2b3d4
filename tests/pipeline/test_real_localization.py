"""Localization on a real log nobody on this project recorded (LOCTOOL_DATA's laserazosSM3,
a SICK log of the MbICP experiment), through benchmarks/real_localization.py's own steps:
build-map of the log with its fitted profile (configs/examples/carmen_laserazosSM3.yaml),
mcl from an unknown start and the EKF on the line map from the SLAM poses, judged at the
SLAM keyframes after the first 10 m; and the same log in a map of a building it never saw."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.logs_helpers import load_benchmark

REPO = Path(__file__).resolve().parents[2]


def _bench():
    return load_benchmark("real_localization")


@pytest.fixture(scope="module")
def azos(shared_data, tmp_path_factory):
    """The benchmark module (it reads LOCTOOL_DATA, which shared_data found set) and a work
    folder."""
    return _bench(), tmp_path_factory.mktemp("real")


@pytest.mark.slow
def test_mcl_and_ekf_localize_laserazos_in_its_own_map(azos):
    """mcl (unknown start) and ekf (from the reference's first pose): APE at the keyframes
    ≤ 0.10 m after 10 m, no recovery, mcl converged within 10 m, both localized: true."""
    bench, work = azos
    rows = {r["method"]: r for r in bench.run_log("laserazosSM3", work, ["mcl", "ekf"],
                                                  "fitted")}
    for method in ("mcl", "ekf"):
        r = rows[method]
        assert "error" not in r, r
        assert r["ape_rmse_m"] <= bench.TARGET_APE[method], r
        assert r["recoveries"] == 0 and r["localized"] is True, r
    assert rows["mcl"]["converged_after_m"] <= 10.0


@pytest.mark.slow
def test_laserazos_in_a_building_it_never_saw_is_not_localized(azos, loctool, tmp_path):
    """The log in a generated building's map: grid says localized: false, and --strict
    exits 1 (mcl's wrong-map verdict: tests/pipeline/test_world_family.py)."""
    from loctool.formats.worldio import write_world
    from loctool.pipeline.floorplans import generate

    bench, _ = azos
    world = tmp_path / "world.yaml"
    write_world(world, generate(1003, "rooms", (12.0, 10.0)).world)
    log = bench.data_dir() / bench.LOGS["laserazosSM3"]
    out = tmp_path / "grid"
    r = loctool("localize", log, "--method", "grid", "--map", world, "--config",
                REPO / "configs/examples/carmen_laserazosSM3.yaml", "-o", out,
                "--snapshots", "", "--strict")
    assert r.code == 1, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["localized"] is False, m
