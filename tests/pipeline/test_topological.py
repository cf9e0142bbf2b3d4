"""The chapter's topological Markov example (Dervish), reproduced number for number."""

from __future__ import annotations

import pytest

from loctool.pipeline.topological import Node, node_likelihood, progress, side_likelihood


def test_perception_table_is_the_chapters():
    assert side_likelihood("nothing", {"wall": 1.0}) == pytest.approx(0.70)
    assert side_likelihood("open_hallway", {"open_hallway": 1.0}) == pytest.approx(0.90)
    assert side_likelihood("open_door", {"open_hallway": 1.0}) == pytest.approx(0.10)
    # a door closed with probability 0.6: 0.6 * 0.4 + 0.4 * 0.05 of seeing nothing
    assert side_likelihood("nothing", {"closed_door": 0.6, "open_door": 0.4}) == \
        pytest.approx(0.26)


def test_perception_table_is_kept_verbatim():
    """The chapter's table as printed (Markov Localization: Case Study 1 - Topological Map
    (2), p(percept | type)), cell by cell; its open-door and open-hallway columns sum to
    0.951 and 1.001, the others to 1 (kept, not renormalised, for the worked example)."""
    from loctool.pipeline.topological import CHAPTER_TABLE, PERCEPTS, TYPES, TopoConfig

    printed = {   # columns: wall, closed door, open door, open hallway, foyer
        "nothing": (0.70, 0.40, 0.05, 0.001, 0.30),
        "closed_door": (0.30, 0.60, 0, 0, 0.05),
        "open_door": (0, 0, 0.90, 0.10, 0.15),
        "open_hallway": (0, 0, 0.001, 0.90, 0.50),
    }
    columns = ("wall", "closed_door", "open_door", "open_hallway", "foyer")
    assert sorted(PERCEPTS) == sorted(printed) and sorted(TYPES) == sorted(columns)
    assert CHAPTER_TABLE.shape == (4, 5)
    for percept, row in printed.items():
        for kind, value in zip(columns, row):
            assert CHAPTER_TABLE[PERCEPTS.index(percept), TYPES.index(kind)] == value, \
                (percept, kind)
    sums = dict(zip(TYPES, CHAPTER_TABLE.sum(axis=0)))
    assert sums == pytest.approx({"wall": 1.0, "closed_door": 1.0, "open_door": 0.951,
                                  "open_hallway": 1.001, "foyer": 1.0}, abs=1e-12)
    assert TopoConfig().perception_table == tuple(map(tuple, CHAPTER_TABLE.tolist()))


def test_worked_example_node_4():
    """From p(2-3) = 0.2, passing node 3 without a percept and seeing an open hallway on the
    left and an open door on the right at node 4:
    0.2 × [0.6×0.4 + 0.4×0.05] × 0.7 × [0.9×0.1] ≈ 0.0033."""
    node3 = Node("3", left={"closed_door": 0.6, "open_door": 0.4}, right={"wall": 1.0})
    node4 = Node("4", left={"open_hallway": 1.0}, right={"open_hallway": 1.0})
    p4 = progress(0.2, [node3], node4, ("open_hallway", "open_door"))
    assert p4 == pytest.approx(0.2 * (0.6 * 0.4 + 0.4 * 0.05) * 0.7 * (0.9 * 0.1))
    assert round(p4, 4) == 0.0033
    # the door seen at node 3 would eliminate the paths that predict nothing there
    assert node_likelihood(("open_door", "nothing"), Node("w", {"wall": 1.0},
                                                           {"wall": 1.0})) == 0.0


def test_side_probabilities_must_sum_to_one():
    with pytest.raises(ValueError, match="sum to"):
        side_likelihood("nothing", {"closed_door": 0.6})
