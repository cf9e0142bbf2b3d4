"""`loctool batch MANIFEST.yaml -o OUT [--jobs N] [--executor local|dask --scheduler ADDR]`:
many logs × commands, in parallel, resumable, with thresholds CI can gate on.

The manifest:

    jobs:
      - name: office_mcl            # unique; with `logs`: {log} the log's name (its folder
                                    # for log.mcap), {path} its path under the manifest
        command: localize           # any stage command
        log: samples/office/run_001/log.mcap     # or  logs: [glob, ...]
        args: [--method, mcl, --map, map.yaml]   # further options of the command
        config: [my.yaml]           # --config files
        set: [mcl.particles=2000]   # --set overrides
        thresholds: {ate_rmse_m: {max: 0.1}}     # or scoped: {localize: {...}}
    thresholds:                     # for every job (a job's own win); a metric some
      localize:                     # command never reports goes under that command
        ate_rmse_m: {max: 0.05}

Relative paths are relative to the manifest. A job's name (placeholders expanded) is one
folder name. Everything is checked when the manifest is loaded (exit 2), before any job
runs. OUT is a batch folder (OUT/batch.yaml) or a new or empty one; one batch at a time
writes it. Each job writes OUT/jobs/NAME (an atomic run folder) and OUT/jobs/NAME.key, the
hash of its command, inputs and config files; a rerun skips a job whose folder is complete
and whose key is unchanged. summary.json, summary.md and junit.xml are written even when
the exit code is 1. An interrupt (Ctrl-C, SIGTERM, SIGHUP) stops the running jobs, which
clean up after themselves, and keeps the completed ones for the next run.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import io
import json
import os
import signal
import time
import unicodedata
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click
from loctool.formats.config import read_yaml
from loctool.formats.reports import (
    check_batch_out,
    read_key,
    read_run_result,
    run_stamp,
    write_key,
    write_marker,
    write_reports,
)
from loctool.formats.runfolder import clear_stale, output_lock, sha256_of
from loctool.pipeline.errors import ConfigError, DataError
from loctool.pipeline.thresholds import METRICS, check_unscoped, judge, parse_thresholds, rules_for

from .common import Interrupted, State, echo, log

_JOB_KEYS = {"name", "command", "log", "logs", "args", "config", "set", "thresholds"}
_NAME_BYTES = 200                  # a job's NAME.key and temporary folder stay under 255
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
# a loctool run stopped by a signal exits 128 + its number; nothing else does
_INTERRUPTED = {128 + s: s for s in _STOP_SIGNALS}


class _JobInterrupted(Exception):
    """An in-process job ended by a signal (its run() already cleaned up): stop the batch."""

    def __init__(self, exit_code: int):
        super().__init__(exit_code)
        self.exit_code = exit_code


# the signals a terminal sends its whole process group (Ctrl-C, closing it): only the
# parent acts on them; it stops the workers with SIGTERM, which their run() cleans up after
_GROUP_SIGNALS = {signal.SIGINT, signal.SIGHUP}


_STOP: Any = None                  # in a pool worker: the batch's "stopping" event


def _worker_init(stop: Any) -> None:
    """Pool workers ignore the terminal's signals (blocked, not only ignored: each job's
    run() installs its own handlers), and start no job once the batch is stopping."""
    global _STOP
    _STOP = stop
    for s in _GROUP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_BLOCK, _GROUP_SIGNALS)


@contextlib.contextmanager
def _blocked(signals: set[signal.Signals]) -> Iterator[None]:
    """Signals held back while the pool starts its processes: these are born with them
    blocked (the mask survives fork and exec), so that a Ctrl-C while a worker imports,
    before the initializer runs, cannot reach it; the parent gets it when the block ends."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, signals)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def _own_flags() -> Iterator[None]:
    """A job run in-process resets loctool's global flags (State) and its stderr logger
    for itself (-q); the batch gets its own back afterwards."""
    saved = {k: v for k, v in vars(State).items() if not k.startswith("_")}
    handlers, level = list(log.handlers), log.level
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(State, k, v)
        log.handlers[:] = handlers
        log.setLevel(level)


