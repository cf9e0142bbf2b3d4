"""UMBmark and least-squares odometry calibration, checked with the simulator."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from loctool.pipeline.calibration import CalibrationRun, fit_odometry, square_return, umbmark
from loctool.pipeline.errors import DataError
from loctool.pipeline.robot import RobotProfile
from loctool.pipeline.simulate import LaserSim, SimulateConfig, TrueErrors, TrueRobot, simulate_run
from loctool.pipeline.worlds import RunPlan, office_world

E_D, E_B = 1.004, 1.012
SQUARE = ["--set", f"simulate.errors.E_d={E_D}", "--set", "simulate.errors.k_r=1e-7",
          "--set", "simulate.errors.k_l=1e-7", "--set", "simulate.laser.beams=4",
          "--set", "simulate.imu.rate_hz=10"]


@pytest.mark.parametrize("refine", [False, True])
def test_first_order_formulas_invert_the_square(refine):
    """umbmark's four first-order estimates (Borenstein's α_x, α_y, β_x, β_y) recover the α
    and β of the square's exact geometry (`square_return`) to first order, with either
    sign of β; the refinement then fits the centroids exactly."""
    L, alpha, beta = 4.0, 0.002, -0.001
    for b in (beta, -beta):
        cw, ccw = square_return(alpha, b, L, -1), square_return(alpha, b, L, 1)
        u = umbmark(L, 0.34, 0.15, cw[None], ccw[None], refine=refine)
        for got, want in ((u.alpha_x, alpha), (u.alpha_y, alpha), (u.beta_x, b),
                          (u.beta_y, b)):
            assert got == pytest.approx(want, rel=0.05)
        assert u.refined is refine
        if refine:
            assert u.e_max_syst_predicted_after < 1e-9
        else:    # the first-order model leaves second-order terms: a few % of the error
            assert u.e_max_syst_predicted_after < 0.05 * u.e_max_syst


@pytest.fixture(scope="module")
def square_errors():
    """One clockwise and one counter-clockwise square (L = 4 m) driven by loctool's
    simulator with E_d = 1.004, E_b = 1.012 and no random slip: the return errors
    (absolute − odometric), the nominal profile and the true robot."""
    from loctool.pipeline.calibration import square_path_error
    from loctool.pipeline.worlds import square_path

    sc = square_path(1, 4.0)
    err = TrueErrors(E_d=E_D, E_b=E_B, k_r=0.0, k_l=0.0)
    cfg = SimulateConfig(errors=err, laser=LaserSim(beams=2), physics_rate_hz=100.0)
    nominal = RobotProfile()
    out = {}
    for plan in sc.runs:
        run = simulate_run(sc.world, plan, cfg, nominal, np.random.default_rng(0))
        out[plan.label] = square_path_error(run.true_pose[:, :2], run.true_pose[0, 2],
                                            run.odom_pose[-1, :2])
    return out["cw"], out["ccw"], nominal, TrueRobot.from_errors(nominal, err)


@pytest.mark.parametrize("refine", [False, True])
def test_umbmark_recovers_the_simulated_robot(square_errors, refine):
    """umbmark on the simulated robot's return errors, refinement off and on: each of the
    x- and y-based E_d and E_b lies on the true side of 1 near the truth, the combined
    E_d, E_b and the corrected wheel diameters and wheelbase match the true robot's."""
    cw, ccw, nominal, true = square_errors
    D = 0.5 * (nominal.wheel_diameter_left + nominal.wheel_diameter_right)
    u = umbmark(4.0, nominal.wheelbase, D, cw[None], ccw[None], refine=refine)
    assert u.r_cg_cw == pytest.approx(np.hypot(*cw)) and u.r_cg_ccw == pytest.approx(
        np.hypot(*ccw))
    assert u.e_max_syst == max(u.r_cg_cw, u.r_cg_ccw)
    # each formula alone: first order in errors this large (the return error is 0.76 m)
    for e_d in (u.E_d_x, u.E_d_y, u.E_d_formula):
        assert abs(e_d - E_D) <= 0.1 * (E_D - 1), (e_d, refine)
    for e_b in (u.E_b_x, u.E_b_y):
        assert abs(e_b - E_B) <= 0.4 * (E_B - 1), (e_b, refine)
    assert abs(u.E_b_formula - E_B) <= 0.1 * (E_B - 1)
    # combined: the mean of the formulas, or the exact solve of the square
    assert abs(u.E_d - E_D) <= 0.05 * (E_D - 1)
    assert abs(u.E_b - E_B) <= (0.01 if refine else 0.1) * (E_B - 1)
    assert u.wheel_diameter_left == pytest.approx(true.d_left, rel=1e-4)
    assert u.wheel_diameter_right == pytest.approx(true.d_right, rel=1e-4)
    assert u.wheelbase == pytest.approx(true.wheelbase, rel=1e-4 if refine else 1e-3)
    if refine:
        assert u.e_max_syst_predicted_after < 1e-3 * u.e_max_syst


