"""Shared fixtures: run the CLI in-process, locate the shared public data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import Phase, settings

from loctool.cli.main import run

# `make mutate` (tools/mutate.py): a failing example is enough to kill a mutant; shrinking
# it to the smallest one would take most of the run's time
settings.register_profile("mutate", phases=(Phase.explicit, Phase.reuse, Phase.generate))
if os.environ.get("LOCTOOL_MUTATE"):
    settings.load_profile("mutate")

REPO = Path(__file__).resolve().parents[1]


class CliResult:
    def __init__(self, code: int, out: str, err: str):
        self.code, self.out, self.err = code, out, err

    def __repr__(self) -> str:
        return f"CliResult(code={self.code}, out={self.out[-400:]!r}, err={self.err[-400:]!r})"


@pytest.fixture
def loctool(capsys):
    """Call ``loctool(*args)`` → CliResult with exit code, stdout and stderr."""

    def call(*args: str) -> CliResult:
        capsys.readouterr()
        code = run([str(a) for a in args])
        cap = capsys.readouterr()
        return CliResult(code, cap.out, cap.err)

    return call


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared public data set (LOCTOOL_DATA), or skip with the reason."""
    env = os.environ.get("LOCTOOL_DATA")
    if not env:
        pytest.skip("LOCTOOL_DATA is not set (CI sets it to ../shared/data)")
    path = Path(env)
    if not path.is_absolute():
        path = (REPO / path).resolve()
    if not path.is_dir():
        pytest.skip(f"LOCTOOL_DATA={env} is not a folder")
    return path


@pytest.fixture(scope="session")
def office720(tmp_path_factory) -> Path:
    """One simulated office run with a 720-beam laser (beacons well resolved), shared by the
    beacon tests: the folder holding world.yaml and run_000/log.mcap."""
    sim = tmp_path_factory.mktemp("office720") / "sim"
    code = run(["-q", "simulate", "office", "-o", str(sim), "--set", "simulate.runs=1",
                "--set", "simulate.laser.beams=720", "--set", "simulate.imu.rate_hz=10"])
    assert code == 0
    return sim


def pytest_collection_modifyitems(config, items):
    """Tests that read the shared public data are marked ``data`` (run them alone with
    ``pytest -m data``); those that take seconds are marked ``slow`` in their files."""
    for item in items:
        if "shared_data" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.data)


class ProgressLog:
    """A Progress that records every bar: label, total, the units ticked, the counters; and
    every tick as it came, (label, total, n, counters)."""

    def __init__(self) -> None:
        self.bars: list[dict] = []
        self.ticks: list[tuple] = []

    def __call__(self, label: str, total: int | None = None):
        import contextlib

        bar = {"label": label, "total": total, "done": 0, "counters": {}}
        self.bars.append(bar)

        def tick(n: int = 1, **counters) -> None:
            bar["done"] += n
            bar["counters"].update(counters)
            self.ticks.append((label, total, n, counters))

        return contextlib.nullcontext(tick)


@pytest.fixture
def progress_log() -> ProgressLog:
    """A recording Progress to pass to a runner: its bars must reach their totals."""
    return ProgressLog()
