"""Unit tests of pipeline/mcl.py against independent yardsticks (the office runs are in
test_multihyp.py)."""

from __future__ import annotations
