"""Unit tests of pipeline/markov.py against independent yardsticks (the office runs are in
test_multihyp.py)."""

from __future__ import annotations