def test_umbmark_needs_both_directions():
    with pytest.raises(DataError, match="cannot separate"):
        umbmark(4.0, 0.34, 0.15, np.zeros((0, 2)), np.ones((3, 2)))


def _errors(folder):
    cw, ccw = [], []
    for t in sorted(folder.glob("run_*/truth.yaml")):
        d = yaml.safe_load(t.read_text())
        (cw if d["direction"] == "cw" else ccw).append(d["return_error_measured"])
    return cw, ccw


@pytest.mark.slow
def test_umbmark_recovers_E_d_E_b_and_shrinks_the_error_10x(loctool, tmp_path):
    sim = tmp_path / "square"
    assert loctool("-q", "simulate", "square-path", "-o", sim, "--set",
                   f"simulate.errors.E_b={E_B}", *SQUARE).code == 0
    cw, ccw = _errors(sim)
    assert len(cw) == len(ccw) == 5
    meas = tmp_path / "tape.yaml"
    meas.write_text(yaml.safe_dump({"square_side": 4.0, "wheelbase": 0.34,
                                    "wheel_diameter": 0.15, "cw": cw, "ccw": ccw}))
    out = tmp_path / "cal"
    r = loctool("calibrate", "square-path", meas, "-o", out)
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert abs(m["E_d"] - E_D) <= 0.1 * abs(E_D - 1)
    assert abs(m["E_b"] - E_B) <= 0.1 * abs(E_B - 1)
    for k in ("E_d_x", "E_d_y", "E_b_x", "E_b_y", "E_d_formula", "r_cg_cw_m", "e_max_syst_m",
              "e_max_syst_predicted_after_m", "centroid_cw_m"):
        assert k in m
    assert (out / "square_path.png").stat().st_size > 10_000
    frag = yaml.safe_load((out / "calibration.yaml").read_text())
    assert set(frag["robot"]) == {"wheel_diameter_left", "wheel_diameter_right", "wheelbase"}
    # the same errors computed by loctool from the logs' ground truth
    out_logs = tmp_path / "cal_logs"
    assert loctool("calibrate", "square-path", sim, "-o", out_logs).code == 0
    m2 = json.loads((out_logs / "metrics.json").read_text())
    assert abs(m2["E_b"] - E_B) <= 0.1 * abs(E_B - 1)
    # re-simulate with the corrected profile: E_b is relative to the profile, E_d absolute
    resim = tmp_path / "square2"
    e_b_now = E_B * 0.34 / frag["robot"]["wheelbase"]
    assert loctool("-q", "simulate", "square-path", "-o", resim, "--config",
                   out / "calibration.yaml", "--set", f"simulate.errors.E_b={e_b_now}",
                   *SQUARE).code == 0
    cw2, ccw2 = _errors(resim)
    after = umbmark(4.0, frag["robot"]["wheelbase"], 0.15, np.array(cw2), np.array(ccw2))
    assert m["e_max_syst_m"] / after.e_max_syst >= 10


def test_unidirectional_experiment_warns(loctool, tmp_path):
    meas = tmp_path / "cw_only.yaml"
    meas.write_text(yaml.safe_dump({"square_side": 4.0, "cw": [[0.1, 0.2], [0.11, 0.19]],
                                    "ccw": []}))
    r = loctool("calibrate", "square-path", meas, "-o", tmp_path / "out")
    assert r.code == 0
    assert "cannot be told apart" in r.err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["calibrated"] is False and m["r_cg_m"] == pytest.approx(np.hypot(0.105, 0.195))


@pytest.mark.parametrize("text, match", [
    ("square_side: 4\ncw: [[1, 2, 3]]\nccw: [[0, 0]]\n", "each error must be"),
    ("square_sid: 4\ncw: [[1, 2]]\nccw: [[0, 0]]\n", "unknown key `square_sid`"),
])
def test_bad_measurement_files(loctool, tmp_path, text, match):
    meas = tmp_path / "m.yaml"
    meas.write_text(text)
    r = loctool("calibrate", "square-path", meas, "-o", tmp_path / "out")
    assert r.code == 2 and match in r.err


