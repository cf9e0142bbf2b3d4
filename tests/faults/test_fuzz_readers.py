"""Fuzzing every reader: a sample of each log kind, cut at a random offset and with random
bits flipped, must give `loctool info` and `loctool ingest` exit 0 or 1, at most one stderr
line per finding, no traceback or internal error, no temporary folder left behind, and an
untouched input. The long run (hundreds of cases per kind) is benchmarks/fuzz_readers.py."""

from __future__ import annotations

import bz2
import contextlib
import gzip
import hashlib
import io
import json
import random
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loctool.cli.main import run
from tests.logs_helpers import TINY_WORLD, write_carmen

KINDS = ["mcap", "ros1", "ros2", "ros2-mcap", "carmen", "carmen-bz2", "carmen-gz", "dataset"]
# a short run with few beams: each example reads a log of a few hundred messages
_SIM = ["--set", "simulate.laser.beams=30", "--set", "simulate.imu.rate_hz=20",
        "--set", "simulate.odometry_rate_hz=10", "--set", "simulate.ground_truth_rate_hz=10"]


def make_samples(folder: Path) -> dict[str, Path]:
    """One small log of every kind the readers take, written by the libraries' writers."""
    folder.mkdir(parents=True, exist_ok=True)
    scenario = folder / "short.yaml"
    scenario.write_text(yaml.safe_dump({"world": TINY_WORLD, "runs": [
        {"start": [0, 0, 0], "waypoints": [[0.8, 0]]}]}))
    out: dict[str, Path] = {}
    for fmt, name in (("mcap", "log.mcap"), ("ros1", "log.bag"), ("ros2", "log"),
                      ("ros2-mcap", "log")):
        sim = folder / f"sim_{fmt}"
        assert run(["-q", "simulate", str(scenario), "-o", str(sim), "--format", fmt,
                    *_SIM]) == 0
        out[fmt] = sim / "run_000" / name
    plain = folder / "log.clf"
    write_carmen(plain, n=30)
    out["carmen"] = plain
    out["carmen-bz2"] = folder / "log.clf.bz2"
    out["carmen-bz2"].write_bytes(bz2.compress(plain.read_bytes()))
    out["carmen-gz"] = folder / "log.clf.gz"
    out["carmen-gz"].write_bytes(gzip.compress(plain.read_bytes()))
    out["dataset"] = folder / "dataset"
    assert run(["-q", "ingest", str(out["mcap"]), "-o", str(out["dataset"])]) == 0
    return out


@dataclass
class Damage:
    """Which file of the sample, where to cut it (a fraction of its size, None: not cut)
    and which bits to flip (fraction of the size, bit)."""

    file: int
    cut: float | None
    flips: list[tuple[float, int]]


def damage_strategy() -> st.SearchStrategy[Damage]:
    """Damages as hypothesis draws them."""
    frac = st.floats(0.0, 1.0, allow_nan=False, exclude_max=True)
    return st.builds(Damage, st.integers(0, 1000), st.none() | frac,
                     st.lists(st.tuples(frac, st.integers(0, 7)), max_size=6))


def random_damage(rng: random.Random) -> Damage:
    """A damage drawn from a seeded generator (the long run)."""
    return Damage(rng.randrange(1001), rng.random() if rng.random() < 0.5 else None,
                  [(rng.random(), rng.randrange(8)) for _ in range(rng.randrange(7))])


def _files(path: Path) -> list[Path]:
    return [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    for p in _files(path):
        h.update(str(p).encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _call(args: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = run([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def check_damaged(sample: Path, damage: Damage, work: Path) -> list[str]:
    """Damage a copy of ``sample`` in ``work``, run info and ingest on it; the broken
    promises (empty: all held)."""
    log = work / sample.name
    if sample.is_dir():
        shutil.copytree(sample, log)
    else:
        shutil.copy(sample, log)
    target = _files(log)[damage.file % len(_files(log))]
    data = bytearray(target.read_bytes())
    if damage.cut is not None:
        del data[int(damage.cut * len(data)):]
    for where, bit in damage.flips:
        if data:
            data[int(where * len(data))] ^= 1 << bit
    target.write_bytes(bytes(data))
    before = _digest(log)
    system_tmp = work / "system_tmp"
    system_tmp.mkdir()
    saved, tempfile.tempdir = tempfile.tempdir, str(system_tmp)
    broken: list[str] = []
    try:
        code, out, err = _call(["info", "--json", log])
        findings = len(json.loads(out)["findings"]) if code == 0 else 0
        broken += _check("info", code, err, findings)
        dest = work / "out" / "ds"
        code, _, err = _call(["ingest", log, "-o", dest])
        if code == 0:
            findings = len(yaml.safe_load((dest / "manifest.yaml").read_text())["findings"])
        broken += _check("ingest", code, err, findings)
        left = [p.name for p in (work / "out").iterdir() if p.is_dir() and p != dest] \
            if (work / "out").exists() else []
        if left:
            broken.append(f"ingest left {left} beside -o")
    finally:
        tempfile.tempdir = saved
    if any(system_tmp.iterdir()):
        broken.append(f"left {[p.name for p in system_tmp.iterdir()]} in the temp dir")
    if _digest(log) != before:
        broken.append("the input changed")
    return broken


def _check(cmd: str, code: int, err: str, findings: int) -> list[str]:
    lines = err.strip().splitlines()
    out = []
    if code not in (0, 1):
        out.append(f"{cmd} exit {code}")
    if "Traceback" in err or "internal error" in err:
        out.append(f"{cmd}: {err.strip()[-300:]}")
    if code == 1 and len(lines) != 1:
        out.append(f"{cmd}: {len(lines)} stderr lines for one error: {err[-300:]}")
    if code == 0 and len(lines) > findings:
        out.append(f"{cmd}: {len(lines)} stderr lines for {findings} finding(s): {err[-300:]}")
    return out


@pytest.fixture(scope="session")
def samples(tmp_path_factory) -> dict[str, Path]:
    return make_samples(tmp_path_factory.mktemp("fuzz_samples"))


@pytest.mark.parametrize("kind", KINDS)
@settings(max_examples=15, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture,
                                 HealthCheck.too_slow])
@given(damage=damage_strategy())
def test_damaged_log_keeps_every_promise(samples, tmp_path, kind, damage):
    work = Path(tempfile.mkdtemp(dir=tmp_path))
    try:
        assert check_damaged(samples[kind], damage, work) == []
    finally:
        shutil.rmtree(work, ignore_errors=True)
