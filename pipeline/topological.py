"""Markov localization on a topological map (the chapter's Dervish case study).

A node's sides each show a feature type — wall, closed door, open door, open hallway, foyer —
or a distribution over types when the feature's state is uncertain (a door closed with
probability 0.6). The perception model p(i|n) is the chapter's table of percepts given types.
Belief moves along edges with the chapter's rule: reaching node n from n' through the nodes
between them costs, at each node passed, the probability of having perceived nothing there,
and at n the probability of the percept made:

    p(n_t | n'_{t−i}, i_t) = p(i_t | n_t) · p(∅ | n_{t−1}) · … · p(∅ | n_{t−i+1}).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

TYPES = ("wall", "closed_door", "open_door", "open_hallway", "foyer")
PERCEPTS = ("nothing", "closed_door", "open_door", "open_hallway")

#: p(percept | type): the chapter's table (rows: percepts, columns: types)
CHAPTER_TABLE = np.array([
    [0.70, 0.40, 0.05, 0.001, 0.30],   # nothing detected
    [0.30, 0.60, 0.00, 0.000, 0.05],   # closed door detected
    [0.00, 0.00, 0.90, 0.100, 0.15],   # open door detected
    [0.00, 0.00, 0.001, 0.90, 0.50],   # open hallway detected
])

Side = Mapping[str, float]  # type -> probability


@dataclass(frozen=True)
class Node:
    """A topological node: what its left and right sides show (distributions over types)."""

    name: str
    left: Side
    right: Side


def side_likelihood(percept: str, side: Side, table: F64 = CHAPTER_TABLE) -> float:
    """p(percept | side) = Σ_type p(percept | type) p(type)."""
    i = PERCEPTS.index(percept)
    total = sum(side.values())
    if not np.isclose(total, 1.0):
        raise ValueError(f"side probabilities sum to {total}, not 1")
    return float(sum(table[i, TYPES.index(t)] * p for t, p in side.items()))


def node_likelihood(percepts: tuple[str, str], node: Node, table: F64 = CHAPTER_TABLE) -> float:
    """p((left, right) | node): both sides are perceived independently."""
    return side_likelihood(percepts[0], node.left, table) * side_likelihood(
        percepts[1], node.right, table)


def progress(belief: float, passed: Sequence[Node], target: Node, percepts: tuple[str, str],
             table: F64 = CHAPTER_TABLE) -> float:
    """Belief carried from a node or edge to ``target`` through the nodes ``passed`` without
    a percept, and the percept pair made at ``target`` (the chapter's rule)."""
    p = belief
    for n in passed:
        p *= node_likelihood(("nothing", "nothing"), n, table)
    return p * node_likelihood(percepts, target, table)
