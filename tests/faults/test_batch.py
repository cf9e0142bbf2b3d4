"""`loctool batch` faults: job names used as paths, foreign or busy output folders, bad
thresholds, jobs whose folder is not their own, and signals during a parallel batch."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.faults import terminal_signals
from tests.logs_helpers import simulate

REPO = Path(__file__).resolve().parents[2]
LOCTOOL = str(Path(sys.executable).with_name("loctool"))


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """One tiny simulated log (a 5 m × 4 m room, a short L-shaped route)."""
    return simulate(tmp_path_factory.mktemp("batchlog"), "mcap")


@pytest.fixture(scope="module")
def done(log, tmp_path_factory) -> Path:
    """A completed batch folder of one job `odo` (odometry of the log): copy it to reuse."""
    base = tmp_path_factory.mktemp("done")
    m = _manifest(base, "jobs:\n" + _job("odo", log))
    from loctool.cli.main import run

    assert run(["-q", "batch", str(m), "-o", str(base / "b")]) == 0
    return base / "b"


def _copy(done: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(done, tmp_path / "b", symlinks=True))


def _manifest(folder: Path, text: str) -> Path:
    p = folder / "manifest.yaml"
    p.write_text(text)
    return p


def _one_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


def _job(name: str, log: Path, extra: str = "") -> str:
    # JSON strings are YAML double-quoted scalars: any name, escapes and all
    return f"  - {{name: {json.dumps(name)}, command: odometry, log: {json.dumps(str(log))}" \
           f"{extra}}}\n"


# -- 1. a job name is one safe path component -------------------------------------------

@pytest.mark.parametrize("name", [
    "../../../victim", "ABS", ".", "..", "", ".hidden", "a/b", "a\\b", "tab\there",
    "bell\x07", "x" * 201, "é" * 101, "odo.key"])
def test_unsafe_job_name_is_refused_before_any_job_runs(loctool, log, tmp_path, name):
    if name == "ABS":
        name = str(tmp_path / "abs_victim")
    out = tmp_path / "b" / "o"
    m = _manifest(tmp_path, "jobs:\n" + _job("odo", log) + _job(name, log))
    r = loctool("batch", m, "-o", out)
    assert r.code == 2, r
    line = _one_line(r.err)
    assert "jobs[1].name" in line and str(m) in line
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["manifest.yaml"]


def test_placeholder_expanding_to_an_unsafe_name_is_refused(loctool, tmp_path):
    m = _manifest(tmp_path, "jobs:\n  - {name: '{log}', command: odometry, log: .x.mcap}\n")
    r = loctool("batch", m, "-o", tmp_path / "o")
    assert r.code == 2
    line = _one_line(r.err)
    assert "jobs[0].name" in line and "'.x'" in line
    assert not (tmp_path / "o").exists()


# -- 2. the output folder ------------------------------------------------------------------

def test_batch_refuses_a_non_empty_folder_it_did_not_write(loctool, log, tmp_path):
    out = tmp_path / "thesis"
    (out / "jobs" / ".draft.tmp-x").mkdir(parents=True)
    (out / "notes.txt").write_text("mine\n")
    r = loctool("batch", _manifest(tmp_path, "jobs:\n" + _job("odo", log)), "-o", out)
    assert r.code == 2
    line = _one_line(r.err)
    assert str(out) in line and "batch" in line
    assert sorted(p.name for p in out.iterdir()) == ["jobs", "notes.txt"]
    assert [p.name for p in (out / "jobs").iterdir()] == [".draft.tmp-x"]
    assert (out / "notes.txt").read_text() == "mine\n"


def test_a_batch_folder_of_an_earlier_version_is_resumed(loctool, log, done, tmp_path):
    out = _copy(done, tmp_path)
    (out / "batch.yaml").unlink()             # earlier versions wrote no marker
    r = loctool("batch", _manifest(tmp_path, "jobs:\n" + _job("odo", log)), "-o", out)
    assert r.code == 0, r
    s = json.loads((out / "summary.json").read_text())
    assert [row["status"] for row in s["jobs"]] == ["resumed"]
    assert (out / "batch.yaml").is_file()


# -- 3. thresholds are checked when the manifest is loaded ---------------------------------

@pytest.mark.parametrize("th, needle", [
    ("{ate_aligned_rmse_m: {max: .nan}}", "thresholds.ate_aligned_rmse_m.max must be a finite"),
    ("{ate_aligned_rmse_m: {max: .inf}}", "thresholds.ate_aligned_rmse_m.max must be a finite"),
    ("{ate_aligned_rmse_m: {max: small}}", "thresholds.ate_aligned_rmse_m.max must be a num"),
    ("{ate_aligned_rmse_m: {max: true}}", "thresholds.ate_aligned_rmse_m.max must be a num"),
    ("{ate_aligned_rmse_m: {maximum: 1}}", "thresholds.ate_aligned_rmse_m: unknown key"),
    ("{ate_aligned_rmse_m: {min: 2, max: 1}}", "thresholds.ate_aligned_rmse_m: min 2 > max 1"),
    ("{ate_aligned_rmse_m: {}}", "thresholds.ate_aligned_rmse_m: give {min: X}"),
    ("{ate_rmse_m: {max: 1}}", "thresholds.ate_rmse_m: job 'odo' runs odometry, which never "
                               "reports ate_rmse_m; scope it"),
    ("{odometry: {drift_pct: {max: 1}}}", "thresholds.odometry.drift_pct: odometry never "
                                           "reports drift_pct (did you mean drift_percent"),
    ("[ate_rmse_m]", "thresholds must be a mapping"),
])
def test_bad_threshold_is_a_manifest_error(loctool, log, tmp_path, th, needle):
    m = _manifest(tmp_path, "jobs:\n" + _job("odo", log) + f"thresholds: {th}\n")
    r = loctool("batch", m, "-o", tmp_path / "o")
    assert r.code == 2, r
    line = _one_line(r.err)
    assert needle in line and str(m) in line
    assert not (tmp_path / "o").exists()


def test_a_job_may_scope_its_thresholds_only_to_its_own_command(loctool, log, tmp_path):
    m = _manifest(tmp_path, "jobs:\n" + _job(
        "odo", log, ", thresholds: {localize: {ate_rmse_m: {max: 1}}}"))
    r = loctool("batch", m, "-o", tmp_path / "o")
    assert r.code == 2
    assert "jobs[0].thresholds.localize: this job runs odometry" in _one_line(r.err)


def test_a_command_batch_cannot_run_is_a_manifest_error(loctool, log, tmp_path):
    m = _manifest(tmp_path, f"jobs:\n  - {{name: c, command: calibrate, log: {log}}}\n")
    r = loctool("batch", m, "-o", tmp_path / "o")
    assert r.code == 2
    assert "jobs[0].command" in _one_line(r.err)


# -- 5. a passed row is the job's own run folder -------------------------------------------

def test_a_job_that_writes_no_folder_of_its_own_fails(loctool, log, done, tmp_path):
    out = _copy(done, tmp_path)
    # the job now exits 0 without writing anything: the old folder is not its result
    m = _manifest(tmp_path, "jobs:\n" + _job("odo", log, ", args: [--help]"))
    r = loctool("batch", m, "-o", out)
    assert r.code == 1, r
    assert "odo" in _one_line(r.err) and not r.out.strip().startswith("Usage")
    row = json.loads((out / "summary.json").read_text())["jobs"][0]
    assert row["status"] == "failed" and "run folder" in row["error"]
    assert "❌ failed" in (out / "summary.md").read_text()
    assert not (out / "jobs" / "odo.key").exists()


def test_a_damaged_metrics_json_is_rerun_not_a_crash(loctool, log, done, tmp_path):
    out = _copy(done, tmp_path)
    (out / "jobs" / "odo" / "metrics.json").write_text('{"ate_aligned_rm')
    m = _manifest(tmp_path, "jobs:\n" + _job("odo", log) + "thresholds: "
                  "{ate_aligned_rmse_m: {max: 1}}\n")
    r = loctool("batch", m, "-o", out)
    assert r.code == 0, r
    row = json.loads((out / "summary.json").read_text())["jobs"][0]
    assert row["status"] == "passed"
    json.loads((out / "jobs" / "odo" / "metrics.json").read_text())

# -- 2. one batch at a time; only dead runs' leftovers are cleared -------------------------

def test_a_second_batch_into_a_busy_folder_exits_2(loctool, log, tmp_path):
    out = tmp_path / "b"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\nfrom pathlib import Path\n"
        "from loctool.formats.runfolder import output_lock\n"
        "with output_lock(Path(sys.argv[1])):\n    print('held', flush=True)\n"
        "    time.sleep(60)\n"), str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = loctool("batch", _manifest(tmp_path, "jobs:\n" + _job("odo", log)), "-o", out)
    finally:
        holder.kill()
        holder.wait()
    assert r.code == 2
    assert f"another loctool run is writing {out}" in _one_line(r.err)
    assert not out.exists()


def test_only_temporary_folders_of_dead_runs_on_this_host_are_removed(loctool, log, done,
                                                                      tmp_path):
    from loctool.formats.scratch import HOST

    out = _copy(done, tmp_path)
    m = _manifest(tmp_path, "jobs:\n" + _job("odo", log))
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                              capture_output=True, text=True).stdout)
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        names = {"dead": f".a.tmp-{HOST}-{dead}-x1", "alive": f".b.tmp-{HOST}-{alive.pid}-x2",
                 "elsewhere": f".c.tmp-otherhost-{dead}-x3"}
        for n in names.values():
            (out / "jobs" / n).mkdir()
        r = loctool("batch", m, "-o", out)
        assert r.code == 0, r
        left = {p.name for p in (out / "jobs").iterdir()}
        assert names["dead"] not in left
        assert names["alive"] in left and names["elsewhere"] in left   # another batch's
    finally:
        alive.kill()
        alive.wait()


# -- 4. signals: one line, the workers stopped, nothing half-written, completed jobs kept -

def _wait_for(cond, timeout: float = 60.0) -> None:
    t0 = time.time()
    while not cond():
        assert time.time() - t0 < timeout, "timed out"
        time.sleep(0.05)


def _session(sid: int) -> list[str]:
    """The live (not zombie) processes of session SID."""
    ps = subprocess.run(["ps", "-o", "stat=,cmd=", "-s", str(sid)], capture_output=True,
                        text=True).stdout
    return [x for x in ps.splitlines() if not x.startswith("Z")]


def _workers(pid: int) -> list[str]:
    """The command lines of PID's multiprocessing workers, read from /proc (ps cuts its
    columns to the terminal's width, and a long venv path pushes "spawn_main" past it)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rpartition(")")[2].split()[1])
            cmd = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue                       # the process ended while it was read
        if ppid == pid and "spawn_main" in cmd:
            found.append(cmd)
    return found


