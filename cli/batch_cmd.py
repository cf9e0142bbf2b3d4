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
        thresholds: {ate_rmse_m: {max: 0.1}}
    thresholds:                     # for every job (a job's own win)
      ate_rmse_m: {max: 0.05}

Relative paths are relative to the manifest. Each job writes OUT/jobs/NAME (an atomic run
folder) and OUT/jobs/NAME.key, the hash of its command, inputs and config files; a rerun
skips a job whose folder is complete and whose key is unchanged. summary.json, summary.md
and junit.xml are written even when the exit code is 1.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import io
import json
import shutil
import time
from pathlib import Path
from typing import Any

import click

from loctool.formats.config import read_yaml
from loctool.formats.reports import write_reports
from loctool.formats.runfolder import sha256_of
from loctool.pipeline.errors import ConfigError, DataError

from .common import echo, log

_JOB_KEYS = {"name", "command", "log", "logs", "args", "config", "set", "thresholds"}


def _run_job(argv: list[str]) -> tuple[int, str, float]:
    """One job in a worker (a local process or a Dask worker): loctool's own entry point
    in-process, stderr captured; (exit code, last stderr line, seconds)."""
    from loctool.cli.main import run

    t = time.perf_counter()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = run(argv)
    lines = [x for x in err.getvalue().splitlines() if x.strip()]
    return code, (lines[-1] if lines else ""), time.perf_counter() - t


def _fail(path: Path, what: str) -> ConfigError:
    return ConfigError(f"{path}: {what}")


