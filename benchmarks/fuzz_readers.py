"""The long fuzzing run of the log readers (not part of the test suite).

For every reader kind (MCAP, ROS 1 bag, ROS 2 sqlite3 and mcap bags, CARMEN plain/bz2/gz, a
dataset folder) a small sample is cut at random offsets and has random bits flipped, then
`loctool info` and `loctool ingest` run on it; each case must keep every promise of
tests/faults/test_fuzz_readers.py (exit 0 or 1, one stderr line per finding at most, no
traceback, no internal error, no temporary folder left, the input untouched).

Prints how many cases ran and how many held, per kind, and the first broken ones.
Usage: python benchmarks/fuzz_readers.py [CASES_PER_KIND=300] [SEED=0]
"""

from __future__ import annotations

import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.faults.test_fuzz_readers import KINDS, check_damaged, make_samples, random_damage


def main() -> int:
    cases = int(sys.argv[1]) if len(sys.argv) > 1 else 300
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    tmp = Path(tempfile.mkdtemp(prefix="loctool-bench-fuzz-"))
    failures = 0
    try:
        samples = make_samples(tmp / "samples")
        for kind in KINDS:
            rng = random.Random(f"{seed}:{kind}")
            held, first = 0, []
            t = time.perf_counter()
            for i in range(cases):
                damage = random_damage(rng)
                work = Path(tempfile.mkdtemp(dir=tmp))
                try:
                    broken = check_damaged(samples[kind], damage, work)
                finally:
                    shutil.rmtree(work, ignore_errors=True)
                if broken:
                    first.append((i, damage, broken))
                else:
                    held += 1
            failures += cases - held
            print(f"{kind:<11} {cases} cases, {held} held, {cases - held} broken "
                  f"({time.perf_counter() - t:.1f} s)", flush=True)
            for i, damage, broken in first[:3]:
                print(f"    case {i}: {damage}: {'; '.join(broken)[:400]}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"total: {cases * len(KINDS)} cases, {cases * len(KINDS) - failures} held")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
