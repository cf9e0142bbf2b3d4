"""Batch reports: summary.json, summary.md (a table for a pull request), junit.xml (what CI
systems show), written atomically (temporary file, then rename)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def write_reports(out: Path, rows: list[dict], metric_names: list[str]) -> None:
    """rows: one per job with name, log, command, status (passed, failed, missed,
    resumed), exit_code, error, seconds, metrics {name: value}, misses [text]."""
    out = Path(out)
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
