"""UMBmark and least-squares odometry calibration, checked with the simulator."""

from __future__ import annotations

import json
import math
import re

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


# ---------------------------------------------------------------------------------------
# UMBmark on hand cases: Borenstein & Feng (1996), eqs. (in degrees as the paper writes them)
#   α = (x_cw + x_ccw)/(−4L) · 180°/π,  β = (x_cw − x_ccw)/(−4L) · 180°/π   (x-based)
#   α = (y_cw − y_ccw)/(−4L) · 180°/π,  β = (y_cw + y_ccw)/(−4L) · 180°/π   (y-based)
#   R = (L/2)/sin(β/2),  E_d = (R + b/2)/(R − b/2),  E_b = 90°/(90° − α)
#   D_L = 2D/(E_d + 1),  D_R = 2D/(1/E_d + 1),  b_actual = E_b · b

def _square_brute(alpha, beta, L, direction):
    """The square by complex numbers: each leg an arc of length L turning by β,
    Δz = L/(iβ)·(e^{i(θ+β)} − e^{iθ}) (a straight L e^{iθ} when β = 0), each corner
    direction·(π/2 − α)."""
    import cmath

    z, th = 0j, 0.0
    for _ in range(4):
        z += L * cmath.exp(1j * th) if beta == 0 else \
            L / (1j * beta) * (cmath.exp(1j * (th + beta)) - cmath.exp(1j * th))
        th += beta + direction * (math.pi / 2 - alpha)
    return np.array([z.real, z.imag])


@pytest.mark.parametrize("alpha, beta, direction", [
    (0.002, -0.001, 1), (0.002, -0.001, -1), (0.0, 0.0, 1), (0.01, 0.0, -1), (0.0, 0.03, 1),
    (-0.05, 0.2, -1), (0.3, -0.4, 1)])
def test_square_return_is_the_arcs_by_complex_numbers(alpha, beta, direction):
    """square_return equals the square of arcs composed with complex exponentials."""
    np.testing.assert_allclose(square_return(alpha, beta, 3.0, direction),
                               _square_brute(alpha, beta, 3.0, direction), atol=1e-11)


def test_umbmark_formulas_hand_case():
    """umbmark without refinement on two runs a direction, L = 4 m, b = 0.34 m, D = 0.15 m:
    centroids cw (−0.12, −0.04), ccw (−0.08, 0.02); by the paper's formulas in degrees
    α_x = 0.20/16 rad, β_x = 0.04/16, α_y = 0.06/16, β_y = 0.02/16; E_d, E_b the means of
    the x- and y-based values; the predicted error after is the distance from each centroid
    to the first-order model −2L(α ± β) with α, β the means of both estimates."""
    L, b, D = 4.0, 0.34, 0.15
    cw = np.array([[-0.10, -0.05], [-0.14, -0.03]])
    ccw = np.array([[-0.07, 0.01], [-0.09, 0.03]])
    u = umbmark(L, b, D, cw, ccw, refine=False)
    deg = 180 / math.pi
    xc, yc, xa, ya = -0.12, -0.04, -0.08, 0.02
    a_x, b_x = (xc + xa) / (-4 * L) * deg, (xc - xa) / (-4 * L) * deg
    a_y, b_y = (yc - ya) / (-4 * L) * deg, (yc + ya) / (-4 * L) * deg
    np.testing.assert_allclose([u.alpha_x, u.beta_x, u.alpha_y, u.beta_y],
                               np.array([a_x, b_x, a_y, b_y]) / deg, rtol=1e-12)

    def e_d(beta_deg):
        R = (L / 2) / math.sin(math.radians(beta_deg) / 2)
        return (R + b / 2) / (R - b / 2)

    E_dx, E_dy = e_d(b_x), e_d(b_y)
    E_bx, E_by = 90 / (90 - a_x), 90 / (90 - a_y)
    np.testing.assert_allclose([u.E_d_x, u.E_d_y, u.E_b_x, u.E_b_y], [E_dx, E_dy, E_bx, E_by],
                               rtol=1e-12)
    E_d, E_b = (E_dx + E_dy) / 2, (E_bx + E_by) / 2
    assert (u.E_d, u.E_b, u.E_d_formula, u.E_b_formula) == pytest.approx(
        (E_d, E_b, E_d, E_b), rel=1e-12)
    assert u.E_d > 1 and u.E_b > 1                      # β > 0: D_R > D_L; α > 0: b too small
    assert u.wheel_diameter_left == pytest.approx(2 * D / (E_d + 1), rel=1e-12)
    assert u.wheel_diameter_right == pytest.approx(2 * D / (1 / E_d + 1), rel=1e-12)
    assert u.wheelbase == pytest.approx(E_b * b, rel=1e-12)
    np.testing.assert_allclose(u.centroid_cw, [xc, yc], rtol=1e-12)
    np.testing.assert_allclose(u.centroid_ccw, [xa, ya], rtol=1e-12)
    assert (u.r_cg_cw, u.r_cg_ccw) == pytest.approx((math.hypot(xc, yc), math.hypot(xa, ya)),
                                                    rel=1e-12)
    assert u.e_max_syst == pytest.approx(math.hypot(xc, yc), rel=1e-12)
    al, be = (a_x + a_y) / 2 / deg, (b_x + b_y) / 2 / deg
    after_cw = math.hypot(xc + 2 * L * (al + be), yc + 2 * L * (al + be))
    after_ccw = math.hypot(xa + 2 * L * (al - be), ya - 2 * L * (al - be))
    assert u.e_max_syst_predicted_after == pytest.approx(max(after_cw, after_ccw), rel=1e-12)
    assert u.refined is False and u.warnings == ()


def test_umbmark_formulas_second_hand_case():
    """As the first hand case with the y-based values the larger and a ccw centroid the
    farther one (e_max_syst its distance), β < 0 (D_R < D_L), α < 0 (E_b < 1)."""
    L, b, D = 5.0, 0.5, 0.2
    xc, yc, xa, ya = 0.03, 0.09, 0.05, -0.15
    u = umbmark(L, b, D, [[xc, yc]], [[xa, ya]], refine=False)
    a_x, b_x = (xc + xa) / (-4 * L), (xc - xa) / (-4 * L)    # −0.004, 0.001
    a_y, b_y = (yc - ya) / (-4 * L), (yc + ya) / (-4 * L)    # −0.012, 0.003
    np.testing.assert_allclose([u.alpha_x, u.beta_x, u.alpha_y, u.beta_y],
                               [-0.004, 0.001, -0.012, 0.003], rtol=1e-12)
    R_x, R_y = 2.5 / math.sin(0.0005), 2.5 / math.sin(0.0015)
    E_dx, E_dy = (R_x + 0.25) / (R_x - 0.25), (R_y + 0.25) / (R_y - 0.25)
    E_bx, E_by = 90 / (90 - math.degrees(a_x)), 90 / (90 - math.degrees(a_y))
    np.testing.assert_allclose([u.E_d_x, u.E_d_y, u.E_b_x, u.E_b_y], [E_dx, E_dy, E_bx, E_by],
                               rtol=1e-12)
    assert u.E_b < 1
    assert u.e_max_syst == pytest.approx(math.hypot(xa, ya), rel=1e-12)
    E_d = (E_dx + E_dy) / 2
    assert u.wheel_diameter_left == pytest.approx(2 * D / (E_d + 1), rel=1e-12)
    assert u.wheel_diameter_right == pytest.approx(2 * D / (1 / E_d + 1), rel=1e-12)
    al, be = (a_x + a_y) / 2, (b_x + b_y) / 2
    after = max(math.hypot(xc + 2 * L * (al + be), yc + 2 * L * (al + be)),
                math.hypot(xa + 2 * L * (al - be), ya - 2 * L * (al - be)))
    assert u.e_max_syst_predicted_after == pytest.approx(after, rel=1e-12)