@pytest.mark.slow
def test_calibrate_odometry_on_ten_minutes_of_driving():
    loop = [(18.5, 1.5), (18.5, 10.5), (1.5, 10.5), (1.5, 1.5)]
    rev = [(1.5, 10.5), (18.5, 10.5), (18.5, 1.5), (1.5, 1.5)]
    plan = RunPlan((1.5, 1.5, 0.0), tuple(loop + rev + loop + [(9.5, 1.5), (9.5, 3.5),
                                                                (9.5, 1.5)] + rev))
    cfg = SimulateConfig(errors=TrueErrors(E_d=1.006, E_b=1.015, k_r=2e-5, k_l=1e-5),
                         laser=LaserSim(beams=2), physics_rate_hz=100.0)
    nominal = RobotProfile()
    run = simulate_run(office_world(), plan, cfg, nominal, np.random.default_rng(3))
    assert (run.t_ns[-1] - run.t_ns[0]) * 1e-9 > 600
    idx = np.arange(0, len(run.t_ns), 2)  # 50 Hz encoders
    c = fit_odometry([CalibrationRun(run.t_ns[idx], run.wheel_angle[idx],
                                     run.true_pose[idx])], nominal, 1.0)
    true = TrueRobot.from_errors(nominal, cfg.errors)
    assert abs(c.wheel_diameter_left / true.d_left - 1) < 1e-3
    assert abs(c.wheel_diameter_right / true.d_right - 1) < 1e-3
    assert abs(c.wheelbase / true.wheelbase - 1) < 1e-3
    assert abs(c.k_r / 2e-5 - 1) < 0.2 and abs(c.k_l / 1e-5 - 1) < 0.2
    assert all(v > 0 for v in c.std.values())


def test_calibrate_odometry_command(loctool, tmp_path):
    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap", extra=("--set", "simulate.errors.E_b=1.02"))
    out = tmp_path / "cal"
    r = loctool("calibrate", "odometry", log, "-o", out, "--set", "calibrate.window_m=0.5")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    assert m["wheelbase_m"] == pytest.approx(0.34 * 1.02, rel=0.01)
    assert set(m["std"]) >= {"k_r_m", "wheelbase_m"}
    frag = yaml.safe_load((out / "calibration.yaml").read_text())
    assert {"k_r", "k_l", "wheelbase"} <= set(frag["robot"])
    # the fragment is a valid robot profile for every stage
    assert loctool("config", "validate", out / "calibration.yaml").code == 0


def test_damaged_truth_yaml_of_a_simulated_run(loctool, tmp_path):
    """calibrate square-path reads each simulated run's direction from its truth.yaml: a
    damaged one was yaml's ScannerError (an internal error), a list an AttributeError."""
    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap")
    truth = log.parent / "truth.yaml"
    for text, words in (("direction: [cw\n", ["truth.yaml line", "not valid YAML"]),
                        ("- cw\n", ["truth.yaml is not a simulated run's truth"])):
        truth.write_text(text)
        out = tmp_path / "cal"
        r = loctool("calibrate", "square-path", log.parent.parent, "-o", out)
        lines = r.err.strip().splitlines()
        assert r.code == 1 and len(lines) == 1, r
        assert "Traceback" not in r.err and "internal error" not in r.err
        assert all(w in lines[0] for w in words) and "delete it" in lines[0], lines[0]
        assert not out.exists()


def test_square_path_runner_is_a_library_call():
    """The stage is one call on measured errors: no run folder, the fragment as a document
    with its comment line, the figure as a description."""
    from loctool.pipeline.calibration import CalibrateConfig, SquareRuns, calibrate_square_path

    L = 4.0
    cw = np.tile(square_return(0.002, -0.001, L, -1), (3, 1))
    ccw = np.tile(square_return(0.002, -0.001, L, 1), (3, 1))
    res = calibrate_square_path(SquareRuns(L, 0.34, 0.15, cw, ccw), CalibrateConfig())
    comment, frag = res.documents["calibration.yaml"]
    assert comment.startswith("loctool calibrate square-path")
    assert set(frag["robot"]) == {"wheel_diameter_left", "wheel_diameter_right", "wheelbase"}
    assert res.metrics["calibrated"] and res.metrics["runs_cw"] == 3
    assert res.figures["square_path.png"].kind == "square_path"
    assert res.summary.startswith("E_d = ")
    one = calibrate_square_path(SquareRuns(L, 0.34, 0.15, cw), CalibrateConfig())
    assert one.metrics["calibrated"] is False and "cannot be told apart" in one.warnings[0]
    with pytest.raises(DataError, match="no square-path runs"):
        calibrate_square_path(SquareRuns(L, 0.34, 0.15), CalibrateConfig())
