"""`loctool batch`: many logs × commands in parallel, thresholds, reports CI reads, resuming
after a kill, and the Dask executor on a local cluster."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """20 simulated logs: two square-path runs of 10 laps' worth of logs each."""
    from loctool.cli.main import run

    base = tmp_path_factory.mktemp("batch")
    for seed in (1, 2):
        assert run(["-q", "simulate", "square-path", "-o", str(base / f"sim{seed}"),
                    "--seed", str(seed)]) == 0
    paths = sorted(base.glob("sim*/run_*/log.mcap"))
    assert len(paths) == 20
    return base


def _manifest(base: Path, text: str) -> Path:
    p = base / "manifest.yaml"
    p.write_text(text)
    return p


MANIFEST = """
jobs:
  - name: "odo_{path}"
    command: odometry
    logs: ["sim*/run_*/log.mcap"]
  - name: "imu_{path}"
    command: odometry
    logs: ["sim*/run_*/log.mcap"]
    args: [--fuse, imu]
thresholds:
  ate_aligned_rmse_m: {max: MAX}
"""


def _text(max_ate: float) -> str:
    return MANIFEST.replace("MAX", str(max_ate))


@pytest.mark.slow
def test_twenty_logs_two_methods(loctool, logs, tmp_path):
    m = _manifest(logs, _text(1.0))
    out = tmp_path / "b"
    r = loctool("batch", m, "-o", out, "--jobs", "2")
    assert r.code == 0, r
    s = json.loads((out / "summary.json").read_text())
    assert s["total"] == 40 and s["passed"] == 40 and not s["failed"]
    names = {row["name"] for row in s["jobs"]}
    assert len(names) == 40
    # each row's figure is its own run folder's
    for row in s["jobs"]:
        own = json.loads((Path(row["folder"]) / "metrics.json").read_text())
        assert row["metrics"]["ate_aligned_rmse_m"] == own["ate_aligned_rmse_m"]
        assert own["mode"] == ("3d" if row["name"].startswith("imu") else "2d")   # --fuse imu
    suite = ET.parse(out / "junit.xml").getroot()
    assert suite.get("tests") == "40" and suite.get("failures") == "0"
    assert "40 of 40 jobs passed" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_threshold_miss_exits_1_and_shows_in_junit(loctool, logs, tmp_path):
    m = _manifest(logs, _text(0.04))
    out = tmp_path / "b"
    r = loctool("batch", m, "-o", out, "--jobs", "2")
    assert r.code == 1
    s = json.loads((out / "summary.json").read_text())
    missed = [row for row in s["jobs"] if row["status"] == "missed"]
    assert missed and all(row["metrics"]["ate_aligned_rmse_m"] > 0.04 for row in missed)
    ok = [row for row in s["jobs"] if row["status"] == "passed"]
    assert all(row["metrics"]["ate_aligned_rmse_m"] <= 0.04 for row in ok)
    suite = ET.parse(out / "junit.xml").getroot()
    assert int(suite.get("failures")) == len(missed)
    failed = {c.get("name"): c.find("failure") for c in suite.iter("testcase")}
    for row in missed:
        f = failed[row["name"]]
        assert f is not None and "ate_aligned_rmse_m" in f.get("message")
    assert "❌ threshold" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_killed_batch_resumes_only_unfinished_jobs(logs, tmp_path):
    m = _manifest(logs, _text(1.0))
    out = tmp_path / "b"
    cmd = [sys.executable, "-c", "from loctool.cli.entry import main; main()", "-q", "batch",
           str(m), "-o", str(out)]
    p = subprocess.Popen(cmd, start_new_session=True)
    t0 = time.time()
    while len(list((out / "jobs").glob("*.key"))) < 6 and time.time() - t0 < 300:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    finished = {k.stem for k in (out / "jobs").glob("*.key")}
    assert 6 <= len(finished) < 40
    r = subprocess.run(cmd[:-2] + ["-o", str(out), "--jobs", "2"], capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    s = json.loads((out / "summary.json").read_text())
    resumed = {row["name"] for row in s["jobs"] if row["status"] == "resumed"}
    ran = {row["name"] for row in s["jobs"] if row["status"] == "passed"}
    assert resumed == finished and len(ran) == 40 - len(finished)
    # the killed job's temporary folder is gone, and no job folder is half-written
    assert not [d for d in (out / "jobs").iterdir() if d.name.startswith(".")]
    assert all((out / "jobs" / n / "metrics.json").is_file() for n in resumed | ran)


def test_a_failing_job_does_not_stop_the_others(loctool, logs, tmp_path):
    m = _manifest(logs, """
jobs:
  - {name: good, command: odometry, log: sim1/run_000/log.mcap}
  - {name: missing, command: odometry, log: sim1/nope.mcap}
""")
    r = loctool("batch", m, "-o", tmp_path / "b", "--jobs", "2")
    assert r.code == 1
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    st = {row["name"]: row for row in s["jobs"]}
    assert st["good"]["status"] == "passed" and st["missing"]["status"] == "failed"
    assert "nope.mcap" in st["missing"]["error"]
    suite = ET.parse(tmp_path / "b" / "junit.xml").getroot()
    assert suite.get("errors") == "1"


@pytest.mark.parametrize("text, needle", [
    ("jobs: []\n", "non-empty list"),
    ("jobs:\n  - {name: a, command: odometry}\n", "exactly one of"),
    ("jobs:\n  - {name: a, command: odometry, logs: ['none*.mcap']}\n", "matches no file"),
    ("jobs:\n  - {name: a, command: odometry, log: x, colour: red}\n", "unknown keys"),
    ("jobs:\n  - {name: a, command: odometry, logs: ['sim1/run_*/log.mcap']}\n", "unique"),
    ("jobs:\n  - {name: a, command: odometry, log: x}\nthresholds: {ate: 3}\n", "min: X"),
])
def test_bad_manifests(loctool, logs, tmp_path, text, needle):
    r = loctool("batch", _manifest(logs, text), "-o", tmp_path / "b")
    assert r.code == 2 and needle in r.err


@pytest.mark.slow
def test_dask_executor_on_a_local_cluster(loctool, logs, tmp_path):
    from dask.distributed import LocalCluster

    m = _manifest(logs, _text(1.0).replace('"sim*/run_*/log.mcap"', '"sim1/run_00[0-2]/log.mcap"'))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=None) as cluster:
        r = loctool("batch", m, "-o", tmp_path / "b", "--executor", "dask", "--scheduler",
                    cluster.scheduler_address)
    assert r.code == 0, r
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert s["total"] == 6 and s["passed"] == 6
    # the same figures as the local executor
    r = loctool("batch", m, "-o", tmp_path / "c", "--jobs", "2")
    assert r.code == 0, r
    c = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert [x["metrics"] for x in s["jobs"]] == [x["metrics"] for x in c["jobs"]]


