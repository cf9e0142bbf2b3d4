"""Batch manifests (`loctool batch MANIFEST.yaml`): read, expanded to one job per log,
every name, path and threshold checked before any job runs (exit 2 naming the key)."""

from __future__ import annotations

import glob
import unicodedata
from pathlib import Path
from typing import Any

from loctool.pipeline.errors import ConfigError
from loctool.pipeline.thresholds import METRICS, check_unscoped, parse_thresholds, rules_for

from .config import read_yaml

_JOB_KEYS = {"name", "command", "log", "logs", "args", "config", "set", "thresholds"}
_NAME_BYTES = 200                  # a job's NAME.key and temporary folder stay under 255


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
