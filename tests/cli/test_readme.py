"""The README's Python examples run verbatim (in a folder holding the bundled samples and a
`run.mcap`, the name the first example reads)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BLOCKS = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), re.S)


def test_the_readme_has_python_examples():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("k", range(len(BLOCKS)))
def test_readme_example_runs(tmp_path, k):
    shutil.copy(REPO / "samples/office/run_000/log.mcap", tmp_path / "run.mcap")
    (tmp_path / "samples").symlink_to(REPO / "samples")
    r = subprocess.run([sys.executable, "-c", BLOCKS[k]], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
