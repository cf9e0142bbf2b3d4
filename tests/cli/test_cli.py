"""CLI conventions every stage follows: exit codes, errors, run folders, determinism."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
# a tiny, fast simulation: a 1 m square with a coarse laser
FAST = ["--set", "simulate.laser.beams=16", "--set", "simulate.runs=1",
        "--set", "simulate.imu.rate_hz=10", "--set", "simulate.odometry_rate_hz=10"]


def tiny_scenario(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(yaml.safe_dump({
        "world": {"segments": [[-2, -2, 3, -2], [3, -2, 3, 3], [3, 3, -2, 3], [-2, 3, -2, -2]]},
        "runs": [{"start": [0, 0, 0], "waypoints": [[1, 0], [1, 1]]}],
    }))
    return p


def test_version_and_help(loctool):
    r = loctool("--version")
    assert r.code == 0 and "0.1.0" in r.out
    r = loctool("--help")
    assert r.code == 0
    for cmd in ("config", "simulate"):
        assert cmd in r.out


def test_validate_misspelt_nested_key_exits_2(loctool, tmp_path):
    f = tmp_path / "my.yaml"
    f.write_text("simulate:\n  laser:\n    treshold: 1\n    sigmma: 2\n")
    r = loctool("config", "validate", f)
    assert r.code == 2
    lines = r.err.strip().splitlines()
    assert len(lines) == 1, r.err
    assert "unknown key `simulate.laser.treshold`" in lines[0] and "my.yaml" in lines[0]
    assert "Traceback" not in r.err


def test_validate_suggests_closest_key(loctool, tmp_path):
    f = tmp_path / "my.yaml"
    f.write_text("simulate:\n  laser:\n    sigmma: 2\n")
    r = loctool("config", "validate", f, "--stage", "simulate")
    assert r.code == 2 and "did you mean `sigma`?" in r.err


def test_validate_ok_and_show(loctool, tmp_path):
    f = tmp_path / "ok.yaml"
    f.write_text("robot:\n  wheelbase: 0.4\n")
    r = loctool("config", "validate", f)
    assert r.code == 0 and "valid" in r.out
    r = loctool("config", "show", "simulate")
    assert r.code == 0 and "sigma" in r.out and "[m]" in r.out
    r = loctool("config", "show", "simulat")
    assert r.code == 2 and "did you mean `simulate`" in r.err


def test_usage_error_exit_2(loctool):
    assert loctool("simulate").code == 2          # missing SCENARIO and -o
    assert loctool("no-such-command").code == 2


def test_config_error_exit_2_no_output(loctool, tmp_path):
    out = tmp_path / "out"
    r = loctool("simulate", "office", "-o", out, "--set", "simulate.laser.beams=-3")
    assert r.code == 2 and "simulate.laser.beams" in r.err
    assert not out.exists()


def test_force_and_refuse_non_empty(loctool, tmp_path):
    sc = tiny_scenario(tmp_path)
    out = tmp_path / "out"
    assert loctool("simulate", sc, "-o", out, *FAST).code == 0  # --force replaces only these
    (out / "keep.txt").write_text("x")
    r = loctool("simulate", sc, "-o", out, *FAST)
    assert r.code == 2 and "--force" in r.err and "not empty" in r.err
    assert (out / "keep.txt").exists()
    r = loctool("simulate", sc, "-o", out, "--force", *FAST)
    assert r.code == 0, r
    assert not (out / "keep.txt").exists() and (out / "run.yaml").exists()


def _no_leftovers(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if p.name.startswith(".")]


def test_interrupted_run_leaves_nothing(loctool, tmp_path, monkeypatch):
    import loctool.cli.simulate_cmd as sim

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(sim, "simulate_run", boom)
    out = tmp_path / "out"
    r = loctool("simulate", tiny_scenario(tmp_path), "-o", out, *FAST)
    assert r.code == 130 and "interrupted" in r.err
    assert not out.exists()
    assert _no_leftovers(tmp_path) == []


def test_failed_run_keeps_previous_output(loctool, tmp_path, monkeypatch):
    """--force replaces the old folder only once the new run has succeeded."""
    import loctool.cli.simulate_cmd as sim
    from loctool.pipeline.errors import DataError

    sc = tiny_scenario(tmp_path)
    out = tmp_path / "out"
    assert loctool("simulate", sc, "-o", out, *FAST).code == 0
    before = (out / "run.yaml").read_text()

    def fail(*a, **k):
        raise DataError("route blocked")

    monkeypatch.setattr(sim, "simulate_run", fail)
    r = loctool("simulate", sc, "-o", out, "--force", *FAST)
    assert r.code == 1 and r.err.strip() == "loctool: error: route blocked"
    assert (out / "run.yaml").read_text() == before
    assert _no_leftovers(tmp_path) == []


def test_debug_shows_traceback(loctool, tmp_path):
    r = loctool("--debug", "config", "validate", tmp_path / "missing.yaml")
    assert r.code == 2 and "Traceback" in r.err


def test_run_yaml_contents(loctool, tmp_path):
    sc = tiny_scenario(tmp_path)
    out = tmp_path / "out"
    r = loctool("simulate", sc, "-o", out, "--seed", "7", *FAST)
    assert r.code == 0, r
    run = yaml.safe_load((out / "run.yaml").read_text())
    assert run["loctool_version"] == "0.1.0"
    assert run["seed"] == 7
    assert run["stage"] == "simulate"
    assert "--seed" in run["command_line"]
    assert run["config"]["simulate"]["laser"]["beams"] == 16
    assert run["config"]["robot"]["wheelbase"] == 0.34
    (inp,) = run["inputs"]
    assert inp["path"] == str(sc.resolve())
    assert inp["sha256"] == hashlib.sha256(sc.read_bytes()).hexdigest()
    assert inp["size_bytes"] == sc.stat().st_size
    for key in ("start_time", "wall_time_s", "python_version", "numpy_version"):
        assert run[key]
    assert (out / "run.log").read_text().strip()
    metrics = yaml.safe_load((out / "metrics.json").read_text())
    assert metrics["schema_version"] == 1 and metrics["wall_time_s"] >= 0


def _digest(folder: Path) -> dict[str, str]:
    skip = {"run.yaml", "run.log", "metrics.json"}
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name not in skip}


@pytest.mark.parametrize("fmt", ["mcap", "ros1"])
def test_same_seed_same_artefacts(loctool, tmp_path, fmt):
    sc = tiny_scenario(tmp_path)
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, 3), (b, 3), (c, 4)):
        assert loctool("simulate", sc, "-o", out, "--seed", seed, "--format", fmt, *FAST).code == 0
    assert _digest(a) == _digest(b)
    assert _digest(a) != _digest(c)


def test_console_script_runs():
    exe = Path(sys.executable).with_name("loctool")
    r = subprocess.run([str(exe), "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and "loctool" in r.stdout


def test_wheel_layout(tmp_path):
    """`pip install .` gets loctool.cli/pipeline/formats/configs and nothing generic."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                        "-q", "-w", str(tmp_path), str(REPO)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (whl,) = tmp_path.glob("loctool-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops <= {"loctool", f"{whl.name.split('-')[0]}-{whl.name.split('-')[1]}.dist-info"}
    assert "loctool/configs/robot.yaml" in names
    assert "loctool/cli/main.py" in names and "loctool/formats/config.py" in names
    assert not any(n.startswith("loctool/__init__") for n in names)  # implicit namespace


