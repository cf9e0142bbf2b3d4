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


def test_killed_batch_resumes_only_unfinished_jobs(logs, tmp_path):
    m = _manifest(logs, _text(1.0))
    out = tmp_path / "b"
    cmd = [sys.executable, "-c", "from loctool.cli.main import main; main()", "-q", "batch",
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
