"""`loctool info LOG` and `loctool ingest LOG -o DATASET`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import click
from loctool.formats.dataset import ingest_log, read_dataset
from loctool.formats.logs import ReadOptions, open_log
from loctool.formats.scratch import scratch_dir
from loctool.pipeline.stages import IngestStage

from .common import echo, progress, resolve_config, run_folder, stage_options


def _opts(cfg: IngestStage, ground_truth: Path | None = None) -> ReadOptions:
    return ReadOptions(ingest=cfg.ingest, robot=cfg.robot, ground_truth=ground_truth)


def _total(path: Path, opts: ReadOptions) -> int:
    reader = open_log(path, opts)
    try:
        return sum(i.count or 0 for i in reader.topics().values())
    finally:
        reader.close()


def _report(path: Path, opts: ReadOptions) -> dict[str, Any]:
    tmp = scratch_dir("info")
    try:
        reader = open_log(path, opts)
        try:
            topics = reader.topics()
            with progress("reading", sum(i.count or 0 for i in topics.values())) as bar:
                from loctool.formats.dataset import _ingest

                res = _ingest(reader, path, tmp, opts, bar, all_topics=True)
            stats = getattr(reader, "log_stats", {})
        finally:
            reader.close()
        ds = read_dataset(tmp, res.manifest)
        rows = []
        for name, info in topics.items():
            s = ds.streams.get(name)
            first = last = None
            n = info.count
            if s is not None and len(s):
                first, last = int(s.stamps[0]), int(s.stamps[-1])
            elif name in stats:
                first, last = stats[name][1], stats[name][2]
            if n is None and name in stats:
                n = stats[name][0]
            dur = (last - first) * 1e-9 if first is not None and last is not None else None
            rate = (n - 1) / dur if n and n > 1 and dur else None
            rows.append({"topic": name, "type": info.msgtype, "count": n,
                         "rate_hz": None if rate is None else round(rate, 3),
                         "first_stamp_ns": first, "last_stamp_ns": last,
                         "duration_s": None if dur is None else round(dur, 6),
                         "stream": ds.streams[name].kind if name in ds.streams else None})
        return {"log": str(path), "kind": reader.kind, "topics": rows,
                "selected": dict(ds.selected), "frames": list(ds.frames),
                "static_transforms": res.manifest.get("static_transforms", []),
                "skipped": res.manifest["skipped"], "undecodable": res.manifest["undecodable"],
                "findings": [str(f) for f in res.findings]}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _fmt_stamp(ns: int | None) -> str:
    return "-" if ns is None else f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON.")
@click.option("--config", "configs", multiple=True, type=click.Path(dir_okay=False,
              path_type=Path), help="YAML config file (topics, joints); repeatable.")
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
              help="Override one config value; repeatable.")
@click.option("--strict", is_flag=True, help="A truncated or partly unreadable log is an error.")
def info(log_path: Path, as_json: bool, configs, overrides, strict: bool) -> None:
    """Topics, types, counts, rates and validation findings of LOG."""
    cfg = resolve_config(IngestStage, configs, overrides + (("ingest.strict=true",) if strict
                                                             else ()))
    rep = _report(log_path, _opts(cfg))
    if as_json:
        click.echo(json.dumps(rep, indent=2))
        return
    echo(f"{rep['log']}  ({rep['kind']})")
    w = max([len(r["topic"]) for r in rep["topics"]] + [5])
    tw = max([len(r["type"]) for r in rep["topics"]] + [4])
    echo(f"{'topic':<{w}}  {'type':<{tw}}  {'count':>7}  {'rate Hz':>8}  "
         f"{'first stamp s':>20}  {'duration s':>10}  stream")
    for r in rep["topics"]:
        rate = "-" if r["rate_hz"] is None else f"{r['rate_hz']:.2f}"
        dur = "-" if r["duration_s"] is None else f"{r['duration_s']:.2f}"
        count = "-" if r["count"] is None else str(r["count"])
        echo(f"{r['topic']:<{w}}  {r['type']:<{tw}}  {count:>7}  {rate:>8}  "
             f"{_fmt_stamp(r['first_stamp_ns']):>20}  {dur:>10}  {r['stream'] or ''}")
    if rep["selected"]:
        echo("streams: " + ", ".join(f"{k}={v}" for k, v in rep["selected"].items()))
    for f in rep["findings"]:
        echo(f"  {f}")


@click.command()
@click.argument("log_path", metavar="LOG", type=click.Path(path_type=Path))
@click.option("--strict", is_flag=True, help="A truncated or partly unreadable log is an error.")
@click.option("--ground-truth", "ground_truth", type=click.Path(exists=True, dir_okay=False,
              path_type=Path), help="TUM trajectory file to use as the ground-truth stream.")
@stage_options
def ingest(log_path: Path, strict: bool, ground_truth: Path | None, configs, overrides, out,
           seed, force) -> None:
    """Normalise LOG into a dataset folder of memory-mappable .npy streams."""
    cfg = resolve_config(IngestStage, configs, overrides + (("ingest.strict=true",) if strict
                                                             else ()))
    opts = _opts(cfg, ground_truth)
    inputs = [log_path] + ([ground_truth] if ground_truth else [])
    with run_folder(out, "ingest", cfg, inputs=inputs, seed=seed, force=force) as rf:
        total = _total(log_path, opts)
        with progress("ingesting", total) as bar:
            res = ingest_log(log_path, rf.tmp, opts, bar)
        m = res.manifest
        m["source"]["sha256"] = rf._inputs[0]["sha256"]
        import yaml

        (rf.tmp / "manifest.yaml").write_text(yaml.safe_dump(m, sort_keys=False))
        rf.metrics.update(
            streams={t: s["count"] for t, s in m["streams"].items()},
            selected=m["selected"], findings=len(res.findings),
            skipped_messages=sum(m["skipped"].values()),
            undecodable_messages=sum(m["undecodable"].values()))
        for f in res.findings:
            rf_log_warning(f)
    echo(f"ingested {log_path} into {out}: " + ", ".join(
        f"{t} {s['count']}" for t, s in m["streams"].items()))


def rf_log_warning(f: Any) -> None:
    from .common import log

    (log.warning if f.severity in ("warning", "error") else log.info)("%s", f)
