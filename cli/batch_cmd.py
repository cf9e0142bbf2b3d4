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
import hashlib
import io
import json
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import click

from loctool.formats.manifest import expand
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
from loctool.pipeline.errors import DataError
from loctool.pipeline.progress import Tick
from loctool.pipeline.thresholds import judge

from .common import Interrupted, State, echo, log, progress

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
Runner = Callable[[list[str]], int]   # loctool.cli.main.run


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


def _run_job(run: Runner, argv: list[str]) -> tuple[int, str, float]:
    """One job in a worker (a local process or a Dask worker): loctool's own entry point
    ``run`` (pickled by reference: the worker imports loctool.cli.main) in-process, stderr
    captured; (exit code, last stderr line, seconds)."""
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

    def __init__(self, jobs: list[dict], out: Path, run: Runner):
        self.jobs, self.out, self.run = jobs, out, run
        self.rows: dict[str, dict] = {}
        self.tick: Tick = lambda n=1, **counters: None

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
        statuses = [r["status"] for r in self.rows.values()]
        self.tick(1, passed=sum(s in ("passed", "resumed") for s in statuses),
                  failed=sum(s in ("failed", "missed") for s in statuses))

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
        code, err, secs = _run_job(b.run, b.argv(j))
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
            futs = {pool.submit(_run_job, b.run, b.argv(j)): j for j in todo}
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
        futs = {client.submit(_run_job, b.run, b.argv(j), pure=False,
                              key=f"loctool-{j['name']}-{j['key'][:12]}"): j for j in todo}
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
@click.pass_context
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
def batch(ctx: click.Context, manifest: Path, out: Path, n_jobs: int, executor: str,
          scheduler: str | None, rerun: bool) -> None:
    """Run MANIFEST's jobs (logs × commands × configs) in parallel into OUT, judge their
    metrics against the thresholds, and write summary.json, summary.md and junit.xml. Exit
    1 when a job fails or misses a threshold (the reports name them)."""
    if executor == "dask" and not scheduler:
        raise click.UsageError("--executor dask needs --scheduler ADDRESS")
    jobs = expand(manifest)
    check_batch_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with output_lock(out):               # .OUT.lock beside OUT: one batch at a time
        # the entry point runs each job: the group hands it down (cli.main imports this module)
        b = _Batch(jobs, _prepare(out, manifest), ctx.find_root().obj["run"])
        todo = b.plan(rerun)
        _run(b, todo, executor, scheduler, n_jobs)
        ordered = write_reports(out, [b.rows[j["name"]] for j in jobs],
                                sorted({n for j in jobs for n in j["rules"]}))
    bad = [r for r in ordered if r["status"] in ("failed", "missed")]
    echo(f"{len(ordered) - len(bad)} of {len(ordered)} jobs passed; {out}/summary.md")
    if bad:
        raise DataError(f"{len(bad)} of {len(ordered)} jobs failed or missed a threshold: "
                        + ", ".join(r["name"] for r in bad) + f" (see {out}/summary.md)")


def _prepare(out: Path, manifest: Path) -> Path:
    """OUT as a batch folder (checked again now that no other batch can write it), with its
    marker and jobs/; the temporary folders of killed runs on this host removed (a batch
    running elsewhere on shared storage keeps its own)."""
    check_batch_out(out)
    out.mkdir(exist_ok=True)
    write_marker(out, manifest)
    (out / "jobs").mkdir(exist_ok=True)
    n = clear_stale(out) + clear_stale(out / "jobs")
    if n:
        log.info("removed %d temporary folder(s) of killed runs in %s/jobs", n, out)
    return out


def _run(b: _Batch, todo: list[dict], executor: str, scheduler: str | None,
         n_jobs: int) -> None:
    """The jobs still to do, on the executor; an interrupt keeps the finished ones."""
    try:
        with progress("jobs", len(todo)) as b.tick:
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
                 b.complete(), len(b.jobs), b.out)
        if isinstance(exc, _JobInterrupted):
            raise Interrupted(_INTERRUPTED[exc.exit_code]) from None
        raise