# -- thresholds: scoped to a command, the catalogue of what each command reports ----------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    """One tiny simulated log (logs_helpers' 5 m × 4 m room)."""
    from tests.logs_helpers import simulate

    return simulate(tmp_path_factory.mktemp("tiny"), "mcap")


def test_thresholds_scoped_to_a_command(loctool, tiny, tmp_path):
    m = _manifest(tmp_path, f"""
jobs:
  - {{name: odo, command: odometry, log: {tiny}}}
  - name: lines
    command: lines
    log: {tiny}
    thresholds: {{lines: {{lines_per_scan: {{min: 0.5}}}}}}
thresholds:
  wall_time_s: {{max: 600}}
  odometry: {{drift_percent: {{max: 100}}}}
  lines: {{lines: {{min: 1}}}}
""")
    out = tmp_path / "b"
    r = loctool("batch", m, "-o", out)
    assert r.code == 0, r
    assert "2 of 2 jobs passed" in r.out        # the in-process jobs' -q is not the batch's
    rows = {row["name"]: row for row in json.loads((out / "summary.json").read_text())["jobs"]}
    assert set(rows["odo"]["metrics"]) == {"wall_time_s", "drift_percent"}
    assert set(rows["lines"]["metrics"]) == {"wall_time_s", "lines", "lines_per_scan"}
    assert rows["lines"]["metrics"]["lines"] >= 1
    head = (out / "summary.md").read_text().splitlines()[2]
    assert all(n in head for n in ("drift_percent", "lines_per_scan", "wall_time_s"))


def test_every_metric_the_cheap_stages_write_is_in_the_catalogue(loctool, tiny, tmp_path):
    from loctool.formats.graphio import write_graph
    from loctool.pipeline.posegraph import PoseGraph
    from loctool.pipeline.thresholds import METRICS

    poses = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 1.57], [0, 1, 3.14]], float)
    z = np.array([[1, 0, 0], [0, 1, 1.57], [1, 0, 1.57], [1, 0, 1.57]], float)
    write_graph(tmp_path / "g.g2o", PoseGraph(2, np.arange(4), poses=poses,
                                             i=np.array([0, 1, 2, 3]), j=np.array([1, 2, 3, 0]),
                                             z=z, info=np.tile(np.eye(3) * 100, (4, 1, 1))))
    t = tmp_path
    runs = {
        "odometry": ["odometry", tiny, "-o", t / "odo"],
        "lines": ["lines", tiny, "-o", t / "lines"],
        "build-map": ["build-map", tiny, "--type", "lines", "-o", t / "bm"],
        "localize": ["localize", tiny, "--method", "ekf", "--map", t / "bm" / "map_lines.yaml",
                     "-o", t / "loc"],
        "evaluate": ["evaluate", t / "loc" / "trajectory.tum", "--ref", tiny, "--ref-topic",
                     "/ground_truth", "-o", t / "ev"],
        "optimize": ["optimize", t / "g.g2o", "-o", t / "opt"],
        "ingest": ["ingest", tiny, "-o", t / "ds"],
    }
    written = {"simulate": tiny.parents[1] / "metrics.json"}
    for command, argv in runs.items():
        r = loctool("-q", *argv)
        assert r.code == 0, (command, r)
        written[command] = Path(argv[-1]) / "metrics.json"
    for command, path in written.items():
        keys = set(json.loads(path.read_text()))
        assert keys <= METRICS[command], f"{command} writes {sorted(keys - METRICS[command])}"