@pytest.mark.parametrize("alpha, beta", [(0.004, 0.0015), (-0.003, 0.002), (0.01, -0.004)])
def test_umbmark_refined_recovers_the_exact_square(alpha, beta):
    """With refinement the centroids of an exact square (complex-number arcs) give back its
    α and β: E_b = (π/2)/(π/2 − α) and E_d = (L/β + b/2)/(L/β − b/2) (the arc radius L/β),
    the wheel diameters and wheelbase from them, and a predicted error after of 0."""
    L, b, D = 4.0, 0.34, 0.15
    cw, ccw = _square_brute(alpha, beta, L, -1), _square_brute(alpha, beta, L, 1)
    u = umbmark(L, b, D, np.stack([cw, cw]), ccw[None], refine=True)
    E_b = (math.pi / 2) / (math.pi / 2 - alpha)
    E_d = (L / beta + b / 2) / (L / beta - b / 2)
    assert u.E_b == pytest.approx(E_b, rel=1e-9)
    assert u.E_d == pytest.approx(E_d, rel=1e-9)
    assert u.wheelbase == pytest.approx(E_b * b, rel=1e-9)
    assert u.wheel_diameter_left == pytest.approx(2 * D / (E_d + 1), rel=1e-9)
    assert u.wheel_diameter_right == pytest.approx(2 * D / (1 / E_d + 1), rel=1e-9)
    assert u.e_max_syst_predicted_after < 1e-9 and u.refined is True
    # the formula values are reported as they are without refinement
    f = umbmark(L, b, D, np.stack([cw, cw]), ccw[None], refine=False)
    assert (u.E_d_formula, u.E_b_formula, u.alpha_x, u.beta_y) == (f.E_d, f.E_b, f.alpha_x,
                                                                   f.beta_y)


def test_umbmark_without_curvature_has_E_d_one():
    """β = 0 exactly (a pure wheelbase error: cw and ccw centroids mirror in y) gives
    E_d = 1 and equal wheel diameters, refined or not."""
    L, alpha = 4.0, 0.003
    cw, ccw = _square_brute(alpha, 0.0, L, -1), _square_brute(alpha, 0.0, L, 1)
    for refine in (False, True):
        u = umbmark(L, 0.34, 0.15, cw[None], ccw[None], refine=refine)
        assert u.E_d == pytest.approx(1.0, abs=1e-9)
        assert u.wheel_diameter_left == pytest.approx(0.15, rel=1e-9)
        assert u.wheel_diameter_right == pytest.approx(0.15, rel=1e-9)
    zero = umbmark(L, 0.34, 0.15, [[0.0, 0.0]], [[0.0, 0.0]], refine=False)
    assert (zero.E_d, zero.E_b, zero.E_d_x, zero.E_d_y) == (1.0, 1.0, 1.0, 1.0)
    assert umbmark(L, 0.34, 0.15, [[0.0, 0.0]], [[0.0, 0.0]], refine=True).E_d == 1.0


def test_square_path_error_and_unidirectional_hand_case():
    """square_path_error: truth from (1, 2) to (1.1, 2.3) with start heading π/2 is (0.3, −0.1)
    in the start frame, minus the odometry's (0.25, −0.15): (0.05, 0.05). unidirectional:
    the mean of (0.1, 0.2) and (0.11, 0.19) and its distance √(0.105² + 0.195²)."""
    from loctool.pipeline.calibration import square_path_error, unidirectional

    gt = np.array([[1.0, 2.0], [5.0, 5.0], [1.1, 2.3]])
    np.testing.assert_allclose(square_path_error(gt, math.pi / 2, [0.25, -0.15]), [0.05, 0.05],
                               atol=1e-12)
    np.testing.assert_allclose(square_path_error(gt, 0.0, [0.0, 0.0]), [0.1, 0.3], atol=1e-12)
    u = unidirectional([[0.1, 0.2], [0.11, 0.19]])
    np.testing.assert_allclose(u["centroid"], [0.105, 0.195], rtol=1e-12)
    assert u["r_cg"] == pytest.approx(math.hypot(0.105, 0.195), rel=1e-12)
    e32 = np.array([[0.1, 0.2], [0.11, 0.19], [0.3, 0.7]], np.float32)   # float64 inside
    u32, u64 = unidirectional(e32), unidirectional(e32.astype(float))
    assert u32["centroid"].dtype == np.float64 and u32["r_cg"] == u64["r_cg"]
    np.testing.assert_array_equal(u32["centroid"], u64["centroid"])


# ---------------------------------------------------------------------------------------
# least squares against ground truth

def _drive(D_L, D_R, b, rng=None, k=(0.0, 0.0), n=300, hz=25.0):
    """A drive of n encoder stamps (forward 0.4–0.5 m/s, turning left and right): the wheel
    angles a robot of wheel diameters D_L, D_R and wheelbase b reads, and its true poses by
    the midpoint rule, one step at a time; with ``rng`` each wheel's true travel differs
    from the read one by N(0, k|ds|) (the chapter's error model, k = (k_r, k_l))."""
    t = np.arange(n) / hz
    v = 0.45 + 0.05 * np.sin(0.7 * t)
    w = 0.6 * np.sin(0.5 * t) + 0.2
    ds_r, ds_l = (v + w * b / 2)[:-1] / hz, (v - w * b / 2)[:-1] / hz
    tr, tl = ds_r.copy(), ds_l.copy()
    if rng is not None:
        tr += np.sqrt(k[0] * np.abs(ds_r)) * rng.standard_normal(n - 1)
        tl += np.sqrt(k[1] * np.abs(ds_l)) * rng.standard_normal(n - 1)
    ang = np.zeros((n, 2))
    ang[1:, 0], ang[1:, 1] = np.cumsum(2 * ds_l / D_L), np.cumsum(2 * ds_r / D_R)
    pose = np.zeros((n, 3))
    pose[0] = (1.0, -2.0, 0.3)
    for i in range(n - 1):
        ds, dth = (tr[i] + tl[i]) / 2, (tr[i] - tl[i]) / b
        m = pose[i, 2] + dth / 2
        pose[i + 1] = pose[i] + (ds * math.cos(m), ds * math.sin(m), dth)
    pose[:, 2] = np.angle(np.exp(1j * pose[:, 2]))
    return CalibrationRun((t * 1e9).astype(np.int64), ang, pose)


