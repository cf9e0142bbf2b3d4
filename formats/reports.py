"""Batch folders: the batch.yaml marker, the jobs' keys and results, and the reports
summary.json, summary.md (a table for a pull request), junit.xml (what CI systems show),
each written atomically (temporary file, then rename)."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from importlib.metadata import version
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape, quoteattr

import yaml

from loctool.pipeline.errors import UsageError

from .scratch import HOST

MARKER = "batch.yaml"


def _atomic_write(path: Path, text: str) -> None:
    # the temporary name is the one run folders use (.NAME.tmp-HOST-PID-RANDOM), so that
    # clear_stale removes it after a SIGKILL; O_EXCL with 0o666 honours the umask, where
    # mkstemp would make the reports private (0600)
    tmp = path.with_name(f".{path.name}.tmp-{HOST}-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:              # a full disk or an interrupt leaves no partial file
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def is_batch_folder(out: Path) -> bool:
    """A folder loctool batch wrote: its batch.yaml marker, or (earlier versions, which
    wrote none) summary.json beside jobs/."""
    marker = Path(out) / MARKER
    if marker.exists():
        try:
            doc = yaml.safe_load(marker.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return False
        return isinstance(doc, dict) and "loctool_batch" in doc
    return (Path(out) / "summary.json").is_file() and (Path(out) / "jobs").is_dir()


def check_batch_out(out: Path) -> None:
    """Refuse (exit 2) an -o that is a file, or a non-empty folder that is not a batch's."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"batch output {out} exists and is not a folder; choose another -o")
    if out.is_dir() and any(out.iterdir()) and not is_batch_folder(out):
        raise UsageError(f"batch output {out} is a non-empty folder that loctool batch did "
                         f"not write (it has no {MARKER}); choose a new or empty -o")


def write_marker(out: Path, manifest: Path) -> None:
    """OUT/batch.yaml, written before any job runs, so that a batch killed half-way is
    still recognised as one (and resumed) by the next run."""
    doc = {"loctool_batch": 1, "loctool_version": version("loctool"),
           "manifest": str(Path(manifest).resolve())}
    _atomic_write(Path(out) / MARKER, yaml.safe_dump(doc, sort_keys=False))


def read_key(path: Path) -> str | None:
    """A job's key file (OUT/jobs/NAME.key), or None when missing or unreadable."""
    try:
        return Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):
        return None


def write_key(path: Path, key: str) -> None:
    """A completed job's key, atomically (a kill mid-write leaves no partial key)."""
    _atomic_write(Path(path), key + "\n")


def read_run_result(folder: Path) -> tuple[dict[str, Any] | None, list[str] | None]:
    """A job's run folder: its metrics.json and run.yaml's command line, each None when
    missing or damaged (a symlink is not a job's own folder: both None)."""
    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return None, None
    try:
        metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        metrics = None
    try:
        run = yaml.safe_load((folder / "run.yaml").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        run = None
    argv = run.get("command_line") if isinstance(run, dict) else None
    return (metrics if isinstance(metrics, dict) else None,
            [str(a) for a in argv] if isinstance(argv, list) else None)


def run_stamp(folder: Path) -> tuple[int, int] | None:
    """Which run.yaml a run folder holds (inode, mtime), to tell a new run from an old one;
    None without one."""
    try:
        st = (Path(folder) / "run.yaml").stat()
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


def _own_folder(out: Path, row: dict) -> dict:
    """A passed row whose folder is not OUT/jobs/NAME is reported failed: a report never
    vouches for results that are not the job's own."""
    if row["status"] not in ("passed", "resumed"):
        return row
    folder = Path(row.get("folder") or "")
    if folder.parent.resolve() == (out / "jobs").resolve() and folder.name == row["name"]:
        return row
    return {**row, "status": "failed", "error": f"its folder {folder} is not "
            f"{out / 'jobs' / row['name']}"}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def write_reports(out: Path, rows: list[dict], metric_names: list[str]) -> list[dict]:
    """rows: one per job with name, log, command, status (passed, failed, missed,
    resumed), exit_code, error, seconds, metrics {name: value}, misses [text], folder.
    Returns the rows as reported."""
    out = Path(out)
    rows = [_own_folder(out, r) for r in rows]
    failed = [r["name"] for r in rows if r["status"] in ("failed", "missed")]
    summary = {"jobs": rows, "total": len(rows), "failed": failed,
               "passed": sum(r["status"] in ("passed", "resumed") for r in rows)}
    _atomic_write(out / "summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
    head = ["job", "status"] + metric_names + ["time s", "why"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        mark = {"passed": "✅ passed", "resumed": "✅ resumed", "missed": "❌ threshold",
                "failed": "❌ failed"}[r["status"]]
        why = "; ".join(r.get("misses") or ([r["error"]] if r.get("error") else []))
        lines.append("| " + " | ".join([r["name"], mark] + [_fmt(r["metrics"].get(m))
                                        for m in metric_names]
                                       + [_fmt(r.get("seconds")), why.replace("|", "/")])
                     + " |")
    text = (f"**{summary['passed']} of {len(rows)} jobs passed**"
            + (f"; failing: {', '.join(failed)}" if failed else "") + "\n\n"
            + "\n".join(lines) + "\n")
    _atomic_write(out / "summary.md", text)
    cases = []
    for r in rows:
        attrs = (f"name={quoteattr(r['name'])} classname={quoteattr('loctool.' + r['command'])}"
                 f" time=\"{float(r.get('seconds') or 0.0):.3f}\"")
        if r["status"] == "failed":
            body = (f"<error message={quoteattr(r.get('error') or 'failed')} type=\"error\">"
                    f"{escape(r.get('error') or '')}</error>")
        elif r["status"] == "missed":
            msg = "; ".join(r["misses"])
            body = f"<failure message={quoteattr(msg)} type=\"threshold\">{escape(msg)}</failure>"
        else:
            body = ""
        cases.append(f"  <testcase {attrs}>{body}</testcase>")
    n_fail = sum(r["status"] == "missed" for r in rows)
    n_err = sum(r["status"] == "failed" for r in rows)
    xml = ("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n"
           f"<testsuite name=\"loctool batch\" tests=\"{len(rows)}\" failures=\"{n_fail}\" "
           f"errors=\"{n_err}\">\n" + "\n".join(cases) + "\n</testsuite>\n")
    _atomic_write(out / "junit.xml", xml)
    return rows