def expand(manifest: Path) -> tuple[list[dict], dict]:
    """The manifest's jobs, one per log, paths resolved; and the global thresholds."""
    doc = read_yaml(manifest)
    if not isinstance(doc, dict) or not isinstance(doc.get("jobs"), list) or not doc["jobs"]:
        raise _fail(manifest, "needs a non-empty list `jobs`")
    unknown = set(doc) - {"jobs", "thresholds"}
    if unknown:
        raise _fail(manifest, f"unknown top-level keys {sorted(unknown)} (jobs, thresholds)")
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
        if ("log" in j) == ("logs" in j):
            raise _fail(manifest, f"{where}: give exactly one of `log` and `logs`")
        if "log" in j:
            logs = [base / j["log"]]
        else:
            pats = j["logs"] if isinstance(j["logs"], list) else [j["logs"]]
            logs = [Path(p) for pat in pats for p in sorted(glob.glob(str(base / pat)))]
            if not logs:
                raise _fail(manifest, f"{where}.logs matches no file: {pats}")
        for lg in logs:
            rel = lg.resolve().relative_to(base.resolve()) if lg.resolve().is_relative_to(
                base.resolve()) else Path(lg.name)
            try:
                name = j["name"].format(
                    log=lg.stem if lg.stem != "log" else lg.parent.name,
                    path="_".join(rel.with_suffix("").parts))
            except (KeyError, IndexError) as err:
                raise _fail(manifest, f"{where}.name: unknown placeholder {err} ({{log}}: "
                            "the log's name, {path}: its path under the manifest)") from err
            jobs.append({"name": name, "command": j["command"], "log": lg,
                         "args": [str(a) for a in j.get("args", [])],
                         "config": [base / c for c in j.get("config", [])],
                         "set": [str(s) for s in j.get("set", [])],
                         "thresholds": j.get("thresholds", {})})
    names = [j["name"] for j in jobs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _fail(manifest, f"job names must be unique; repeated: {dup} (use {{log}} in "
                    "the name of a job with `logs`)")
    th = doc.get("thresholds", {}) or {}
    for j in jobs:
        for name, rule in {**th, **j["thresholds"]}.items():
            if not isinstance(rule, dict) or not set(rule) <= {"min", "max"} or not rule:
                raise _fail(manifest, f"threshold {name}: give {{min: X}} and/or {{max: Y}}")
    return jobs, th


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


def _metric(m: dict, name: str) -> Any:
    v: Any = m
    for part in name.split("."):
        if not isinstance(v, dict) or part not in v:
            return None
        v = v[part]
    return v


def _judge(job: dict, code: int, error: str, seconds: float, folder: Path, th: dict,
           resumed: bool) -> dict:
    rules = {**th, **job["thresholds"]}
    row = {"name": job["name"], "log": str(job["log"]), "command": job["command"],
           "exit_code": code, "error": error or None, "seconds": seconds, "metrics": {},
           "misses": [], "folder": str(folder)}
    if code != 0:
        row["status"] = "failed"
        return row
    m = json.loads((folder / "metrics.json").read_text())
    for name, rule in rules.items():
        v = _metric(m, name)
        row["metrics"][name] = v
        if not isinstance(v, (int, float)):
            row["misses"].append(f"{name} is not in metrics.json")
        elif "max" in rule and v > rule["max"]:
            row["misses"].append(f"{name} {v:.4g} > max {rule['max']}")
        elif "min" in rule and v < rule["min"]:
            row["misses"].append(f"{name} {v:.4g} < min {rule['min']}")
    row["status"] = "missed" if row["misses"] else ("resumed" if resumed else "passed")
    return row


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
    jobs, th = expand(manifest)
    (out / "jobs").mkdir(parents=True, exist_ok=True)
    # a batch killed mid-job leaves that job's temporary run folder behind: clear them
    for stale in (out / "jobs").glob(".*.tmp-*"):
        shutil.rmtree(stale, ignore_errors=True)
    rows: dict[str, dict] = {}
    todo = []
    for j in jobs:
        folder = out / "jobs" / j["name"]
        j["key"] = _key(j)
        keyfile = out / "jobs" / f"{j['name']}.key"
        done = (folder / "metrics.json").is_file() and keyfile.is_file() and \
            keyfile.read_text().strip() == j["key"]
        if done and not rerun:
            rows[j["name"]] = _judge(j, 0, "", 0.0, folder, th, resumed=True)
        else:
            keyfile.unlink(missing_ok=True)
            todo.append(j)
    log.info("%d jobs: %d to run, %d complete from an earlier run", len(jobs), len(todo),
             len(jobs) - len(todo))

    def finish(j, code, err, secs):
        folder = out / "jobs" / j["name"]
        if code == 0:
            (out / "jobs" / f"{j['name']}.key").write_text(j["key"] + "\n")
        rows[j["name"]] = _judge(j, code, err, secs, folder, th, resumed=False)
        log.info("[%d/%d] %s: %s%s", len(rows), len(jobs), j["name"],
                 rows[j["name"]]["status"], f" ({err})" if code else "")

    if executor == "dask":
        try:
            from dask.distributed import Client, as_completed
        except ImportError as err:
            raise click.UsageError("--executor dask needs dask's distributed scheduler: "
                                   "pip install 'loctool[dask]'") from err

        with Client(scheduler) as client:
            futs = {client.submit(_run_job, _argv(j, out / "jobs" / j["name"]),
                                  key=f"loctool-{j['name']}-{j['key'][:12]}", pure=False): j
                    for j in todo}
            for f in as_completed(list(futs)):
                finish(futs[f], *f.result())
    elif n_jobs == 1:
        for j in todo:
            finish(j, *_run_job(_argv(j, out / "jobs" / j["name"])))
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed as done_first

        with ProcessPoolExecutor(n_jobs, mp_context=mp.get_context("spawn")) as pool:
            futs = {pool.submit(_run_job, _argv(j, out / "jobs" / j["name"])): j for j in todo}
            for f in done_first(futs):
                finish(futs[f], *f.result())
    ordered = [rows[j["name"]] for j in jobs]
    names = sorted({n for j in jobs for n in {**th, **j["thresholds"]}})
    write_reports(out, ordered, names)
    bad = [r for r in ordered if r["status"] in ("failed", "missed")]
    echo(f"{len(ordered) - len(bad)} of {len(ordered)} jobs passed; {out}/summary.md")
    if bad:
        raise DataError(f"{len(bad)} of {len(ordered)} jobs failed or missed a threshold: "
                        + ", ".join(r["name"] for r in bad) + f" (see {out}/summary.md)")