def _run_job(argv: list[str]) -> tuple[int, str, float]:
    """One job in a worker (a local process or a Dask worker): loctool's own entry point
    in-process, stderr captured; (exit code, last stderr line, seconds)."""
    from loctool.cli.main import run

    if _STOP is not None and _STOP.is_set():    # a job queued in a worker as the batch stops
        return 128 + signal.SIGTERM, "not started: the batch was stopping", 0.0
    t = time.perf_counter()
    err = io.StringIO()
    # a job's stdout (-q: nothing, unless its args ask for --help) is not the batch's
    with _own_flags(), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        code = run(argv)
    lines = [x for x in err.getvalue().splitlines() if x.strip()]
    return code, (lines[-1] if lines else ""), time.perf_counter() - t


def _fail(path: Path, what: str) -> ConfigError:
    return ConfigError(f"{path}: {what}")


def _name_problem(name: str) -> str | None:
    """Why a job name cannot be one folder OUT/jobs/NAME of its own, or None."""
    if name in ("", ".", ".."):
        return "is not a folder name"
    if "/" in name or "\\" in name:
        return "holds a path separator"
    if name.startswith("."):
        return "starts with '.', as temporary folders do"
    if any(unicodedata.category(c) in ("Cc", "Cs") for c in name):
        return "holds a control character or undecodable bytes"
    if len(name.encode("utf-8", "surrogateescape")) > _NAME_BYTES:
        return f"is longer than {_NAME_BYTES} bytes"
    if name.endswith(".key"):
        return "ends in .key, as the jobs' key files OUT/jobs/NAME.key do"
    return None


def _check_name(manifest: Path, where: str, pattern: str, name: str) -> None:
    why = _name_problem(name)
    if why:
        shown = repr(pattern) + (f" -> {name!r}" if name != pattern else "")
        raise _fail(manifest, f"{where}.name {shown} {why}; a job's name becomes the "
                    "folder OUT/jobs/NAME: use letters, digits, '-', '_' and inner '.'")


def _strings(manifest: Path, j: dict, key: str, where: str) -> list[str]:
    """A job's list of words (args, config, set, logs), checked."""
    v = j.get(key, [])
    if key == "logs" and isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or any(isinstance(x, (dict, list)) or x is None for x in v):
        raise _fail(manifest, f"{where}.{key} must be a list of words, e.g. "
                    f"{key}: [--method, mcl], got {v!r}")
    return [str(x) for x in v]


def _logs(manifest: Path, j: dict, where: str) -> list[Path]:
    base = manifest.parent
    if ("log" in j) == ("logs" in j):
        raise _fail(manifest, f"{where}: give exactly one of `log` and `logs`")
    if "log" in j:
        if not isinstance(j["log"], str) or not j["log"]:
            raise _fail(manifest, f"{where}.log must be a path, got {j['log']!r}")
        return [base / j["log"]]
    pats = _strings(manifest, j, "logs", where)
    logs = [Path(p) for pat in pats for p in sorted(glob.glob(str(base / pat)))]
    if not logs:
        raise _fail(manifest, f"{where}.logs matches no file: {pats}")
    return logs


def _name(manifest: Path, where: str, pattern: str, lg: Path) -> str:
    base = manifest.parent.resolve()
    rel = lg.resolve().relative_to(base) if lg.resolve().is_relative_to(base) \
        else Path(lg.name)
    try:
        name = pattern.format(log=lg.stem if lg.stem != "log" else lg.parent.name,
                              path="_".join(rel.with_suffix("").parts))
    except (KeyError, IndexError, ValueError, AttributeError) as err:
        raise _fail(manifest, f"{where}.name {pattern!r}: bad placeholder {err} ({{log}}: "
                    "the log's name, {path}: its path under the manifest)") from err
    _check_name(manifest, where, pattern, name)
    return name


def _thresholds(manifest: Path, doc: Any, where: str, command: str | None = None):
    try:
        return parse_thresholds(doc, where, command)
    except ConfigError as err:
        raise _fail(manifest, str(err)) from err