@pytest.mark.parametrize("name", ["square-path", "office", "kidnap", "lidar3d"])
def test_builtin_scenarios_run(name):
    """Every built-in scenario drives its routes to the end (no wall blocks a route)."""
    import numpy as np

    from loctool.pipeline.robot import RobotProfile
    from loctool.pipeline.simulate import LaserSim, Lidar3dSim, SimulateConfig, simulate_run
    from loctool.pipeline.worlds import BUILTIN_SCENARIOS

    sc = BUILTIN_SCENARIOS[name]()
    cfg = SimulateConfig(laser=LaserSim(beams=4), physics_rate_hz=50.0,
                         lidar3d=Lidar3dSim(azimuth_steps=16, rings=2, rate_hz=1.0))
    for i, plan in enumerate(sc.runs[:2]):
        run = simulate_run(sc.world, plan, cfg, RobotProfile(), np.random.default_rng(i))
        goal = np.array(plan.waypoints[-1])
        if plan.controller == "odometry":  # steered on its belief: odometry reaches the goal
            c, s = np.cos(plan.start[2]), np.sin(plan.start[2])
            d = goal - plan.start[:2]
            assert np.hypot(*(run.odom_pose[-1, :2] - [c * d[0] + s * d[1],
                                                       -s * d[0] + c * d[1]])) < 0.01
        else:
            assert np.hypot(*(run.true_pose[-1, :2] - goal)) < 0.05, (name, i)
        if plan.kidnap is not None:
            assert run.kidnap_index is not None
            assert np.allclose(run.true_pose[run.kidnap_index], plan.kidnap.to)


def test_simulate_ticks_its_runs_physics_and_lidar():
    """simulate_plan reports the physics loop (a tick per simulated second) and, in a 3D
    world, the LiDAR sweeps through the progress convention."""
    import contextlib

    import numpy as np

    from loctool.pipeline.robot import RobotProfile
    from loctool.pipeline.simulate import Lidar3dSim, SimulateConfig, scenario_plans, simulate_plan
    from loctool.pipeline.worlds import BUILTIN_SCENARIOS

    ticks: dict[str, int] = {}

    @contextlib.contextmanager
    def record(label, total=None):
        def tick(n=1, **counters):
            ticks[label] = ticks.get(label, 0) + n
        yield tick

    sc = BUILTIN_SCENARIOS["lidar3d"]()
    plan = scenario_plans(sc, 1)[0]
    cfg = SimulateConfig(physics_rate_hz=50.0,
                         lidar3d=Lidar3dSim(azimuth_steps=16, rings=2, rate_hz=1.0))
    run = simulate_plan(sc, 0, plan, cfg, RobotProfile(), 0, "mcap", "log.mcap", record)
    assert ticks["driving"] == int(run.truth["duration_s"])
    assert ticks["LiDAR sweeps"] >= int(run.truth["duration_s"]) - 1
    assert run.truth["seed"] == [0, 0] and run.truth["log"] == "log.mcap"
    stamps = [r[0] for r in run.records]
    assert stamps == sorted(stamps) and any(r[1] == "/points" for r in run.records)
    assert np.isfinite(run.truth["distance_m"])
