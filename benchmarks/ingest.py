"""Ingest speed against the bare readers, and ingest memory against log length.

Prints, on simulated logs of > 100,000 messages:
- `loctool ingest` time / bare `mcap` iteration (`make_reader(f).iter_messages()`, default
  options) of the same MCAP file: target <= 1.5;
- the same for a ROS 1 bag against rosbags' bare `Reader.messages()`;
- peak RSS of `loctool ingest` on a log and on one 10x longer: target growth < 20%.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml
from mcap.reader import make_reader
from rosbags.rosbag1 import Reader as Ros1BagReader

from loctool.cli.main import run
from loctool.formats.logs import open_log

sys.path.insert(0, str(Path(__file__).parent))
from _common import side_by_side

RATES = ["--set", "simulate.imu.rate_hz=200", "--set", "simulate.odometry_rate_hz=100",
         "--set", "simulate.ground_truth_rate_hz=100"]
LOOP = [[18.5, 1.5], [18.5, 10.5], [1.5, 10.5], [1.5, 1.5]]


def scenario(tmp: Path, laps: int) -> Path:
    """The office world with a route of ``laps`` loops of the ring corridor."""
    world = tmp / "office" / "world.yaml"
    if not world.exists():
        assert run(["-q", "simulate", "office", "-o", str(tmp / "office"),
                    "--set", "simulate.runs=1", "--set", "simulate.laser.beams=8"]) == 0
    p = tmp / f"laps{laps}.yaml"
    p.write_text(yaml.safe_dump({"world": str(world), "runs": [
        {"start": [1.5, 1.5, 0.0], "waypoints": LOOP * laps}]}))
    return p


def simulate(tmp: Path, laps: int, fmt: str) -> Path:
    out = tmp / f"sim_{laps}_{fmt}"
    if not out.exists():
        assert run(["-q", "simulate", str(scenario(tmp, laps)), "-o", str(out), "--format", fmt,
                    *RATES]) == 0
    return out / "run_000" / ("log.mcap" if fmt == "mcap" else "log.bag")


def count(path: Path) -> int:
    """Messages in a log, from its summary or index."""
    with open_log(path) as reader:
        return sum(i.count or 0 for i in reader.topics().values())


def ingest_once(log: Path, tmp: Path) -> None:
    out = tmp / "ingest_out"
    assert run(["-q", "ingest", str(log), "-o", str(out), "--force"]) == 0


def bare_mcap(log: Path) -> None:
    """Every message of an MCAP through mcap's own reader, default options."""
    with open(log, "rb") as f:
        for _ in make_reader(f).iter_messages():
            pass


def bare_ros1(log: Path) -> None:
    """Every message of a ROS 1 bag through rosbags' own reader."""
    with Ros1BagReader(log) as r:
        for _ in r.messages():
            pass


def peak_rss_mb(log: Path, tmp: Path) -> float:
    # VmHWM is this process's own high-water mark; ru_maxrss would carry the parent's
    # pre-fork peak across exec on Linux
    code = ("import re, sys; from loctool.cli.main import run; "
            f"rc = run(['-q', 'ingest', {str(log)!r}, '-o', {str(tmp / 'rss_out')!r}, "
            "'--force']); s = open('/proc/self/status').read(); "
            "print(re.search(r'VmHWM:\\s+(\\d+)', s).group(1)); sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="loctool-bench-ingest-"))
    try:
        log = simulate(tmp, 2, "mcap")
        n = count(log)
        t_ing, t_bare, ratio = side_by_side(lambda: ingest_once(log, tmp),
                                            lambda: bare_mcap(log))
        print(f"ingest MCAP: {n} messages, {log.stat().st_size / 1e6:.0f} MB: loctool ingest "
              f"{t_ing:.3f} s, bare mcap iter_messages {t_bare:.3f} s, ratio {ratio:.2f} "
              "(target <= 1.5)")
        bag = simulate(tmp, 2, "ros1")
        t_ing, t_bare, ratio = side_by_side(lambda: ingest_once(bag, tmp),
                                            lambda: bare_ros1(bag))
        print(f"ingest ROS 1: {count(bag)} messages: loctool ingest {t_ing:.3f} s, bare rosbags "
              f"Reader.messages() {t_bare:.3f} s, ratio {ratio:.2f}")
        short, long_ = simulate(tmp, 1, "mcap"), simulate(tmp, 10, "mcap")
        a, b = peak_rss_mb(short, tmp), peak_rss_mb(long_, tmp)
        print(f"ingest peak RSS: {count(short)} messages {a:.0f} MB, {count(long_)} messages "
              f"{b:.0f} MB, growth {100 * (b / a - 1):.1f}% for a log "
              f"{count(long_) / count(short):.1f}x longer (target < 20%)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