def test_dotted_names_and_what_a_rule_cannot_judge():
    from loctool.pipeline.errors import ConfigError
    from loctool.pipeline.thresholds import Rule, judge, lookup, parse_rule

    m = {"ape_translation_m": {"rmse": 0.2}, "error_share_over_0.5m": 0.1, "nees_mean": None}
    assert lookup(m, "ape_translation_m.rmse") == (True, 0.2)
    assert lookup(m, "error_share_over_0.5m") == (True, 0.1)     # a key with a dot in it
    assert lookup(m, "ape_translation_m.max") == (False, None)
    rules = {"ape_translation_m.rmse": Rule(max=0.1), "nees_mean": Rule(max=3),
             "ape_translation_m": Rule(max=1), "error_share_over_0.5m": Rule(max=0.5)}
    row = judge({"name": "a", "log": "l", "command": "evaluate"}, 0, "", 1.0, "f", m, rules,
                resumed=False)
    assert row["status"] == "missed"
    assert row["misses"] == ["ape_translation_m.rmse 0.2 > max 0.1",
                             "nees_mean is null in metrics.json (not available in this run)",
                             "ape_translation_m is a group in metrics.json, not a number; "
                             "gate one of its keys: ape_translation_m.rmse"]
    assert parse_rule({"max": "1e-3"}, "t.x") == Rule(max=0.001)   # YAML 1.1's 1e-3 string
    with pytest.raises(ConfigError, match=r"t\.x\.min must be a finite number"):
        parse_rule({"min": float("nan")}, "t.x")
    with pytest.raises(ConfigError, match=r"t\.x: min 2 > max 1"):
        parse_rule({"min": 2, "max": 1}, "t.x")


def test_reports_never_vouch_for_a_folder_that_is_not_the_jobs_own(tmp_path):
    from loctool.formats.reports import write_reports

    out = tmp_path / "out"
    (out / "jobs").mkdir(parents=True)

    def row(name: str, folder: Path) -> dict:
        return {"name": name, "log": "l", "command": "odometry", "status": "passed",
                "exit_code": 0, "error": None, "seconds": 1.0, "metrics": {}, "misses": [],
                "folder": str(folder)}

    rows = write_reports(out, [row("a", tmp_path / "elsewhere" / "a"),
                               row("b", out / "jobs" / "a"), row("c", out / "jobs" / "c")], [])
    assert [r["status"] for r in rows] == ["failed", "failed", "passed"]
    assert json.loads((out / "summary.json").read_text())["failed"] == ["a", "b"]
    assert ET.parse(out / "junit.xml").getroot().get("errors") == "2"
    assert "**1 of 3 jobs passed**" in (out / "summary.md").read_text()


def test_paths_in_args_are_relative_to_the_manifest(loctool, tmp_path):
    """`--ref ref.tum` in a job's args names the file beside the manifest, whatever the
    current folder is (the README's rule for every path in a manifest)."""
    from loctool.formats.trajectory import write_tum

    d = tmp_path / "m"
    d.mkdir()
    st = np.arange(20, dtype=np.int64) * 100_000_000
    pos = np.column_stack([np.linspace(0, 2, 20), np.zeros(20), np.zeros(20)])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (20, 1))
    write_tum(d / "est.tum", st, pos + [0.01, 0, 0], quat)
    write_tum(d / "ref.tum", st, pos, quat)
    m = d / "manifest.yaml"
    m.write_text("jobs:\n  - {name: ev, command: evaluate, log: est.tum, args: [--ref, ref.tum]}\n")
    r = loctool("batch", m, "-o", tmp_path / "b")
    assert r.code == 0, r
    metrics = json.loads((tmp_path / "b" / "jobs" / "ev" / "metrics.json").read_text())
    assert metrics["ate_rmse_m"] == pytest.approx(0.01, abs=1e-6)
