"""Run folder faults: --force on foreign folders or inputs, -o in odd places, two runs into
one -o, signals at every moment, SIGKILL leftovers, full and read-only disks, multi-line
errors and warnings."""

from __future__ import annotations

import errno
import os
import resource
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from loctool.formats.runfolder import clear_stale, is_run_folder, output_lock
from loctool.pipeline.errors import UsageError
from tests.faults import terminal_signals
from tests.logs_helpers import simulate

LOCTOOL = str(Path(sys.executable).with_name("loctool"))
FAST = ["--set", "simulate.laser.beams=16", "--set", "simulate.runs=1",
        "--set", "simulate.imu.rate_hz=10", "--set", "simulate.odometry_rate_hz=10"]
HOST = socket.gethostname()


def _one_line(err: str) -> str:
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    return lines[0]


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def _tiny(folder: Path) -> Path:
    p = folder / "tiny.yaml"
    p.write_text(yaml.safe_dump({
        "world": {"segments": [[-2, -2, 3, -2], [3, -2, 3, 3], [3, 3, -2, 3], [-2, 3, -2, -2]]},
        "runs": [{"start": [0, 0, 0], "waypoints": [[1, 0], [1, 1]]}]}))
    return p


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    """A tiny simulated MCAP log."""
    return simulate(tmp_path_factory.mktemp("rflog"), "mcap")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A finished loctool run folder (simulate): the model of what --force may replace."""
    d = tmp_path_factory.mktemp("rfrun")
    out = d / "sim"
    from loctool.cli.main import run

    assert run(["-q", "simulate", str(_tiny(d)), "-o", str(out), *FAST]) == 0
    return out


@pytest.fixture
def graph(tmp_path) -> Path:
    g = tmp_path / "g.g2o"
    g.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1.1 0 0\n"
                 "EDGE_SE2 0 1 1 0 0 100 0 0 100 0 100\n")
    return g


# -- 1. --force replaces only what loctool wrote, never an input ----------------------------

def test_force_refuses_a_folder_loctool_did_not_write(loctool, tmp_path, graph):
    d = tmp_path / "d"
    d.mkdir()
    (d / "thesis.txt").write_text("x")
    r = loctool("optimize", graph, "-o", d, "--force")
    assert r.code == 2, r
    line = _one_line(r.err)
    assert str(d) in line and "not a loctool run folder" in line
    assert (d / "thesis.txt").read_text() == "x"
    assert _leftovers(tmp_path) == []


def test_force_refuses_a_run_folder_holding_an_input(loctool, run_dir, tmp_path):
    d = tmp_path / "old"
    shutil.copytree(run_dir, d)
    log = d / "run_000" / "log.mcap"           # the user's log, kept in an old run folder
    for out in (d, d / "run_000"):             # -o the folder holding it, or an ancestor
        r = loctool("odometry", log, "-o", out, "--force")
        assert r.code == 2, r
        line = _one_line(r.err)
        assert f"holds the input {log}" in line
    assert log.is_file() and is_run_folder(d)


def test_force_refuses_a_run_folder_holding_a_config_file(loctool, run_dir, tmp_path, graph):
    d = tmp_path / "old"
    shutil.copytree(run_dir, d)
    cfg = d / "mine.yaml"
    cfg.write_text("optimize: {}\n")
    r = loctool("optimize", graph, "--config", cfg, "-o", d, "--force")
    assert r.code == 2, r
    assert f"holds the input {cfg}" in _one_line(r.err)
    assert cfg.is_file()


def test_out_inside_an_input_bag_folder_is_refused(loctool, tmp_path_factory):
    bag = simulate(tmp_path_factory.mktemp("ros2"), "ros2")   # a ROS 2 bag is a folder
    before = sorted(p.name for p in bag.iterdir())
    r = loctool("odometry", bag, "-o", bag / "odo")
    assert r.code == 2, r
    assert f"inside the input {bag}" in _one_line(r.err)
    assert sorted(p.name for p in bag.iterdir()) == before


@pytest.mark.parametrize("case", ["localize --beacons", "evaluate --covariances",
                                  "register --init"])
def test_every_file_option_is_an_input(loctool, run_dir, tmp_path, case):
    """--force never replaces a run folder holding a file read through an option."""
    d = tmp_path / "old"
    shutil.copytree(run_dir, d)
    f, m = d / "f.txt", tmp_path / "m.yaml"
    f.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")   # a valid --init
    m.write_text("beacons: [{x: 0, y: 0}]\n")
    args = {"localize --beacons": ["localize", "LOG", "--method", "ekf", "--map", m,
                                   "--beacons", f],
            "evaluate --covariances": ["evaluate", "EST", "--ref", "REF", "--covariances", f],
            "register --init": ["register", "A", "B", "--init", f]}[case]
    r = loctool(*args, "-o", d, "--force")
    assert r.code == 2, r
    assert f"holds the input {f}" in _one_line(r.err)
    assert f.is_file()


def test_force_still_replaces_a_run_folder(loctool, run_dir, tmp_path, graph):
    d = tmp_path / "old"
    shutil.copytree(run_dir, d)
    r = loctool("optimize", graph, "-o", d, "--force")
    assert r.code == 0, r
    assert yaml.safe_load((d / "run.yaml").read_text())["stage"] == "optimize"
    assert _leftovers(tmp_path) == []


# -- 5. output paths that cannot be written ----------------------------------------------------

def test_out_under_a_regular_file(loctool, tmp_path, graph):
    f = tmp_path / "somefile"
    f.write_text("x")
    r = loctool("optimize", graph, "-o", f / "out")
    assert r.code == 2, r
    line = _one_line(r.err)
    assert str(f) in line and "is a file" in line


@pytest.mark.parametrize("out", [".", "..", "sub/.."])
def test_out_is_the_current_folder_or_holds_it(loctool, tmp_path, graph, monkeypatch, out):
    work = tmp_path / "work"
    (work / "sub").mkdir(parents=True)
    monkeypatch.chdir(work)
    r = loctool("optimize", graph, "-o", out, "--force")
    assert r.code == 2, r
    assert "current folder" in _one_line(r.err)
    assert sorted(p.name for p in work.iterdir()) == ["sub"]


def test_out_name_too_long(loctool, tmp_path, graph):
    r = loctool("optimize", graph, "-o", tmp_path / ("n" * 300))
    assert r.code == 2, r
    assert "300 bytes" in _one_line(r.err)
    assert list(tmp_path.iterdir()) == [graph]


def test_long_but_valid_name_works(loctool, tmp_path, graph):
    out = tmp_path / ("n" * 250)   # its .NAME.tmp-HOST-PID-… sibling would be too long
    assert loctool("optimize", graph, "-o", out).code == 0
    assert (out / "run.yaml").is_file() and _leftovers(tmp_path) == []


def test_read_only_file_system(loctool, tmp_path, graph, monkeypatch):
    real = os.mkdir

    def mkdir(path, *a, **k):
        if str(path).startswith(str(tmp_path / "ro")):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(os, "mkdir", mkdir)
    r = loctool("optimize", graph, "-o", tmp_path / "ro" / "out")
    assert r.code == 2, r
    line = _one_line(r.err)
    assert "read-only file system" in line and str(tmp_path / "ro") in line


def test_disk_full_while_writing_an_artefact(loctool, tmp_path, graph, monkeypatch):
    """ENOSPC as an artefact is written: the partial run is removed, exit 1, one line."""
    import loctool.formats.runfolder as rf

    def full(path, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(rf, "write_json", full)
    out = tmp_path / "out"
    r = loctool("optimize", graph, "-o", out)
    assert r.code == 1, r
    line = _one_line(r.err)
    assert line == (f"loctool: error: no space left on device writing {out} (metrics.json); "
                    "free space or choose another -o")
    assert not out.exists() and _leftovers(tmp_path) == []


def test_file_size_limit_in_a_real_process(tmp_path):
    """RLIMIT_FSIZE: the kernel fails the write of log.mcap with EFBIG (Python ignores
    SIGXFSZ); nothing is left, exit 1, one line naming the run folder and the file."""
    out = tmp_path / "out"

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, 20_000))

    p = subprocess.run([LOCTOOL, "simulate", str(_tiny(tmp_path)), "-o", str(out), *FAST],
                       capture_output=True, text=True, preexec_fn=limit, timeout=60)
    assert p.returncode == 1, p.stderr
    line = _one_line(p.stderr)
    assert line.startswith(f"loctool: error: file size limit reached writing {out}")
    assert not out.exists() and _leftovers(tmp_path) == []


# -- 2. the final rename never replaces what appeared meanwhile -------------------------------

@pytest.mark.parametrize("native", [True, False])
def test_rename_noreplace_refuses_an_existing_target(tmp_path, monkeypatch, native):
    import loctool.formats.runfolder as rf

    if not native:   # the fallback where renameat2(RENAME_NOREPLACE) is missing
        monkeypatch.setattr(rf, "_RENAMEAT2", None)
    src = tmp_path / "src"
    src.mkdir()
    (src / "a").write_text("new")
    for target in ("file", "empty", "full"):
        dst = tmp_path / target
        dst.mkdir() if target != "file" else dst.write_text("x")
        if target == "full":
            (dst / "b").write_text("theirs")
        with pytest.raises(FileExistsError):
            rf.rename_noreplace(src, dst)
    rf.rename_noreplace(src, tmp_path / "free")
    assert (tmp_path / "free" / "a").read_text() == "new" and not src.exists()
    assert (tmp_path / "full" / "b").read_text() == "theirs"


def test_out_created_by_someone_else_during_the_run_is_kept(loctool, tmp_path, monkeypatch):
    import loctool.cli.simulate_cmd as sim

    real, out = sim.simulate_run, tmp_path / "out"

    def meanwhile(*a, **k):
        out.mkdir(exist_ok=True)
        (out / "theirs.txt").write_text("x")
        return real(*a, **k)

    monkeypatch.setattr(sim, "simulate_run", meanwhile)
    r = loctool("simulate", _tiny(tmp_path), "-o", out, "--force", *FAST)
    assert r.code == 2, r
    assert "not a loctool run folder" in _one_line(r.err)
    assert sorted(p.name for p in out.iterdir()) == ["theirs.txt"]
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("text", ["", "stage: x\n", "loctool_version: 1\nstage: x\n",
                                  "[unclosed", "- a\n- b\n"])
def test_is_run_folder_needs_loctools_run_yaml(tmp_path, text):
    (tmp_path / "run.yaml").write_text(text)
    assert not is_run_folder(tmp_path)
    (tmp_path / "run.yaml").write_text("loctool_version: 0.1.0\nstage: odometry\n")
    assert is_run_folder(tmp_path)


# -- 2. and 4. two runs into one -o; SIGKILL leftovers ------------------------------------------

def test_output_lock_keeps_a_second_run_out(loctool, tmp_path, graph):
    out = tmp_path / "out"
    with output_lock(out):
        r = loctool("optimize", graph, "-o", out)
        assert r.code == 2, r
        assert f"another loctool run is writing {out}" in _one_line(r.err)
        with pytest.raises(UsageError, match="another loctool run is writing"):
            with output_lock(out):
                pass
    assert not out.exists()
    assert loctool("optimize", graph, "-o", out).code == 0
    assert _leftovers(tmp_path) == []   # the lock file goes with the run


def test_clear_stale_removes_only_dead_processes_of_this_host(tmp_path):
    dead, me = _dead_pid(), os.getpid()
    names = {f".out.tmp-{HOST}-{dead}-abc123": False, f".x.old-{HOST}-{dead}-ff00": False,
             f".out.tmp-{HOST}-{me}-abc123": True, f".out.tmp-otherhost-{dead}-abc": True,
             ".out.tmp-k1x_9a": True, "notes": True}
    (tmp_path / "x").mkdir()   # .x.old-… is then an old run already replaced: removed
    for n in names:
        (tmp_path / n).mkdir()
        (tmp_path / n / "f").write_text("y")
    assert clear_stale(tmp_path) == 2
    for n, kept in names.items():
        assert (tmp_path / n).exists() == kept, n


def test_clear_stale_puts_back_an_old_folder_whose_replacement_never_came(tmp_path):
    old = tmp_path / f".run.old-{HOST}-{_dead_pid()}-0a1b"
    old.mkdir()
    (old / "run.yaml").write_text("loctool_version: 0.1.0\nstage: optimize\n")
    assert clear_stale(tmp_path) == 1
    assert is_run_folder(tmp_path / "run") and not old.exists()


def test_second_run_refused_then_sigkill_leftovers_removed(loctool, log, tmp_path, graph):
    out = tmp_path / "out"
    slow = subprocess.Popen([LOCTOOL, "build-map", str(log), "-o", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        tmp = _wait_for(lambda: next(tmp_path.glob(".out.tmp-*"), None), slow)
        assert f"-{slow.pid}-" in tmp.name and HOST in tmp.name
        r = loctool("optimize", graph, "-o", out)       # while the first one writes
        assert r.code == 2, r
        assert f"another loctool run is writing {out}" in _one_line(r.err)
        slow.kill()
        slow.wait()
    finally:
        slow.kill()
    assert tmp.exists() and not out.exists()             # SIGKILL: no cleanup ran
    assert loctool("optimize", graph, "-o", out).code == 0
    assert not tmp.exists() and _leftovers(tmp_path) == []


def test_system_temp_scratch_of_a_dead_process_is_swept(tmp_path, monkeypatch):
    from loctool.formats import scratch

    monkeypatch.setattr(scratch.tempfile, "tempdir", str(tmp_path))
    dead = tmp_path / f"loctool-ingest-{scratch.HOST}-{_dead_pid()}-q1w2e3"
    other = tmp_path / "loctool-ingest-a1b2c3d4"        # not ours to judge: kept
    dead.mkdir()
    other.mkdir()
    mine = scratch.scratch_dir("ingest")
    assert mine.parent == tmp_path and f"-{os.getpid()}-" in mine.name
    assert not dead.exists() and other.exists()
    scratch._cleanup_temp()
    assert not mine.exists()


def test_ingest_scratch_lives_in_the_run_folder(loctool, log, tmp_path, monkeypatch):
    """load_dataset's scratch is inside the run's temporary folder, not the system temp."""
    from loctool.formats import scratch

    monkeypatch.setattr(scratch.tempfile, "tempdir", str(tmp_path / "systmp"))
    (tmp_path / "systmp").mkdir()
    out = tmp_path / "odo"
    assert loctool("odometry", log, "-o", out).code == 0
    assert list((tmp_path / "systmp").iterdir()) == []
    assert not (out / ".scratch").exists() and _leftovers(tmp_path) == []


# -- 3. signals: one line, exit 128+N, nothing left behind -----------------------------------

def _wait_for(found, proc: subprocess.Popen, timeout: float = 30.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        hit = found()
        if hit:
            return hit
        assert proc.poll() is None, "the process ended before the moment to signal it"
        time.sleep(0.005)
    raise AssertionError("timed out waiting for the moment to signal")


def _catches(pid: int, sig: int) -> bool:
    """Whether process PID has a handler for SIG installed (its SigCgt mask)."""
    with open(f"/proc/{pid}/status") as fh:
        mask = next(int(x.split()[1], 16) for x in fh if x.startswith("SigCgt:"))
    return bool(mask >> (sig - 1) & 1)


MOMENTS = {
    # right after the entry point installed its handlers: the heavy imports are under way
    "import": lambda p, out: _catches(p.pid, signal.SIGTERM),
    # the raw log is being ingested into the run's scratch folder
    "reading": lambda p, out: next(out.parent.glob(f".{out.name}.tmp-*/.scratch/ingest-*"),
                                   None),
    # ingest finished (its manifest is written): SLAM is computing
    "computing": lambda p, out: next(out.parent.glob(
        f".{out.name}.tmp-*/.scratch/ingest-*/manifest.yaml"), None),
}
CASES = [(signal.SIGINT, "import"), (signal.SIGTERM, "reading"), (signal.SIGHUP, "computing"),
         (signal.SIGINT, "computing")]   # the last: Ctrl-C in the middle of a stage


def test_signals_leave_nothing_behind(log, tmp_path):
    """Real processes (the console script), each stopped at its moment; side by side to
    keep the suite short (each waits for its own moment, so the load does not matter)."""
    runs = []
    for k, (sig, moment) in enumerate(CASES):
        systmp, out = tmp_path / f"systmp{k}", tmp_path / f"work{k}" / "map"
        systmp.mkdir()
        out.parent.mkdir()
        p = subprocess.Popen([LOCTOOL, "build-map", str(log), "-o", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "TMPDIR": str(systmp)},
                             preexec_fn=terminal_signals)
        runs.append((sig, moment, p, out, systmp))
    try:
        waiting, t0 = list(runs), time.monotonic()
        while waiting and time.monotonic() - t0 < 60:
            for run in list(waiting):
                sig, moment, p, out, _ = run
                assert p.poll() is None, f"{moment}: the process ended before its signal"
                if MOMENTS[moment](p, out):
                    p.send_signal(sig)
                    waiting.remove(run)
            time.sleep(0.002)
        assert not waiting, "timed out waiting for the moments to signal"
        for sig, moment, p, out, systmp in runs:
            _, err = p.communicate(timeout=60)
            name = signal.Signals(sig).name
            case = f"{name} during {moment}"
            assert p.returncode == 128 + sig, (case, err)
            assert _one_line(err) == (f"loctool: interrupted by {name}; "
                                      "no partial output was left behind"), case
            assert not out.exists() and _leftovers(out.parent) == [], case
            assert list(systmp.iterdir()) == [], case
    finally:
        for run in runs:
            run[2].kill()


def test_sigterm_in_process_unwinds_and_restores_handlers(loctool, tmp_path, monkeypatch):
    import loctool.cli.simulate_cmd as sim

    def term(*a, **k):
        signal.raise_signal(signal.SIGTERM)
        raise AssertionError("the handler should have raised")

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(sim, "simulate_run", term)
    out = tmp_path / "out"
    r = loctool("simulate", _tiny(tmp_path), "-o", out, *FAST)
    assert r.code == 143, r
    assert "interrupted by SIGTERM" in _one_line(r.err)
    assert not out.exists() and _leftovers(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) == before


# -- 6. one line for click's usage errors and for library warnings -------------------------------

@pytest.mark.parametrize("args,text", [
    (["simulate"], "Missing argument 'SCENARIO'. (loctool simulate --help)"),
    (["simulate", "office"], "Missing option '-o' / '--out'. (loctool simulate --help)"),
    (["no-such-command"], "No such command 'no-such-command'. (loctool --help)"),
    (["optimize", "missing.g2o", "-o", "x"], "'missing.g2o' does not exist."),
])
def test_click_usage_errors_are_one_line(loctool, args, text):
    r = loctool(*args)
    assert r.code == 2, r
    line = _one_line(r.err)
    assert line.startswith("loctool: error: ") and text in line


def test_library_warnings_are_one_line_each_and_in_run_log(loctool, tmp_path, monkeypatch):
    import loctool.cli.simulate_cmd as sim

    real = sim.simulate_run

    def noisy(*a, **k):
        with np.errstate(all="warn"):
            for _ in range(3):
                np.array([0.0]) / np.array([0.0])      # invalid value, three times
            np.array([0.0]) / np.array([0.0])          # the same text from another line
            np.array([1.0]) / np.array([0.0])          # divide by zero
        warnings.warn("first line\nsecond line", UserWarning, stacklevel=1)
        return real(*a, **k)

    monkeypatch.setattr(sim, "simulate_run", noisy)
    out = tmp_path / "out"
    r = loctool("simulate", _tiny(tmp_path), "-o", out, *FAST)
    assert r.code == 0, r
    lines = r.err.strip().splitlines()
    assert len(lines) == 3, r.err
    assert sum("RuntimeWarning: invalid value encountered in divide" in x for x in lines) == 1
    assert sum("RuntimeWarning: divide by zero encountered in divide" in x for x in lines) == 1
    assert sum("UserWarning: first line second line" in x for x in lines) == 1
    assert all(x.startswith("loctool: WARNING: ") for x in lines), r.err
    assert "UserWarning: first line second line" in (out / "run.log").read_text()


def test_an_ignored_signal_stays_ignored(loctool, tmp_path, monkeypatch):
    """Under nohup SIGHUP is ignored on entry: a hang-up must not stop the run."""
    import loctool.cli.simulate_cmd as sim

    real = sim.simulate_run

    def hangup(*a, **k):
        signal.raise_signal(signal.SIGHUP)
        return real(*a, **k)

    monkeypatch.setattr(sim, "simulate_run", hangup)
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        r = loctool("simulate", _tiny(tmp_path), "-o", tmp_path / "out", *FAST)
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert r.code == 0, r
    assert (tmp_path / "out" / "run.yaml").is_file()


def test_failed_run_removes_the_folders_it_made_above_out(loctool, tmp_path):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0\n")   # a number short
    r = loctool("optimize", bad, "-o", tmp_path / "a" / "b" / "out")
    assert r.code == 1, r
    assert "bad.g2o" in _one_line(r.err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.g2o"]


def test_a_group_without_its_command_prints_its_help(loctool):
    r = loctool("config")
    assert r.code == 2 and "Usage: loctool config" in r.err and "validate" in r.err


def test_signal_during_the_final_renames_waits_for_them(loctool, run_dir, tmp_path, graph,
                                                        monkeypatch):
    """SIGTERM between moving the old run aside and renaming the new one in: both renames
    happen (never a missing -o), then the signal stops the process."""
    import loctool.formats.runfolder as rf

    real, calls = rf.rename_noreplace, []

    def rename(src, dst):
        calls.append(dst)
        if len(calls) == 1:
            signal.raise_signal(signal.SIGTERM)
        real(src, dst)

    monkeypatch.setattr(rf, "rename_noreplace", rename)
    d = tmp_path / "old"
    shutil.copytree(run_dir, d)
    r = loctool("optimize", graph, "-o", d, "--force")
    assert r.code == 143, r
    assert "interrupted by SIGTERM" in _one_line(r.err)
    assert len(calls) == 2 and yaml.safe_load((d / "run.yaml").read_text())["stage"] == \
        "optimize"
    assert _leftovers(tmp_path) == []