def test_fit_odometry_recovers_an_exact_robot():
    """On noise-free drives of a robot with D_L = 0.151, D_R = 0.1495, b = 0.345 (nominal
    0.15, 0.15, 0.34), fit_odometry returns its geometry to 1e-9 (the drives' truth is the
    midpoint rule's, as loctool's dead reckoning, so the residuals vanish there) and as many
    windows as a running sum of travel (|Δθ|·b/2 with the nominal b) cut every 0.5 m."""
    true = (0.151, 0.1495, 0.345)
    runs = [_drive(*true), _drive(*true, n=200)]
    c = fit_odometry(runs, RobotProfile(), 0.5)
    np.testing.assert_allclose([c.wheel_diameter_left, c.wheel_diameter_right, c.wheelbase],
                               true, rtol=1e-9)
    assert np.all(c.residual_rms < 1e-9)
    windows = 0
    for r in runs:
        d = np.diff(r.truth, axis=0)
        step = np.hypot(d[:, 0], d[:, 1]) + np.abs(np.angle(np.exp(1j * d[:, 2]))) * 0.34 / 2
        travel, marks = 0.0, 1
        for s in step[:-1]:
            travel += s
            marks = max(marks, math.floor(travel / 0.5) + 1)
        windows += marks
    assert c.windows == windows
    # the short drive alone: 6 windows of 0.8 m are enough, 5 of 0.9 m are not
    six = fit_odometry(runs[1:], RobotProfile(), 0.8)
    assert six.windows == 6
    np.testing.assert_allclose(six.wheelbase, true[2], rtol=1e-9)
    with pytest.raises(DataError, match="only 5 windows of 0.9 m"):
        fit_odometry(runs[1:], RobotProfile(), 0.9)
    with pytest.raises(DataError, match="at least one run"):
        fit_odometry([], RobotProfile(), 0.5)


def _window_model(rng, n=400, k=(2e-5, 1e-5)):
    """n random window covariances per unit k_r (A) and k_l (B), SPD, and errors E drawn
    from N(0, k_r A + k_l B)."""
    G = rng.standard_normal((2, n, 3, 3)) * np.array([1.0, 1.0, 2.0])[:, None]
    A, B = G @ G.transpose(0, 1, 3, 2) + 0.1 * np.eye(3)
    P = k[0] * A + k[1] * B
    E = np.einsum("nij,nj->ni", np.linalg.cholesky(P), rng.standard_normal((n, 3)))
    return A, B, E


def _nll_scipy(logk, A, B, E):
    """−Σ log N(E; 0, k_r A + k_l B) by scipy.stats, less the constants 3/2 log 2π."""
    from scipy.stats import multivariate_normal

    kr, kl = np.exp(logk)
    P = kr * A + kl * B + 1e-12 * np.eye(3)
    return -sum(multivariate_normal(np.zeros(3), p).logpdf(e) for p, e in zip(P, E)) \
        - 1.5 * len(E) * math.log(2 * math.pi)


def _nll_cholesky(logk, A, B, E):
    """The same by Cholesky factors: Σ log diag(C) + ½|C⁻¹e|², P = C Cᵀ."""
    kr, kl = np.exp(logk)
    C = np.linalg.cholesky(kr * A + kl * B + 1e-12 * np.eye(3))
    z = np.linalg.solve(C, E[..., None])[..., 0]
    return float(np.sum(np.log(np.diagonal(C, axis1=1, axis2=2))) + 0.5 * np.sum(z * z))


def test_window_likelihood_is_scipys_multivariate_normal():
    """_nll equals the negative log-likelihood of scipy.stats.multivariate_normal (constant
    terms aside) at several k."""
    from loctool.pipeline.calibration import _nll

    A, B, E = _window_model(np.random.default_rng(0), n=30)
    for logk in ([-10.8, -11.5], [-9.0, -13.0], [-12.0, -10.0]):
        want = _nll_scipy(logk, A, B, E)
        assert _nll(np.array(logk), A, B, E) == pytest.approx(want, rel=1e-12)
        assert _nll_cholesky(logk, A, B, E) == pytest.approx(want, rel=1e-12)


def test_noise_fit_is_the_maximum_likelihood_and_its_hessian():
    """_noise_fit's k_r, k_l maximise the likelihood (L-BFGS-B on its Cholesky form, checked
    against scipy.stats above, in log k from another start gives the same to 1e-3), lie
    near the k the errors were drawn with, and its covariance of log k is the inverse of the
    likelihood's Hessian by central differences."""
    from scipy.optimize import minimize

    from loctool.pipeline.calibration import _noise_fit
    from tests.oracles import central

    A, B, E = _window_model(np.random.default_rng(1))
    k_r, k_l, cov = _noise_fit(A, B, E, RobotProfile(k_r=1e-5, k_l=1e-5))
    ml = minimize(_nll_cholesky, [-9.0, -9.0], args=(A, B, E), method="L-BFGS-B",
                  options={"ftol": 1e-14, "gtol": 1e-10})
    np.testing.assert_allclose([k_r, k_l], np.exp(ml.x), rtol=1e-3)
    assert abs(k_r / 2e-5 - 1) < 0.2 and abs(k_l / 1e-5 - 1) < 0.3

    def grad(q):
        return central(lambda z: np.array([_nll_cholesky(z, A, B, E)]), q, eps=1e-4)[0]

    H = central(grad, np.log([k_r, k_l]), eps=1e-4)
    np.testing.assert_allclose(cov, np.linalg.inv(0.5 * (H + H.T)), rtol=1e-3)


def test_window_covariances_are_the_linearised_wheel_noise():
    """Each window's covariance per unit k_r (A) and k_l (B) equals J diag(|ds|) Jᵀ with J
    the central differences of the window's relative pose (in its start frame) in each
    right (A) or left (B) wheel travel of the window's steps, dead-reckoned here step by
    step; E is that relative pose less the truth's, its angle wrapped."""
    from loctool.pipeline.calibration import _relative, _window_covariances, _Windows, _windows
    from tests.oracles import central, wrap

    geo = np.array([0.151, 0.1495, 0.345])
    run = _drive(*geo, rng=np.random.default_rng(4), k=(2e-5, 1e-5), n=80)
    w = _windows(run, 0.34, 0.5)
    win = _Windows([run], [w], [_relative(run.truth, w)])
    A, B, E = _window_covariances(geo, win)
    d = np.diff(run.wheel_angles, axis=0)
    ds_l, ds_r = d[:, 0] * geo[0] / 2, d[:, 1] * geo[1] / 2

    def rel(dr, dl):
        """Every window's end pose in its start frame, (x, y, θ) stacked."""
        x, y, th = run.truth[0]
        pose = [(x, y, th)]
        for a, b in zip(dr, dl):
            ds, dth = (a + b) / 2, (a - b) / geo[2]
            x, y = x + ds * math.cos(th + dth / 2), y + ds * math.sin(th + dth / 2)
            th += dth
            pose.append((x, y, th))
        P = np.array(pose)
        out = []
        for i, j in zip(w[:-1], w[1:]):
            c, s = math.cos(P[i, 2]), math.sin(P[i, 2])
            dx, dy = P[j, :2] - P[i, :2]
            out.append([c * dx + s * dy, -s * dx + c * dy, P[j, 2] - P[i, 2]])
        return np.array(out)

    J_r = central(lambda q: rel(q, ds_l), ds_r, eps=1e-7)          # (W, 3, steps)
    J_l = central(lambda q: rel(ds_r, q), ds_l, eps=1e-7)
    np.testing.assert_allclose(A, J_r * np.abs(ds_r) @ J_r.transpose(0, 2, 1), rtol=1e-5,
                               atol=1e-14)
    np.testing.assert_allclose(B, J_l * np.abs(ds_l) @ J_l.transpose(0, 2, 1), rtol=1e-5,
                               atol=1e-14)
    want = rel(ds_r, ds_l) - win.truth[0]
    want[:, 2] = wrap(want[:, 2])
    np.testing.assert_allclose(E, want, atol=1e-12)
    assert np.abs(E).max() > 1e-4                      # the truth's wheel noise is seen