def expand(manifest: Path) -> list[dict]:
    """The manifest's jobs, one per log, paths resolved, names and thresholds checked."""
    doc = read_yaml(manifest)
    if not isinstance(doc, dict) or not isinstance(doc.get("jobs"), list) or not doc["jobs"]:
        raise _fail(manifest, "needs a non-empty list `jobs`")
    unknown = set(doc) - {"jobs", "thresholds"}
    if unknown:
        raise _fail(manifest, f"unknown top-level keys {sorted(unknown)} (jobs, thresholds)")
    top = _thresholds(manifest, doc.get("thresholds"), "thresholds")
    base = manifest.parent
    jobs: list[dict] = []
    for k, j in enumerate(doc["jobs"]):
        where = f"jobs[{k}]"
        if not isinstance(j, dict):
            raise _fail(manifest, f"{where} is not a mapping")
        bad = set(j) - _JOB_KEYS
        if bad:
            raise _fail(manifest, f"{where}: unknown keys {sorted(bad)} ({sorted(_JOB_KEYS)})")
        for key in ("name", "command"):
            if not isinstance(j.get(key), str):
                raise _fail(manifest, f"{where}.{key} is required (a string)")
        if j["command"] not in METRICS:
            raise _fail(manifest, f"{where}.command {j['command']!r} is not a command batch "
                        f"runs; use one of {', '.join(sorted(METRICS))}")
        own = _thresholds(manifest, j.get("thresholds"), f"{where}.thresholds", j["command"])
        args, config, sets = (_strings(manifest, j, key, where) for key in
                              ("args", "config", "set"))
        for lg in _logs(manifest, j, where):
            name = _name(manifest, where, j["name"], lg)
            try:
                check_unscoped(top, j["command"], "thresholds", name)
                check_unscoped(own, j["command"], f"{where}.thresholds", name)
            except ConfigError as err:
                raise _fail(manifest, str(err)) from err
            jobs.append({"name": name, "command": j["command"], "log": lg,
                         "args": [_rebase(base, a) for a in args],
                         "config": [base / c for c in config], "set": sets,
                         "rules": rules_for(j["command"], top, own)})
    names = [j["name"] for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _fail(manifest, f"job names must be unique; repeated: {dup} (use {{log}} in "
                    "the name of a job with `logs`)")
    return jobs


def _rebase(base: Path, arg: str) -> str:
    """An argument that names a file or folder relative to the manifest, as that path (the
    README: paths are relative to the manifest); any other argument as it is."""
    if arg.startswith("-") or Path(arg).is_absolute() or not (base / arg).exists():
        return arg
    return str(base / arg)


def _argv(job: dict, folder: Path) -> list[str]:
    argv = ["-q", job["command"], str(job["log"]), *job["args"], "-o", str(folder), "--force"]
    for c in job["config"]:
        argv += ["--config", str(c)]
    for s in job["set"]:
        argv += ["--set", s]
    return argv


def _key(job: dict) -> str:
    """The job's identity: command line, and the content of every file it names."""
    h = hashlib.sha256(json.dumps([job["command"], job["args"], job["set"]]).encode())
    for p in [job["log"], *job["config"], *(Path(a) for a in job["args"] if Path(a).exists())]:
        h.update(str(p).encode())
        h.update(sha256_of(Path(p)).encode() if Path(p).exists() else b"missing")
    return h.hexdigest()


def _same_run(recorded: list[str] | None, argv: list[str]) -> bool:
    """Whether a run.yaml's command line is this job's (wherever OUT was: -o aside)."""
    def drop_out(a: list[str]) -> list[str]:
        return [x for i, x in enumerate(a) if i == 0 or a[i - 1] != "-o"]
    return recorded is not None and drop_out(recorded) == drop_out(["loctool", *argv])


class _Batch:
    """One batch into OUT: which jobs are complete, running the others, their rows."""

    def __init__(self, jobs: list[dict], out: Path):
        self.jobs, self.out = jobs, out
        self.rows: dict[str, dict] = {}

    def folder(self, job: dict) -> Path:
        return self.out / "jobs" / job["name"]

    def keyfile(self, job: dict) -> Path:
        return self.out / "jobs" / f"{job['name']}.key"

    def argv(self, job: dict) -> list[str]:
        return _argv(job, self.folder(job))

    def plan(self, rerun: bool) -> list[dict]:
        """Judge the jobs complete from an earlier run (unless rerun); the others to run."""
        todo = []
        for j in self.jobs:
            j["key"] = _key(j)
            metrics, recorded = read_run_result(self.folder(j))
            if not rerun and metrics is not None and read_key(self.keyfile(j)) == j["key"] \
                    and _same_run(recorded, self.argv(j)):
                self.rows[j["name"]] = judge(j, 0, "", 0.0, str(self.folder(j)), metrics,
                                             j["rules"], resumed=True)
            else:
                self.keyfile(j).unlink(missing_ok=True)
                j["stamp"] = run_stamp(self.folder(j))     # what the job has to replace
                todo.append(j)
        log.info("%d jobs: %d to run, %d complete from an earlier run", len(self.jobs),
                 len(todo), len(self.jobs) - len(todo))
        return todo

    def own_result(self, j: dict) -> dict | None:
        """The metrics of the run folder this job wrote (new since the batch planned it,
        with its command line), else None; a job's result is never an older folder."""
        if run_stamp(self.folder(j)) in (None, j["stamp"]):
            return None
        metrics, recorded = read_run_result(self.folder(j))
        return metrics if _same_run(recorded, self.argv(j)) else None

    def finish(self, j: dict, code: int, err: str, secs: float) -> None:
        """Record a job that ran: its row, and its key when it wrote its own folder."""
        metrics = self.own_result(j) if code == 0 else None
        if metrics is not None:
            write_key(self.keyfile(j), j["key"])
        elif code == 0:
            err = (f"exited 0 but wrote no run folder {self.folder(j)} of its own (do its "
                   "args ask for help or another output?)")
        self.rows[j["name"]] = row = judge(j, code, err, secs, str(self.folder(j)), metrics,
                                           j["rules"], resumed=False)
        log.info("[%d/%d] %s: %s%s", len(self.rows), len(self.jobs), j["name"], row["status"],
                 f" ({row['error']})" if row["error"] else "")

    def keep_finished(self, todo: list[dict]) -> None:
        """After an interrupt: the jobs whose folder was published as it landed (or whose
        result never reached the batch) are complete; their keys let a rerun resume them."""
        for j in todo:
            if j["name"] not in self.rows and self.own_result(j) is not None:
                write_key(self.keyfile(j), j["key"])
                self.rows[j["name"]] = {"status": "passed"}

    def complete(self) -> int:
        return sum(r["status"] != "failed" for r in self.rows.values())


def _run_sequential(b: _Batch, todo: list[dict]) -> None:
    for j in todo:
        code, err, secs = _run_job(b.argv(j))
        if code in _INTERRUPTED:        # the job's own run() caught the signal
            raise _JobInterrupted(code)
        b.finish(j, code, err, secs)


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """Hold off further interrupts while the batch stops its workers (a second Ctrl-C
    must not leave them running)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, signal.SIG_IGN) for s in _STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


def _stop_workers(pool: Any, stop: Any, workers: Callable[[], list]) -> None:
    """Cancel the pending jobs, SIGTERM the running ones (their run() removes their
    temporary folders) and wait for them; a worker that does not stop is killed (its
    temporary folder is then cleared by the next batch)."""
    stop.set()                         # the jobs already queued in a worker are skipped
    pool.shutdown(wait=False, cancel_futures=True)
    procs = workers()
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.pid, signal.SIGTERM)
    for p in procs:
        p.join(30)
        if p.is_alive():
            p.kill()
            p.join()
    pool.shutdown(wait=True)


def _run_pool(b: _Batch, todo: list[dict], n_jobs: int) -> None:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    before = set(mp.active_children())
    ctx = mp.get_context("spawn")
    # multiprocessing's resource tracker, started here, ignores SIGINT and SIGTERM itself
    # (and unblocks them again) but would die of the terminal's SIGHUP
    with _blocked({signal.SIGHUP}):
        stop = ctx.Event()
        pool = ProcessPoolExecutor(n_jobs, mp_context=ctx, initializer=_worker_init,
                                   initargs=(stop,))
    try:
        with _blocked(_GROUP_SIGNALS):  # submit() starts the workers
            futs = {pool.submit(_run_job, b.argv(j)): j for j in todo}
        for f in as_completed(futs):
            try:
                res = f.result()
            except BrokenProcessPool:
                res = (1, "its worker process died (killed, or out of memory?)", 0.0)
            b.finish(futs[f], *res)
    except BaseException:
        with _signals_ignored():
            _stop_workers(pool, stop, lambda: [p for p in mp.active_children()
                                               if p not in before])
        raise
    pool.shutdown(wait=True)


def _run_dask(b: _Batch, todo: list[dict], scheduler: str) -> None:
    try:
        from dask.distributed import Client, as_completed
    except ImportError as err:
        raise click.UsageError("--executor dask needs dask's distributed scheduler: "
                               "pip install 'loctool[dask]'") from err

    with Client(scheduler) as client:
        futs = {client.submit(_run_job, b.argv(j), key=f"loctool-{j['name']}-{j['key'][:12]}",
                              pure=False): j for j in todo}
        try:
            for f in as_completed(list(futs)):
                b.finish(futs[f], *f.result())
        except BaseException:
            # a running task finishes on its worker (Dask cannot stop it); with no key it
            # is rerun next time
            with _signals_ignored():
                client.cancel(list(futs))
            raise


@click.command()
@click.argument("manifest", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), required=True,
              help="The batch folder (kept across runs: that is what resuming reads).")
@click.option("--jobs", "n_jobs", type=click.IntRange(1), default=1, show_default=True,
              help="Jobs run at the same time.")
@click.option("--executor", type=click.Choice(["local", "dask"]), default="local",
              show_default=True, help="local processes, or a Dask distributed cluster.")
@click.option("--scheduler", default=None, help="dask: the scheduler's address "
              "(tcp://host:8786); the logs must be on storage the workers share.")
@click.option("--rerun", is_flag=True, help="Run every job, even those already complete.")
def batch(manifest: Path, out: Path, n_jobs: int, executor: str, scheduler: str | None,
          rerun: bool) -> None:
    """Run MANIFEST's jobs (logs × commands × configs) in parallel into OUT, judge their
    metrics against the thresholds, and write summary.json, summary.md and junit.xml. Exit
    1 when a job fails or misses a threshold (the reports name them)."""
    if executor == "dask" and not scheduler:
        raise click.UsageError("--executor dask needs --scheduler ADDRESS")
    jobs = expand(manifest)
    check_batch_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out):               # .OUT.lock beside OUT: one batch at a time
        check_batch_out(out)             # as it is now that no other batch can write it
        out.mkdir(exist_ok=True)
        write_marker(out, manifest)
        (out / "jobs").mkdir(exist_ok=True)
        # a batch killed mid-job leaves that job's temporary run folder (or a report's
        # temporary file) behind; a batch running elsewhere (another host on shared
        # storage) keeps its own
        n = clear_stale(out) + clear_stale(out / "jobs")
        if n:
            log.info("removed %d temporary folder(s) of killed runs in %s/jobs", n, out)
        b = _Batch(jobs, out)
        todo = b.plan(rerun)
        try:
            if executor == "dask":
                _run_dask(b, todo, scheduler or "")
            elif n_jobs == 1:
                _run_sequential(b, todo)
            else:
                _run_pool(b, todo, n_jobs)
        except (KeyboardInterrupt, Interrupted, _JobInterrupted) as exc:
            with _signals_ignored():
                b.keep_finished(todo)
            # the error boundary prints the one line of every interrupted run
            log.info("batch stopped: %d of %d jobs complete in %s; rerun it to resume",
                     b.complete(), len(jobs), out)
            if isinstance(exc, _JobInterrupted):
                raise Interrupted(_INTERRUPTED[exc.exit_code]) from None
            raise
        ordered = [b.rows[j["name"]] for j in jobs]
        names = sorted({n for j in jobs for n in j["rules"]})
        ordered = write_reports(out, ordered, names)
    bad = [r for r in ordered if r["status"] in ("failed", "missed")]
    echo(f"{len(ordered) - len(bad)} of {len(ordered)} jobs passed; {out}/summary.md")
    if bad:
        raise DataError(f"{len(bad)} of {len(ordered)} jobs failed or missed a threshold: "
                        + ", ".join(r["name"] for r in bad) + f" (see {out}/summary.md)")