@pytest.mark.parametrize("sig, code, jobs, group, moment", [
    # Ctrl-C: the terminal signals the whole group, workers included
    (signal.SIGINT, 130, "2", True, "running"),
    # the terminal closed while the workers were still importing
    (signal.SIGHUP, 129, "2", True, "starting"),
    # a CI runner stopping the batch process (jobs in-process)
    (signal.SIGTERM, 143, "1", False, "running"),
])
def test_interrupted_batch_stops_cleanly_and_keeps_completed_jobs(log, tmp_path, sig, code,
                                                                  jobs, group, moment):
    m = _manifest(tmp_path, "jobs:\n" + "".join(_job(f"odo{k}", log) for k in range(8)))
    out = tmp_path / "b"
    p = subprocess.Popen([LOCTOOL, "batch", str(m), "-o", str(out), "--jobs", jobs],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True, preexec_fn=terminal_signals)
    folder = out / "jobs"
    if moment == "starting":
        _wait_for(lambda: len(_workers(p.pid)) == int(jobs))
    elif jobs == "1":                 # a job complete, the next one running
        _wait_for(lambda: folder.is_dir() and any(folder.glob("*.key"))
                  and any(".tmp-" in d.name for d in folder.iterdir()))
    else:                              # jobs running in the workers
        _wait_for(lambda: folder.is_dir() and any(".tmp-" in d.name for d in folder.iterdir()))
    if group:
        os.killpg(p.pid, sig)
    else:
        p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == code, err
    assert f"interrupted by {signal.Signals(sig).name}" in _one_line(err)
    assert not [d.name for d in folder.iterdir() if d.name.startswith(".")]
    assert not list(out.parent.glob(".*.lock"))
    # every job folder is a completed job's, with its key (a rerun resumes them); the
    # pending jobs were cancelled, not run while the batch was stopping
    keys = {k.stem for k in folder.glob("*.key")}
    assert {d.name for d in folder.iterdir() if d.is_dir()} == keys
    assert len(keys) < 8 and (jobs == "2" or keys)
    assert not (out / "summary.json").exists()
    # no worker outlived the batch (multiprocessing's resource tracker exits a moment
    # after the batch does)
    _wait_for(lambda: not _session(p.pid), 10)