@pytest.fixture(scope="module")
def office_log():
    """The bundled office sample (ground truth, odometry, wheels) as loctool reads it."""
    from pathlib import Path

    from loctool.formats import load_dataset

    return load_dataset(Path(__file__).resolve().parents[2] / "samples/office/run_000/log.mcap")


def _yaw(q):
    """Yaw of (x, y, z, w) quaternions by scipy."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, float)).as_euler("zyx")[..., 0]


def test_return_error_of_a_log(office_log, progress_log):
    """return_error of the office sample: the truth's final minus start position rotated
    into the start heading (scipy's quaternion yaw), less the odometry's final position; the
    direction as the truth says, else the sign of the odometry's unwrapped turning; without
    an odometry stream the wheels dead-reckoned here by the midpoint rule give the final
    position. square_runs_from_logs files the errors by direction with a note each."""
    from dataclasses import replace

    from loctool.pipeline.calibration import (
        CalibrateConfig,
        CalibrationLog,
        nominal_square,
        return_error,
        square_runs_from_logs,
    )

    ds, robot = office_log, RobotProfile()
    gt, odo, wh = ds.require("ground_truth"), ds.require("odometry"), ds.require("wheels")
    p = np.array(gt["position"])[:, :2]
    yaw0 = _yaw(np.array(gt["orientation"])[0])
    c, s = math.cos(yaw0), math.sin(yaw0)
    d = p[-1] - p[0]
    start_frame = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    want = start_frame - np.array(odo["position"])[-1, :2]
    turned = np.unwrap(_yaw(np.array(odo["orientation"])))
    way = "ccw" if turned[-1] > turned[0] else "cw"
    for given, expect in (("cw", "cw"), ("ccw", "ccw"), (None, way), ("up", way)):
        got_dir, e = return_error(CalibrationLog("a", ds, given), robot)
        assert got_dir == expect
        np.testing.assert_allclose(e, want, rtol=1e-9, atol=1e-12)
    # the odometry's headings mirrored (z of the quaternions negated): a clockwise run, and a
    # direction given is kept whatever the odometry turned
    mirrored = replace(odo, columns={**odo.columns, "orientation": np.array(
        odo["orientation"]) * [1.0, 1.0, -1.0, 1.0]})
    cw_ds = replace(ds, streams={**ds.streams, ds.selected["odometry"]: mirrored})
    for given, expect in (("cw", "cw"), ("ccw", "ccw"), (None, "cw")):
        got_dir, e = return_error(CalibrationLog("m", cw_ds, given), robot)
        assert got_dir == expect
        np.testing.assert_allclose(e, want, rtol=1e-9, atol=1e-12)
    # turning 0.5 rad left in all is ccw; never turning (the sum is not > 0) is cw
    from scipy.spatial.transform import Rotation

    for total, expect in ((0.5, "ccw"), (0.0, "cw")):
        yaw = np.linspace(0.0, total, len(odo))
        q = Rotation.from_euler("z", yaw[:, None]).as_quat() if total else np.tile([0, 0, 0, 1.0],
                                                                           (len(odo), 1))
        turned_ds = replace(ds, streams={**ds.streams, ds.selected["odometry"]: replace(
            odo, columns={**odo.columns, "orientation": q})})
        assert return_error(CalibrationLog("t", turned_ds), robot)[0] == expect, total
    no_gt = replace(ds, selected={k: v for k, v in ds.selected.items() if k != "ground_truth"})
    with pytest.raises(DataError, match=r"has no ground_truth stream \(UMBmark from logs needs "
                                        r"the absolute position\); its topics"):
        return_error(CalibrationLog("g", no_gt, "cw"), robot)
    # no odometry stream: the wheels' dead reckoning (left, right wheel angles)
    no_odo = replace(ds, selected={k: v for k, v in ds.selected.items() if k != "odometry"})
    a = np.array(wh["position"], float)
    dl, dr = np.diff(a[:, 0]) * 0.15 / 2, np.diff(a[:, 1]) * 0.15 / 2
    th = np.concatenate([[0.0], np.cumsum((dr - dl) / 0.34)])
    mid = th[:-1] + (dr - dl) / 0.34 / 2
    final = np.array([np.sum((dr + dl) / 2 * np.cos(mid)), np.sum((dr + dl) / 2 * np.sin(mid))])
    got_dir, e = return_error(CalibrationLog("b", no_odo, "cw"), robot)
    np.testing.assert_allclose(e, start_frame - final, rtol=1e-9, atol=1e-12)
    nominal = nominal_square(CalibrateConfig(square_side=3.0), RobotProfile(
        wheel_diameter_left=0.14, wheel_diameter_right=0.16, wheelbase=0.4))
    assert (nominal.square_side, nominal.wheelbase) == (3.0, 0.4)
    assert nominal.wheel_diameter == pytest.approx(0.15, rel=1e-15)
    ticks = progress_log.ticks
    runs = square_runs_from_logs([CalibrationLog("r1", ds, "cw"), CalibrationLog("r2", ds, "ccw"),
                                  CalibrationLog("r3", ds, "cw")], nominal, robot, total=3,
                                 progress=progress_log)
    np.testing.assert_allclose(runs.cw, [want, want], rtol=1e-9)
    np.testing.assert_allclose(runs.ccw, [want], rtol=1e-9)
    assert runs.square_side == 3.0 and runs.wheelbase == 0.4
    assert runs.notes[1] == f"r2: ccw run, return error ({want[0]:.4f}, {want[1]:.4f}) m"
    assert ticks == [("logs", 3, 1, {"cw": 1, "ccw": 0}), ("logs", 3, 1, {"cw": 1, "ccw": 1}),
                     ("logs", 3, 1, {"cw": 2, "ccw": 1})]
    # a log without odometry is dead-reckoned with the profile given
    wheels_only = square_runs_from_logs([CalibrationLog("w", no_odo, "cw")], nominal, robot)
    np.testing.assert_allclose(wheels_only.cw, [start_frame - final], rtol=1e-9, atol=1e-12)
    assert wheels_only.ccw.shape == (0, 2)


def test_square_path_stage_reports_umbmarks_values():
    """calibrate_square_path's metrics and robot fragment are umbmark's values, the
    refinement as configured; one direction gives the centroid only."""
    from loctool.pipeline.calibration import CalibrateConfig, SquareRuns, calibrate_square_path

    L = 4.0
    cw = np.stack([square_return(0.002, -0.001, L, -1), square_return(0.0021, -0.001, L, -1)])
    ccw = square_return(0.002, -0.0012, L, 1)[None]
    for refine in (True, False):
        res = calibrate_square_path(SquareRuns(L, 0.34, 0.15, cw, ccw, ("n1",)),
                                    CalibrateConfig(umbmark_refine=refine))
        u = umbmark(L, 0.34, 0.15, cw, ccw, refine=refine)
        m = res.metrics
        for key, val in (("E_d", u.E_d), ("E_b", u.E_b), ("E_d_x", u.E_d_x), ("E_d_y", u.E_d_y),
                         ("E_b_x", u.E_b_x), ("E_b_y", u.E_b_y), ("E_d_formula", u.E_d_formula),
                         ("E_b_formula", u.E_b_formula), ("alpha_x_rad", u.alpha_x),
                         ("beta_x_rad", u.beta_x), ("alpha_y_rad", u.alpha_y),
                         ("beta_y_rad", u.beta_y), ("r_cg_cw_m", u.r_cg_cw),
                         ("r_cg_ccw_m", u.r_cg_ccw), ("e_max_syst_m", u.e_max_syst),
                         ("e_max_syst_predicted_after_m", u.e_max_syst_predicted_after),
                         ("wheel_diameter_left_m", u.wheel_diameter_left),
                         ("wheel_diameter_right_m", u.wheel_diameter_right),
                         ("wheelbase_m", u.wheelbase)):
            assert m[key] == val, key
        np.testing.assert_array_equal(m["centroid_cw_m"], u.centroid_cw)
        np.testing.assert_array_equal(m["centroid_ccw_m"], u.centroid_ccw)
        assert (m["refined"], m["runs_cw"], m["runs_ccw"], m["square_side_m"],
                m["calibrated"]) == (refine, 2, 1, L, True)
        assert res.documents["calibration.yaml"][1] == {"robot": {
            "wheel_diameter_left": u.wheel_diameter_left,
            "wheel_diameter_right": u.wheel_diameter_right, "wheelbase": u.wheelbase}}
        fig = res.figures["square_path.png"].args
        assert set(fig) == {"cw", "ccw", "c_cw", "c_ccw", "title"}
        assert np.array_equal(fig["cw"], cw) and np.array_equal(fig["ccw"], ccw)
        assert np.array_equal(fig["c_cw"], u.centroid_cw)
        assert np.array_equal(fig["c_ccw"], u.centroid_ccw)
        assert fig["title"] == (f"UMBmark: E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}\n"
                                f"E_max,syst = {1000 * u.e_max_syst:.1f} mm")
        assert res.summary == (f"E_d = {u.E_d:.5f}, E_b = {u.E_b:.5f}; E_max,syst "
                               f"{1000 * u.e_max_syst:.1f} mm → "
                               f"{1000 * u.e_max_syst_predicted_after:.1f} mm predicted")
        assert res.notes == ["n1"]
    # an error of half a metre: the summary's and title's millimetres to the first decimal
    big = calibrate_square_path(SquareRuns(L, 0.34, 0.15, square_return(0.06, -0.02, L, -1)[None],
                                           square_return(0.06, -0.02, L, 1)[None]),
                                CalibrateConfig())
    e_mm = 1000 * big.metrics["e_max_syst_m"]
    assert e_mm > 400 and f"E_max,syst {e_mm:.1f} mm →" in big.summary
    assert big.figures["square_path.png"].args["title"].endswith(f"E_max,syst = {e_mm:.1f} mm")
    one = calibrate_square_path(SquareRuns(L, 0.34, 0.15, ccw=cw, notes=("n2",)),
                                CalibrateConfig())
    assert one.metrics["direction"] == "ccw" and one.metrics["runs"] == 2
    np.testing.assert_allclose(one.metrics["centroid_m"], cw.mean(axis=0), rtol=1e-12)
    assert one.metrics["r_cg_m"] == pytest.approx(np.hypot(*cw.mean(axis=0)), rel=1e-12)
    assert one.notes == ["n2"] and one.figures["square_path.png"].args["c_cw"] is None
    assert one.figures["square_path.png"].args["title"] == "UMBmark (unidirectional)"
    c = cw.mean(axis=0)
    assert one.summary == (f"unidirectional: return error centroid {np.round(c, 4)} m, "
                           "no calibration (see the warning)")
    assert np.array_equal(one.figures["square_path.png"].args["c_ccw"], c)
    assert one.warnings[0].startswith("unidirectional experiment: a wheel-diameter error and a "
                                      "wheelbase error can cancel in one direction")
    only_cw = calibrate_square_path(SquareRuns(L, 0.34, 0.15, cw=cw), CalibrateConfig())
    assert only_cw.metrics["direction"] == "cw" and only_cw.metrics["runs"] == 2
    fig = only_cw.figures["square_path.png"].args
    assert np.array_equal(fig["c_cw"], c) and fig["c_ccw"] is None


def _invert(u, L, b):
    """α, β back from a refined Umbmark: E_b = (π/2)/(π/2 − α), E_d = (L/β + b/2)/(L/β − b/2)."""
    alpha = math.pi / 2 * (1 - 1 / u.E_b)
    beta = L / (b / 2 * (u.E_d + 1) / (u.E_d - 1))
    return alpha, beta


@pytest.mark.parametrize("target", [(-0.12, -0.04, -0.08, 0.02), (0.03, 0.09, 0.05, -0.15),
                                    (-0.05, -0.01, -0.3, 0.1)])
def test_umbmark_refined_is_the_least_squares_square(target):
    """Centroids no square returns exactly (four numbers, two unknowns): the refined α, β are
    the least-squares fit of the complex-number square to them, as scipy's least_squares
    finds it (3-point Jacobian, tolerances 1e-15) from the first-order values, to the 1e-6
    the problem's conditioning leaves (the cost is flat to 1e-16 within 1e-9 rad); refine
    is the default."""
    from scipy.optimize import least_squares

    L, b = 4.0, 0.34
    xc, yc, xa, ya = target
    u = umbmark(L, b, 0.15, [[xc, yc]], [[xa, ya]])
    assert u.refined is True

    def res(q):
        return np.concatenate([_square_brute(q[0], q[1], L, -1),
                               _square_brute(q[0], q[1], L, 1)]) - np.array(target)

    start = [(u.alpha_x + u.alpha_y) / 2, (u.beta_x + u.beta_y) / 2]
    ref = least_squares(res, start, jac="3-point", xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    np.testing.assert_allclose(_invert(u, L, b), ref, rtol=1e-6)
    fit = np.linalg.norm(res(ref)[:2]), np.linalg.norm(res(ref)[2:])
    assert u.e_max_syst_predicted_after == pytest.approx(max(fit), rel=1e-6)


def test_umbmark_of_float32_and_integer_errors():
    """Return errors given as float32 (or Python ints) give the float64 values' results
    exactly: umbmark works in float64 whatever it is given."""
    cw32 = np.array([[-0.10, -0.05], [-0.14, -0.03]], np.float32)
    ccw32 = np.array([[-0.07, 0.01], [-0.09, 0.03]], np.float32)
    for refine in (False, True):
        u32 = umbmark(4.0, 0.34, 0.15, cw32, ccw32, refine=refine)
        u64 = umbmark(4.0, 0.34, 0.15, cw32.astype(float), ccw32.astype(float), refine=refine)
        for f in ("alpha_x", "beta_x", "alpha_y", "beta_y", "E_d", "E_b", "e_max_syst",
                  "e_max_syst_predicted_after", "wheelbase"):
            assert getattr(u32, f) == getattr(u64, f), f
        assert u32.centroid_cw.dtype == np.float64 and u32.centroid_ccw.dtype == np.float64
    ui = umbmark(4.0, 0.34, 0.15, [[-1, 0], [0, -1]], [[1, 1]], refine=False)
    uf = umbmark(4.0, 0.34, 0.15, [[-1.0, 0.0], [0.0, -1.0]], [[1.0, 1.0]], refine=False)
    assert (ui.E_d, ui.E_b) == (uf.E_d, uf.E_b)


def test_e_d_cutoff_hand_case():
    """β of exactly 1e-15 (L = 0.25 m: β_x = (x_cw − x_ccw)/(−1)) still goes through the
    formula, R = (L/2)/sin(β/2) = 2.5e14 m, E_d = (R + b/2)/(R − b/2) = 1 + 1.4e-15: the
    cutoff is below 1e-15 only."""
    u = umbmark(0.25, 0.34, 0.15, [[-1e-15, 0.0]], [[0.0, 0.0]], refine=False)
    assert u.beta_x == 1e-15
    R = 0.125 / math.sin(0.5e-15)
    assert u.E_d_x == (R + 0.17) / (R - 0.17) and u.E_d_x > 1.0


def _window_poses(run, q, w):
    """Each window [w_i, w_{i+1}]'s end pose in its start frame: dead reckoning of the wheel
    angles with the geometry q = (D_L, D_R, b) by the midpoint rule from the true start (or
    the truth itself for q None), by complex numbers."""
    if q is None:
        z, th = run.truth[:, 0] + 1j * run.truth[:, 1], np.unwrap(run.truth[:, 2])
    else:
        d = np.diff(run.wheel_angles, axis=0)
        dl, dr = d[:, 0] * q[0] / 2, d[:, 1] * q[1] / 2
        ds, dth = (dr + dl) / 2, (dr - dl) / q[2]
        th = run.truth[0, 2] + np.concatenate([[0.0], np.cumsum(dth)])
        z = run.truth[0, 0] + 1j * run.truth[0, 1] + np.concatenate(
            [[0.0], np.cumsum(ds * np.exp(1j * (th[:-1] + dth / 2)))])
    rel = (z[w[1:]] - z[w[:-1]]) * np.exp(-1j * th[w[:-1]])
    return np.stack([rel.real, rel.imag, th[w[1:]] - th[w[:-1]]], axis=1)


def _brute_windows(run, b, window_m):
    """Window bounds by a running sum of travel (|Δθ|·b/2 counted): a bound at the first
    stamp reaching each multiple of window_m below the total, and at the last stamp."""
    d = np.diff(run.truth, axis=0)
    step = np.hypot(d[:, 0], d[:, 1]) + np.abs(np.angle(np.exp(1j * d[:, 2]))) * b / 2
    total, marks, travel, k = step.sum(), [], 0.0, 0
    for i in range(len(run.truth)):
        while k * window_m < total and travel >= k * window_m:
            marks.append(i)
            k += 1
        travel += step[i] if i < len(step) else 0.0
    return np.array(sorted(set(marks + [len(run.truth) - 1])))


def test_windows_of_steps_longer_than_the_window():
    """Stamps 1 m apart cut into 0.5 m windows: a bound at every stamp (the first reaching
    each multiple of 0.5 m below the 3.5 m total: 0, 1, 1, 2, 2, 3, 3) and at the last one,
    [0, 1, 2, 3, 4] by hand and by the running sum; and with a turn on the spot counted as
    |Δθ|·b/2 of travel."""
    from loctool.pipeline.calibration import CalibrationRun, _windows

    x = np.array([0.0, 1.0, 2.0, 3.0, 3.5])
    run = CalibrationRun(np.arange(5, dtype=np.int64), np.zeros((5, 2)),
                         np.column_stack([x, np.zeros(5), np.zeros(5)]))
    np.testing.assert_array_equal(_windows(run, 0.34, 0.5), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(_windows(run, 0.34, 0.5), _brute_windows(run, 0.34, 0.5))
    turn = CalibrationRun(run.stamps, run.wheel_angles,
                          np.column_stack([np.zeros(5), np.zeros(5), [0, 2, 4, 6, 7]]))
    # |Δθ| 2, 2, 2, 1 rad at b/2 = 0.5 m: 1, 1, 1, 0.5 m of travel, the same bounds
    np.testing.assert_array_equal(_windows(turn, 1.0, 0.5), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(_windows(turn, 1.0, 0.5), _brute_windows(turn, 1.0, 0.5))


def test_fit_odometry_is_the_weighted_least_squares_of_its_windows():
    """On three noisy drives (k_r = 2e-5, k_l = 1e-5 m): the geometry first fitted unweighted
    (scipy least_squares on the windows' pose errors dead-reckoned here) gives the window
    errors E (residual_rms their RMS) and, with loctool's window covariances there and the
    fitted k, the weights P⁻¹ = (k_r A + k_l B)⁻¹ of the final fit: the geometry is scipy's
    least_squares of the whitened errors, its std the square roots of (JᵀJ)⁻¹'s diagonal;
    the k's std is k·σ(log k) of the likelihood's curvature."""
    from scipy.optimize import least_squares

    from loctool.pipeline.calibration import _noise_fit, _window_covariances, _Windows
    from tests.oracles import wrap

    geo = (0.151, 0.1495, 0.345)
    runs = [_drive(*geo, rng=np.random.default_rng(6), k=(2e-5, 1e-5), n=300),
            _drive(*geo, rng=np.random.default_rng(7), k=(2e-5, 1e-5), n=150),
            _drive(*geo, rng=np.random.default_rng(8), k=(2e-5, 1e-5), n=120)]
    nominal = RobotProfile()
    c = fit_odometry(runs, nominal, 0.5)
    ws = [_brute_windows(r, nominal.wheelbase, 0.5) for r in runs]
    truth = [_window_poses(r, None, w) for r, w in zip(runs, ws)]

    def err(q):
        e = np.concatenate([_window_poses(r, q, w) - t for r, w, t in zip(runs, ws, truth)])
        e[:, 2] = wrap(e[:, 2])
        return e

    p0 = np.array([0.15, 0.15, 0.34])
    p1 = least_squares(lambda q: err(q).ravel(), p0, x_scale=p0, xtol=1e-15, ftol=1e-15).x
    E = err(p1)
    np.testing.assert_allclose(c.residual_rms, np.sqrt(np.mean(E ** 2, axis=0)), rtol=1e-5)
    truth_wrapped = [t.copy() for t in truth]
    for t in truth_wrapped:
        t[:, 2] = wrap(t[:, 2])
    A, B, E_lib = _window_covariances(p1, _Windows(runs, ws, truth_wrapped))
    np.testing.assert_allclose(E_lib, E, rtol=1e-6, atol=1e-12)
    C = np.linalg.cholesky(c.k_r * A + c.k_l * B + 1e-12 * np.eye(3))

    def white(q):
        return np.linalg.solve(C, err(q)[..., None])[..., 0].ravel()

    fit = least_squares(white, p1, x_scale=p0, xtol=1e-15, ftol=1e-15)
    np.testing.assert_allclose([c.wheel_diameter_left, c.wheel_diameter_right, c.wheelbase],
                               fit.x, rtol=1e-8)
    std = np.sqrt(np.diag(np.linalg.inv(fit.jac.T @ fit.jac)))
    np.testing.assert_allclose([c.std["wheel_diameter_left"], c.std["wheel_diameter_right"],
                                c.std["wheelbase"]], std, rtol=1e-3)
    k_r, k_l, cov = _noise_fit(A, B, E, nominal)
    assert (c.k_r, c.k_l) == pytest.approx((k_r, k_l), rel=1e-4)
    assert c.std["k_r"] == pytest.approx(k_r * math.sqrt(cov[0, 0]), rel=1e-3)
    assert c.std["k_l"] == pytest.approx(k_l * math.sqrt(cov[1, 1]), rel=1e-3)
    assert c.windows == sum(len(w) - 1 for w in ws)


def _with_stream(ds, kind, keep):
    """The dataset with its ``kind`` stream cut to the records ``keep``."""
    from dataclasses import replace

    st = ds.require(kind)
    cut = replace(st, stamps=st.stamps[keep], columns={k: np.asarray(v)[keep] for k, v in
                                                       st.columns.items()},
                  log_stamps=None if st.log_stamps is None else st.log_stamps[keep])
    return replace(ds, streams={**ds.streams, ds.selected[kind]: cut})


def test_calibration_run_associates_truth_to_the_encoders(office_log):
    """calibration_run on the office sample (truth and encoders at the same 20 Hz stamps) with
    two holes cut in the truth: across 1.0 s (= 20 × max_diff_s) the truth is interpolated
    (positions as np.interp, yaw by scipy's Slerp), across 1.05 s the encoder stamps inside
    are dropped; fewer than 10 stamps in common is an error, 10 are enough."""
    from scipy.spatial.transform import Rotation, Slerp

    from loctool.pipeline.calibration import CalibrationLog, calibration_run

    gt, wh = office_log.require("ground_truth"), office_log.require("wheels")
    n = len(gt)
    hole1, hole2 = np.arange(101, 120), np.arange(301, 321)       # 19 and 20 records
    hole3 = np.arange(501, 520)               # 19 records, and the next one 1 ns later
    keep = np.setdiff1d(np.arange(n), np.concatenate([hole1, hole2, hole3]))
    ds = _with_stream(office_log, "ground_truth", keep)
    gt_cut = ds.require("ground_truth")
    stamps = np.array(gt_cut.stamps)
    stamps[np.searchsorted(keep, 520)] += 1
    from dataclasses import replace

    ds = replace(ds, streams={**ds.streams, ds.selected["ground_truth"]: replace(
        gt_cut, stamps=stamps)})
    r = calibration_run(CalibrationLog("holes", ds), 0.05)
    want = np.setdiff1d(np.arange(n), np.concatenate([hole2, np.arange(501, 521)]))
    np.testing.assert_array_equal(r.stamps, np.array(wh.stamps)[want])
    np.testing.assert_array_equal(r.wheel_angles, np.array(wh["position"])[want])
    t = (np.array(gt.stamps) - gt.stamps[0]).astype(float)    # float ns near 0: exact
    t_keep = (stamps - gt.stamps[0]).astype(float)
    pos = np.array(gt["position"])
    for k in (0, 1):
        np.testing.assert_allclose(r.truth[:, k], np.interp(t[want], t_keep, pos[keep, k]),
                                   rtol=1e-12, atol=1e-12)
    rot = Slerp(t_keep, Rotation.from_quat(np.array(gt["orientation"])[keep]))(t[want])
    yaw = rot.as_euler("zyx")[:, 0]
    np.testing.assert_allclose(np.angle(np.exp(1j * (r.truth[:, 2] - yaw))), 0.0, atol=1e-9)
    ten = calibration_run(CalibrationLog("ten", _with_stream(office_log, "ground_truth",
                                                            np.arange(10))), 0.05)
    assert len(ten.stamps) == 10
    for kind, words in (("wheels", "wheels stream (calibrate odometry needs wheel encoders);"),
                        ("ground_truth", "truth stream (calibrate odometry needs ground truth);")):
        without = replace(office_log, selected={k: v for k, v in office_log.selected.items()
                                                if k != kind})
        with pytest.raises(DataError, match=re.escape(words)):
            calibration_run(CalibrationLog("x", without), 0.05)
    with pytest.raises(DataError, match="nine: wheel encoders and ground truth do not overlap"):
        calibration_run(CalibrationLog("nine", _with_stream(office_log, "ground_truth",
                                                           np.arange(9))), 0.05)


def test_calibrate_odometry_stage_reports_the_fit(office_log, progress_log):
    """calibrate_odometry on the office sample's first 15 s: its metrics and robot fragment
    are fit_odometry's values on calibration_run's association; the progress counts logs."""

    from loctool.pipeline.calibration import (
        CalibrateConfig,
        CalibrationLog,
        calibrate_odometry,
        calibration_run,
    )

    first = np.arange(300)
    ds = _with_stream(_with_stream(office_log, "wheels", first), "ground_truth", first)
    cfg, robot = CalibrateConfig(window_m=0.5), RobotProfile()
    log = CalibrationLog("first", ds)
    res = calibrate_odometry([log], cfg, robot, total=1, progress=progress_log)
    ticks = [t[:3] for t in progress_log.ticks]            # (label, total, n)
    c = fit_odometry([calibration_run(log, cfg.max_diff_s)], robot, 0.5)
    m = res.metrics
    assert ticks == [("logs", 1, 1)] and m["logs"] == 1 and m["windows"] == c.windows
    assert (m["wheel_diameter_left_m"], m["wheel_diameter_right_m"], m["wheelbase_m"],
            m["k_r_m"], m["k_l_m"]) == pytest.approx(
        (c.wheel_diameter_left, c.wheel_diameter_right, c.wheelbase, c.k_r, c.k_l), rel=1e-9)
    assert m["std"] == pytest.approx({f"{k}_m": v for k, v in c.std.items()}, rel=1e-6)
    np.testing.assert_allclose(m["residual_rms"], c.residual_rms, rtol=1e-9)
    assert res.documents["calibration.yaml"][1] == {"robot": pytest.approx({
        "wheel_diameter_left": c.wheel_diameter_left,
        "wheel_diameter_right": c.wheel_diameter_right, "wheelbase": c.wheelbase,
        "k_r": c.k_r, "k_l": c.k_l}, rel=1e-9)}
    assert res.summary.startswith(f"D_L {c.wheel_diameter_left:.6f} m")
    assert res.documents["calibration.yaml"][0] == ("loctool calibrate odometry: apply with "
                                                    "--config calibration.yaml")


def test_noise_fit_with_few_windows_and_without_errors():
    """Three windows (a likelihood with little curvature, det H = 0.1) still give the
    inverse Hessian of log k; errors that are all zero leave the likelihood without a
    maximum (k → 0, H singular): the covariance of log k is then NaN, 2 × 2."""
    from loctool.pipeline.calibration import _noise_fit
    from tests.oracles import central

    A, B, E = _window_model(np.random.default_rng(1), n=3)
    k_r, k_l, cov = _noise_fit(A, B, E, RobotProfile())

    def grad(q):
        return central(lambda z: np.array([_nll_cholesky(z, A, B, E)]), q, eps=1e-4)[0]

    H = central(grad, np.log([k_r, k_l]), eps=1e-4)
    assert 0 < np.linalg.det(H) < 1
    np.testing.assert_allclose(cov, np.linalg.inv(0.5 * (H + H.T)), rtol=1e-2)
    _, _, none = _noise_fit(A, B, np.zeros_like(E), RobotProfile())
    assert none.shape == (2, 2) and np.all(np.isnan(none))


@pytest.mark.parametrize("source", ["pose", "twist"])
def test_calibrate_odometry_against_a_reference_trajectory(loctool, tmp_path, source):
    """--reference: the robot's odometry poses (or twists), computed with its nominal
    wheelbase while the true one is 2 % longer, against a reference whose base_link sits
    0.25 m ahead of the point the robot turns about (a SLAM run with the laser's mounting
    wrong by that much): the fit finds the true wheelbase, and the laser 0.25 m further
    back than the log's mounting (0.1 m) says; applied, it makes the odometry follow the
    reference's laser poses."""
    from loctool.formats import load_dataset
    from loctool.formats.trajectory import write_tum
    from loctool.pipeline.geometry import quat_to_yaw, yaw_to_quat
    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap", extra=("--set", "simulate.errors.E_b=1.02"))
    gt = load_dataset(log).require("ground_truth")
    truth = np.column_stack([np.asarray(gt["position"])[:, :2],
                             quat_to_yaw(np.asarray(gt["orientation"]))])
    ahead = truth[:, :2] + 0.25 * np.column_stack([np.cos(truth[:, 2]), np.sin(truth[:, 2])])
    ref = tmp_path / "reference.tum"
    write_tum(ref, np.asarray(gt.stamps), np.column_stack([ahead, np.zeros(len(ahead))]),
              yaw_to_quat(truth[:, 2]))
    out = tmp_path / "cal"
    r = loctool("calibrate", "odometry", log, "--reference", ref, "-o", out, "--set",
                "calibrate.window_m=0.5", "--set", f"calibrate.source={source}")
    assert r.code == 0, r
    m = json.loads((out / "metrics.json").read_text())
    # the twists' trapezoid integration adds its own error (about 1 %)
    assert m["wheelbase_m"] == pytest.approx(0.34 * 1.02, rel=0.01 if source == "pose" else 0.02)
    assert m["laser_x_m"] == pytest.approx(0.35, abs=0.02)
    assert abs(m["laser_y_m"]) < 0.02
    frag = yaml.safe_load((out / "calibration.yaml").read_text())["robot"]
    assert frag["odometry_wheelbase"] == 0.34 and frag["laser"]["x"] == m["laser_x_m"]
    assert loctool("config", "validate", out / "calibration.yaml").code == 0
    # one reference per log
    r = loctool("calibrate", "odometry", log, log, "--reference", ref, "-o", tmp_path / "x")
    assert r.code == 2 and "--reference is given 1 time(s) for 2 log(s)" in r.err


def test_reported_odometry_rescaled_to_the_profile(tmp_path):
    """odometry_wheel_diameter / odometry_wheelbase: a simulated robot whose wheels differ
    (D_R/D_L = 1.01) and whose wheelbase is 2 % longer than the firmware's 0.15 m / 0.34 m
    that computed its odometry poses; read with the true geometry and those keys, the
    dead-reckoned poses follow the ground truth far closer than the poses as they are;
    without the keys the reported motion is kept as it is."""
    from loctool.formats import load_dataset
    from loctool.pipeline.geometry import quat_to_yaw
    from loctool.pipeline.odometry import integrate, motion_increments, pose_increments
    from loctool.pipeline.simulate import TrueErrors, TrueRobot
    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap", extra=(
        "--set", "simulate.errors.E_d=1.01", "--set", "simulate.errors.E_b=1.02",
        "--set", "simulate.errors.k_r=1e-9", "--set", "simulate.errors.k_l=1e-9"))
    ds = load_dataset(log)
    true = TrueRobot.from_errors(RobotProfile(), TrueErrors(E_d=1.01, E_b=1.02))
    fixed = RobotProfile(wheel_diameter_left=true.d_left, wheel_diameter_right=true.d_right,
                         wheelbase=true.wheelbase, odometry_wheel_diameter=0.15,
                         odometry_wheelbase=0.34)
    gt = ds.require("ground_truth")
    g_xy = np.asarray(gt["position"])[:, :2]
    g_yaw = quat_to_yaw(np.asarray(gt["orientation"]))
    g_t = np.asarray(gt.stamps)

    def final_error(prof):
        inc = motion_increments(ds, prof, "pose")
        k0 = np.searchsorted(g_t, inc.stamps[0])
        p = integrate(inc, start=np.r_[g_xy[k0], g_yaw[k0]]).poses[-1]
        k1 = min(np.searchsorted(g_t, inc.stamps[-1]), len(g_t) - 1)
        return np.hypot(*(p[:2] - g_xy[k1]))

    plain, corrected = final_error(RobotProfile()), final_error(fixed)
    assert corrected < 0.2 * plain, (plain, corrected)
    # no odometry_* keys: the reported (Δs, Δθ) as they are, whatever the geometry
    t = np.arange(3, dtype=np.int64) * 10**8
    xy, yaw = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.0]]), np.array([0.0, 0.0, 0.2])
    for prof in (RobotProfile(), RobotProfile(wheelbase=0.5, wheel_diameter_left=0.1)):
        assert pose_increments(t, xy, yaw, prof).u == pytest.approx(
            np.array([[0.1, 0.0], [0.0, 0.2]]))


