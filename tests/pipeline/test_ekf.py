"""EKF localization on a line map: accuracy, consistency, lost-track detection."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "samples/office"


@pytest.fixture(scope="module")
def line_map(tmp_path_factory):
    from loctool.cli.main import run

    out = tmp_path_factory.mktemp("map") / "map"
    assert run(["-q", "build-map", str(SAMPLE / "run_000/log.mcap"), "--type", "lines",
                "-o", str(out)]) == 0
    return out / "map_lines.yaml"


def test_office_accuracy_and_consistency(loctool, line_map, tmp_path):
    """The second run localized in the map of the first: ATE < 5 cm, NEES and NIS inside
    their 95% bounds."""
    from scipy.stats import chi2

    out = tmp_path / "loc"
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", line_map,
                "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05
    assert chi2.ppf(0.025, 3) < m["nees_mean"] < chi2.ppf(0.975, 3)
    assert 0.8 < m["nis_mean_normalised"] < 1.2 and m["nis_share_inside_95"] > 0.9
    assert m["lost_intervals_ns"] == []
    assert m["match_rate"] > 0.9
    cov = np.load(out / "covariances.npy")
    assert np.all(np.linalg.eigvalsh(cov) > 0)  # Joseph form: symmetric positive definite
    rows = (out / "trajectory.tum").read_text().splitlines()
    assert len(rows) == m["scans"] and all(len(x.split()) == 8 for x in rows)


def test_kidnapping_is_reported_within_2_s(loctool, line_map, tmp_path):
    sim = tmp_path / "kidnap"
    assert loctool("-q", "simulate", "kidnap", "-o", sim, "--set", "simulate.laser.beams=180",
                   "--set", "simulate.laser.rate_hz=5", "--set",
                   "simulate.odometry_rate_hz=20").code == 0
    out = tmp_path / "loc"
    assert loctool("localize", sim / "run_000/log.mcap", "--method", "ekf", "--map", line_map,
                   "-o", out).code == 0
    m = json.loads((out / "metrics.json").read_text())
    kidnap = yaml.safe_load((sim / "run_000/truth.yaml").read_text())["events"][0]["stamp_ns"]
    starts = [a for a, _ in m["lost_intervals_ns"]]
    assert starts and all(a > kidnap for a in starts)
    assert (starts[0] - kidnap) * 1e-9 <= 2.0


def test_never_lost_on_the_office_runs(loctool, line_map, tmp_path):
    out = tmp_path / "loc"
    assert loctool("localize", SAMPLE / "run_000/log.mcap", "--method", "ekf", "--map",
                   line_map, "-o", out).code == 0
    assert json.loads((out / "metrics.json").read_text())["lost_intervals_ns"] == []


def test_measurement_jacobian_matches_numerical():
    """∇h with the laser's lever arm, against central differences of h."""
    from loctool.pipeline.geometry import wrap_angle

    mx, my, mth = 0.1, 0.05, 0.2
    A, R = np.array([0.3, 2.0]), np.array([4.0, 1.0])

    def h(x):
        c, s = np.cos(x[2]), np.sin(x[2])
        xs, ys, ths = x[0] + c * mx - s * my, x[1] + s * mx + c * my, x[2] + mth
        r = R - (xs * np.cos(A) + ys * np.sin(A))
        a = wrap_angle(A - ths)
        return np.stack([np.where(r < 0, wrap_angle(a + np.pi), a), np.abs(r)], 1)

    x = np.array([1.0, -0.5, 0.7])
    c, s = np.cos(x[2]), np.sin(x[2])
    xs, ys = x[0] + c * mx - s * my, x[1] + s * mx + c * my
    sign = np.sign(R - (xs * np.cos(A) + ys * np.sin(A)))
    dxs, dys = -s * mx - c * my, c * mx - s * my
    H = np.zeros((2, 2, 3))
    H[:, 0, 2] = -1
    H[:, 1, 0], H[:, 1, 1] = -np.cos(A) * sign, -np.sin(A) * sign
    H[:, 1, 2] = -(dxs * np.cos(A) + dys * np.sin(A)) * sign
    num = np.zeros((2, 2, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = 1e-6
        d = h(x + e) - h(x - e)
        d[:, 0] = wrap_angle(d[:, 0])
        num[:, :, j] = d / 2e-6
    np.testing.assert_allclose(H, num, atol=1e-6)


def test_wrong_map_kind_is_one_line(loctool, tmp_path):
    out = tmp_path / "loc"
    grid = tmp_path / "map.yaml"
    grid.write_text("image: map.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", grid,
                "-o", out)
    assert r.code == 2 and "cannot use the grid map" in r.err
    assert len(r.err.strip().splitlines()) == 1 and not out.exists()
    odd = tmp_path / "odd.yaml"
    odd.write_text("something: 1\n")
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", odd,
                "-o", out)
    assert r.code == 1 and "no map kind recognised" in r.err
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map",
                SAMPLE / "world.yaml", "-o", out, "--initial-pose", "1,2")
    assert r.code == 2 and "x,y,theta" in r.err


def test_beacon_ekf_range_bearing(loctool, tmp_path, office720):
    """--method ekf with a beacon map (the world file's beacons): range-bearing updates."""
    from scipy.stats import chi2

    sim = office720
    out = tmp_path / "loc"
    r = loctool("localize", sim / "run_000/log.mcap", "--method", "ekf", "--map",
                sim / "world.yaml", "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "ekf-beacons"
    assert m["ate_rmse_m"] < 0.05 and m["match_rate"] > 0.9
    assert chi2.ppf(0.025, 3) < m["nees_mean"] < chi2.ppf(0.975, 3)


def test_joint_compatibility_option(loctool, line_map, tmp_path):
    out = tmp_path / "jcbb"
    r = loctool("localize", SAMPLE / "run_001/log.mcap", "--method", "ekf", "--map", line_map,
                "-o", out, "--set", "ekf.association=jcbb")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05 and m["match_rate"] > 0.9 and m["lost_intervals_ns"] == []


def test_triangulation_seeds_the_ekf(loctool, line_map, tmp_path, office720):
    """No initial pose given: a ToTal fix from the beacons starts the filter."""
    sim = office720
    log = sim / "run_000/log.mcap"
    out = tmp_path / "seeded"
    r = loctool("-v", "localize", log, "--method", "ekf", "--map", line_map, "-o", out,
                "--initial-pose", "triangulation", "--beacons", sim / "world.yaml")
    assert r.code == 0, r
    assert "ToTal fix" in r.err
    m = json.loads((out / "metrics.json").read_text())
    assert m["ate_rmse_m"] < 0.05
    r = loctool("localize", log, "--method", "ekf", "--map", line_map, "-o", tmp_path / "x",
                "--initial-pose", "triangulation")
    assert r.code == 2 and "--beacons" in r.err