@pytest.mark.parametrize("sigma", [0.005, 0.03])
def test_calibrate_laser_recovers_the_simulated_range_noise(loctool, tmp_path, sigma):
    """calibrate laser on a simulated log with a known σ_ρ, at the ground truth: within 20 %
    against the world file (exact ray casting) and against a map_server map of it (5 cm
    cells, each cell's own offset taken out); calibration.yaml sets lines.sigma_range."""
    from loctool.formats.gridmap import write_grid_map
    from loctool.formats.worldio import read_world
    from loctool.pipeline.gridmap import world_grid
    from tests.logs_helpers import simulate

    log = simulate(tmp_path, "mcap", extra=("--set", f"simulate.laser.sigma={sigma}"))
    world = log.parents[1] / "world.yaml"
    grid = tmp_path / "grid" / "map.yaml"
    grid.parent.mkdir()
    write_grid_map(grid, world_grid(read_world(world), 0.05))
    for i, mp in enumerate((world, grid)):
        out = tmp_path / f"cal{i}"
        r = loctool("calibrate", "laser", log, "--map", mp, "-o", out)
        assert r.code == 0, r
        m = json.loads((out / "metrics.json").read_text())
        assert m["sigma_range_m"] == pytest.approx(sigma, rel=0.2), (mp, m)
        frag = yaml.safe_load((out / "calibration.yaml").read_text())
        assert frag == {"lines": {"sigma_range": m["sigma_range_m"]}}
    # a log without ground truth needs --reference
    nogt = tmp_path / "real.clf"
    from tests.logs_helpers import write_carmen
    write_carmen(nogt)
    r = loctool("calibrate", "laser", nogt, "--map", world, "-o", tmp_path / "x")
    assert r.code == 1 and "has no ground truth: give --reference" in r.err
