"""The chapter's topological Markov example (Dervish), reproduced number for number."""

from __future__ import annotations

import numpy as np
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


def _side(*pieces, step=0.05):
    """Points of one side, (x along the robot, |y| across), from pieces (x0, x1, y)."""
    xs, ys = [], []
    for x0, x1, y in pieces:
        x = np.arange(x0, x1 + 1e-9, step)
        xs.append(x)
        ys.append(np.full(x.size, y))
    return np.concatenate(xs), np.concatenate(ys)


@pytest.mark.parametrize("pieces, open_x, want", [
    ([(-3, 3, 1.0)], [], "nothing"),                                  # a plain wall
    ([(-3, -0.5, 1.0), (-0.45, 0.45, 1.15), (0.5, 3, 1.0)], [], "closed_door"),  # 15 cm
    ([(-3, -0.5, 1.0), (0.5, 3, 1.0)], [-0.3, 0.0, 0.3], "open_door"),  # 1 m, no return
    ([(-3, -0.5, 1.0), (-0.4, 0.4, 3.0), (0.5, 3, 1.0)], [], "open_door"),  # a room behind
    ([(-3, -1.0, 1.0), (1.0, 3, 1.0)], [-0.3, 0.0, 0.3], "open_hallway"),  # 2 m wide
    ([(-3, -0.5, 1.0)], [-0.3, 0.3], "open_hallway"),   # the wall ends: no edge ahead
    # a far wall 0.6 m behind a 2 m opening is not the opening's edge
    ([(-3, -1.0, 1.0), (-0.9, 0.9, 1.6), (1.0, 3, 1.0)], [], "open_hallway"),
    ([(0.8, 3, 1.0)], [-0.3, 0.3], "open_hallway"),     # nor behind
    ([], [], "nothing"),
    # a cabinet ahead (0.7 m) and the wall behind (1 m): the wall is the farther one
    ([(-3, -0.5, 1.0), (-0.45, 0.45, 1.0), (0.8, 3, 0.7)], [], "nothing"),
    # three points are enough for the wall's distance
    ([(1.0, 1.1, 1.0), (-0.45, 0.45, 1.2)], [], "closed_door"),
    ([(1.0, 1.05, 1.0), (-0.45, 0.45, 1.2)], [], "nothing"),  # two are not
    ([(-3, -0.8, 1.0), (0.8, 3, 1.0), (0.0, 0.0, 1.2)], [], "closed_door"),  # one point
    # half the window open: its points and its no-return beams count alike
    ([(-3, -0.5, 1.0), (-0.45, -0.05, 1.5), (0.5, 3, 1.0)],
     [0.05, 0.15, 0.25, 0.35, 0.4, 0.1, 0.2, 0.3, 0.45], "open_door"),
    # the wall's distance known, but nothing in the window at all
    ([(-3, -0.8, 1.0), (0.8, 3, 1.0)], [], "nothing"),
    # the reference range's ends (0.8 and 3 m) and the window's (0.45 m) belong to them
    ([(0.8, 0.8, 1.0)] * 3 + [(-0.45, 0.45, 1.2)], [], "closed_door"),
    ([(3.0, 3.0, 1.0)] * 3 + [(-0.45, 0.45, 1.2)], [], "closed_door"),
    ([(0.8, 3, 1.0), (0.45, 0.45, 1.2), (-0.45, -0.45, 1.2)], [], "closed_door"),
    ([(0.8, 3, 1.0)], [0.45, -0.45], "open_hallway"),
    # a wall beyond 3 m ahead (farther from the robot) is not the side wall's distance
    ([(-0.45, 0.45, 1.2), (0.8, 3, 1.0), (3.05, 9, 1.6)], [], "closed_door"),
    # a wall point exactly abeam (x = 0) is neither the opening's edge behind nor ahead
    ([(-3, -1, 1.0), (1, 3, 1.0), (-0.4, 0.4, 3.0), (0.0, 0.0, 1.0)], [], "open_hallway"),
    # an opening exactly hallway_width (1.5 m) wide is a hallway
    ([(-3, -1, 1.0), (1, 3, 1.0), (-0.75, -0.75, 1.0), (0.75, 0.75, 1.0), (-0.4, 0.4, 3.0)],
     [], "open_hallway"),
])
def test_percept_of_one_side(pieces, open_x, want):
    """_percept_side on hand-made sides (TopoConfig's defaults: the wall's distance from
    0.8–3 m ahead and behind, a window of ±0.45 m, a recess from 5 cm a closed door, from
    40 cm an opening, from 1.5 m wide a hallway)."""
    from loctool.pipeline.topological import TopoConfig, _percept_side

    x, y = _side(*pieces) if pieces else (np.zeros(0), np.zeros(0))
    assert _percept_side(x, y, np.array(open_x, float), TopoConfig()) == want


@pytest.mark.parametrize("recess, want", [(0.25, "closed_door"), (0.5, "open_door")])
def test_percept_thresholds_hold_at_exactly_their_values(recess, want):
    """A recess of exactly recess_min (0.25 m here) is a closed door, of exactly opening_min
    (0.5 m) an opening (binary fractions, so the differences are exact)."""
    from loctool.pipeline.topological import TopoConfig, _percept_side

    x, y = _side((-3, -0.5, 1.0), (-0.45, 0.45, 1.0 + recess), (0.5, 3, 1.0))
    cfg = TopoConfig(recess_min=0.25, opening_min=0.5)
    assert _percept_side(x, y, np.zeros(0), cfg) == want


def _cast(mount, angles, segments):
    """Ranges from ``mount`` along ``angles`` (base_link) to the nearest of ``segments``
    ((x0, y0, x1, y1) in base_link), inf where none is hit: ray–segment intersection."""
    d = np.stack([np.cos(angles), np.sin(angles)], 1)
    best = np.full(angles.size, np.inf)
    for x0, y0, x1, y1 in segments:
        e = np.array([x1 - x0, y1 - y0])
        w = np.array([x0 - mount[0], y0 - mount[1]])
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[0] * (-e[1]) - w[1] * (-e[0])) / den
            u = (d[:, 0] * w[1] - d[:, 1] * w[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
        best = np.where(hit & (t < best), t, best)
    return best


def test_scan_percepts_of_doors_on_both_sides():
    """scan_percepts on two scans ray-cast from a laser at (0.2, 0.1) in a corridor with
    walls at y = ±1 m of base_link: closed doors (recesses of 0.25 and 0.3 m, 1 m wide)
    on both sides; then a plain wall on the left and, on the right, a 1 m door into a room
    whose far wall is at y = −3 m."""
    from loctool.pipeline.topological import TopoConfig, scan_percepts

    mount = (0.2, 0.1)
    a = np.linspace(-np.pi, np.pi, 1440, endpoint=False)

    def side(y, door, recess):
        sgn = np.sign(y)
        return [(-6, y, -0.5, y), (0.5, y, 6, y), (-0.5, y, -0.5, y + sgn * recess),
                (0.5, y, 0.5, y + sgn * recess), (-0.5, y + sgn * recess, 0.5,
                                                  y + sgn * recess)] if door else \
            [(-6, y, 6, y)]

    closed = side(1.0, True, 0.25) + side(-1.0, True, 0.3)
    room = side(1.0, False, 0) + side(-1.0, True, 2.0)
    r = np.stack([_cast(mount, a, closed), _cast(mount, a, room)])
    got = scan_percepts(r, np.stack([a, a]), TopoConfig(), mount)
    assert got == [("closed_door", "closed_door"), ("nothing", "open_door")]
    # a doorway from x = −0.05 to 1 m on the left with nothing behind it (no returns), seen
    # from base_link's origin: its no-return beams, placed where they cross y = 1 m, fill
    # 0.5 m of the ±0.45 m window and the wall's points 0.4 m: more than half → open
    open_left = [(-6, 1.0, -0.05, 1.0), (1.0, 1.0, 6, 1.0)] + side(-1.0, False, 0)
    got = scan_percepts(_cast((0.0, 0.0), a, open_left)[None], a[None], TopoConfig())
    assert got == [("open_door", "nothing")]


def test_scan_percepts_from_a_laser_mounted_ahead():
    """scan_percepts on a ray-cast corridor (walls at y = ±1 m of base_link, a door 1 m wide
    on the left from x = −0.45 to 0.55 m) seen by a laser mounted at (0.6, −0.3): the
    points are placed in base_link, where the door fills the window (±0.45 m)."""
    from loctool.pipeline.topological import TopoConfig, scan_percepts

    mount = (0.6, -0.3)
    a = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    dx, dy = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dy > 0, (1.0 - mount[1]) / dy, (-1.0 - mount[1]) / dy)
    hit_x = mount[0] + t * dx
    door = (dy > 0) & (hit_x > -0.45) & (hit_x < 0.55)
    r = np.where(door | (np.abs(dy) < 1e-9) | (np.abs(hit_x) > 6), np.inf, t)
    cfg = TopoConfig()
    assert scan_percepts(r[None], a[None], cfg, mount) == [("open_door", "nothing")]


def _percepts(left: str, right: str) -> list[tuple[str, str]]:
    """Per-scan percepts from two strings, one letter per scan: n nothing, c closed door,
    o open door, h open hallway."""
    name = {"n": "nothing", "c": "closed_door", "o": "open_door", "h": "open_hallway"}
    return [(name[a], name[b]) for a, b in zip(left, right)]


@pytest.mark.parametrize("left, right, moving, want", [
    # a run of 3 (min_scans) is an event at its middle; a run of 2 is not
    ("nnoooonnnn", "nnnnnnnnnn", None, [(3, ("open_door", "nothing"))]),
    ("nnoonnnnnn", "nnnnnnnnnn", None, []),
    # a run from the first scan, and one that lasts to the last
    ("ccccnnnnnn", "nnnnnnnhhh", None, [(1, ("closed_door", "nothing")),
                                        (8, ("nothing", "open_hallway"))]),
    # left and right 0.2 m or 0.5 m apart: one node (merge_distance 0.6 m); 0.7 m: two
    ("nnooonnnnnnn", "nnnnhhhnnnnn", None, [(3, ("open_door", "open_hallway"))]),
    ("nooonnnnnnnn", "nnnnnnhhhnnn", None, [(2, ("open_door", "open_hallway"))]),
    ("nooonnnnnnnnn", "nnnnnnnnhhhnn", None, [(2, ("open_door", "nothing")),
                                              (9, ("nothing", "open_hallway"))]),
    # a percept changing kind starts a new run
    ("nooocccnnn", "nnnnnnnnnn", None, [(2, ("open_door", "nothing")),
                                        (5, ("closed_door", "nothing"))]),
    # while turning (not moving) scans count as nothing
    ("nnoooonnnn", "nnnnnnnnnn", [1, 1, 1, 0, 0, 1, 1, 1, 1, 1], []),
    ("nnnoooooon", "nnnnnnnnnn", [1, 1, 1, 1, 0, 0, 0, 1, 1, 1], []),   # not even 3 of them
])
def test_percept_events(left, right, moving, want):
    """percept_events on hand-made percept sequences, the robot 0.1 m further each scan."""
    from loctool.pipeline.topological import TopoConfig, percept_events

    p = _percepts(left, right)
    dist = 0.1 * np.arange(len(p))
    mv = None if moving is None else np.array(moving, bool)
    assert percept_events(p, dist, TopoConfig(), mv) == want


def test_percept_events_of_single_scans():
    """With min_scans 1 a percept seen in one scan is an event, at that scan."""
    from loctool.pipeline.topological import TopoConfig, percept_events

    p = _percepts("nonnnhn", "nnnnnnn")
    got = percept_events(p, 0.5 * np.arange(len(p)), TopoConfig(min_scans=1))
    assert got == [(1, ("open_door", "nothing")), (5, ("open_hallway", "nothing"))]


def test_percept_events_merge_at_exactly_the_merge_distance():
    from loctool.pipeline.topological import TopoConfig, percept_events

    p = _percepts("nooonnnn", "nnnhhhnn")          # events at scans 2 and 4
    dist = 0.25 * np.arange(len(p))                 # 0.5 m apart, exactly
    cfg = TopoConfig(merge_distance=0.5)
    assert percept_events(p, dist, cfg) == [(2, ("open_door", "open_hallway"))]


def _corridor():
    """Five nodes 2 m apart along a corridor heading east, each with its own sides."""
    from loctool.pipeline.topological import TopoMap

    sides = [("open_door", "wall"), ("wall", "closed_door"), ("open_hallway", "open_hallway"),
             ("open_door", "open_door"), ("closed_door", "wall")]
    nodes = tuple(Node(f"n{i}", {a: 1.0}, {b: 1.0}) for i, (a, b) in enumerate(sides))
    edges = tuple((i, i + 1, 2.0, 0.0) for i in range(4))
    xy = np.column_stack([2.0 * np.arange(5), np.zeros(5)])
    return TopoMap(nodes, xy, np.zeros(5), edges), sides


def _seen(side):
    return "nothing" if side == "wall" else side


def test_localize_topological_along_a_corridor_and_back():
    """localize_topological: the first event's belief is the normalised likelihood of the
    percepts at each node, in either direction of travel (sides swapped going west); driving
    east past every node the most likely node is the true one from the second event on;
    after turning back, the node behind."""
    from loctool.pipeline.topological import (
        TopoConfig,
        localize_topological,
        node_accuracy,
        true_nodes,
    )

    tmap, sides = _corridor()
    east = [(_seen(a), _seen(b)) for a, b in sides]
    events = [(k, east[k]) for k in range(5)]
    # then back west to n3: its left is now on the robot's right
    events.append((5, (_seen(sides[3][1]), _seen(sides[3][0]))))
    dist = np.array([0.0, 2.0, 4.0, 6.0, 8.0, 10.0])
    yaw = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.pi])
    bel, mode = localize_topological(tmap, events, dist, yaw, TopoConfig())
    assert bel.shape == (6, 5) and mode.dtype == np.int64
    np.testing.assert_allclose(bel.sum(axis=1), 1.0)
    first = np.array([node_likelihood(east[0], n) + node_likelihood(east[0][::-1], n)
                      for n in tmap.nodes])
    np.testing.assert_allclose(bel[0], first / first.sum(), rtol=1e-12)
    assert list(mode[1:]) == [1, 2, 3, 4, 3]
    assert bel[4, 4] > 0.9 and bel[5, 3] > 0.5
    truth = true_nodes(tmap, np.array([[0.1, 0.0], [2.0, 0.2], [4.0, 0.0], [6.0, 0.0],
                                       [8.0, 0.0], [6.2, 0.0]]))
    assert list(truth) == [0, 1, 2, 3, 4, 3]
    assert true_nodes(tmap, np.array([[3.0, 0.0], [20.0, 0.0]]), within=0.5).tolist() == [-1, -1]
    acc = node_accuracy(mode, truth)
    assert acc == {"correct_share_after_3": 1.0, "correct_share": pytest.approx(
        (mode == truth).mean()), "events_at_a_node": 6}
    assert node_accuracy(mode, np.full(6, -1)) == {}
    wrong_at_3 = np.array([0, 1, 2, 0, 4, 3])
    assert node_accuracy(wrong_at_3, truth)["correct_share_after_3"] == pytest.approx(2 / 3)
    assert node_accuracy(wrong_at_3, truth, skip=7)["correct_share_after_3"] is None


def test_localize_topological_starts_over_when_nothing_explains_an_event():
    """An event no move from the belief can explain (a hallway where the only reachable
    nodes have none): the belief starts over from the event's likelihoods."""
    from loctool.pipeline.topological import TopoConfig, localize_topological

    tmap, sides = _corridor()
    events = [(0, ("nothing", "closed_door")), (1, ("open_door", "nothing"))]
    dist = np.array([0.0, 0.0])              # not moved: no node within reach of n1
    bel, mode = localize_topological(tmap, events, dist, np.zeros(2), TopoConfig())
    assert mode[0] == 1 and mode[1] == 0
    like = np.array([node_likelihood(events[1][1], n) + node_likelihood(events[1][1][::-1], n)
                     for n in tmap.nodes])
    np.testing.assert_allclose(bel[1], like / like.sum(), rtol=1e-12)


def test_a_perception_table_of_ones_own():
    """node_likelihood and progress read the table they are given, not the chapter's: with
    a table where every percept has probability 0.5 under every type, a node's pair is
    0.25 and passing two nodes without a percept multiplies by 0.25 each."""
    from loctool.pipeline.topological import CHAPTER_TABLE

    half = np.full_like(CHAPTER_TABLE, 0.5)
    n = Node("x", {"open_door": 1.0}, {"wall": 1.0})
    assert node_likelihood(("open_door", "nothing"), n, half) == 0.25
    assert progress(0.8, [n, n], n, ("open_door", "nothing"), half) == pytest.approx(
        0.8 * 0.25 ** 3)


def test_true_nodes_off_the_axis_and_without_positions():
    from loctool.pipeline.topological import TopoMap, true_nodes

    tmap, _ = _corridor()
    lifted = TopoMap(tmap.nodes, tmap.xy + [0.0, 3.0], tmap.heading, tmap.edges)
    xy = np.array([[2.1, 3.2], [2.1, -3.2], [4.0, 4.4]])
    assert true_nodes(lifted, xy).tolist() == [1, -1, 2]
    # within 1.5 m by default, strictly: 1.4, 1.5 and 2 m from n2 (4, 3)
    assert true_nodes(lifted, np.array([[4.0, 4.4], [4.0, 4.5], [4.0, 5.0]])).tolist() == \
        [2, -1, -1]
    assert true_nodes(lifted, xy[:0]).tolist() == []
    unknown = TopoMap(tmap.nodes, np.full((5, 2), np.nan), tmap.heading, tmap.edges)
    got = true_nodes(unknown, xy)
    assert got.tolist() == [-1, -1, -1] and got.dtype.kind == "i"


@pytest.mark.parametrize("fields, ok", [
    ({"perception_table": ((0.5,) * 5,) * 3}, False),                # three rows, not four
    ({"perception_table": ((0.5,) * 4,) * 4}, False),                # four columns, not five
    ({"perception_table": ((1.0,) * 5,) * 4}, True),                 # 1 is a probability
    ({"perception_table": ((1.0,) * 4 + (1.01,),) * 4}, False),
    ({"perception_table": ((0.0,) * 4 + (-0.01,),) * 4}, False),
    ({"reference": (0.0, 3.0)}, True), ({"reference": (-0.1, 3.0)}, False),
    ({"reference": (2.0, 2.0)}, False), ({"reference": (2.5, 2.0)}, False),
    ({"recess_min": 0.4, "opening_min": 0.4}, True),                 # equal is allowed
    ({"recess_min": 0.5, "opening_min": 0.4}, False),
    ({"sigma_distance": (0.3, 0.0)}, True), ({"sigma_distance": (0.0, 0.05)}, False),
    ({"sigma_distance": (0.3, -0.01)}, False),
])
def test_topological_config_is_checked(fields, ok):
    from loctool.pipeline.topological import TopoConfig

    if ok:
        TopoConfig(**fields)
    else:
        with pytest.raises(ValueError):
            TopoConfig(**fields)


# -- localize_topological number for number on a bent corridor --------------------------

_BENT_LENGTHS = (2.0, 3.0, 1.0, 0.5)        # n0 - n1 - n2 - n3 - n4
_BENT_EDGE_HEADING = (0.9, 0.9, 1.6, 1.6)   # the corridor bends by 0.7 rad at n2
_BENT_NODE_HEADING = (0.9, 0.9, 1.25, 1.6, 1.6)
_BENT_SIDES = (("open_door", "wall"), ("wall", "closed_door"),
               ({"closed_door": 0.6, "open_door": 0.4}, "open_hallway"),
               ("open_door", "open_door"), ("foyer", "wall"))


def _bent():
    from loctool.pipeline.topological import TopoMap

    def side(s):
        return dict(s) if isinstance(s, dict) else {s: 1.0}

    nodes = tuple(Node(f"n{i}", side(a), side(b)) for i, (a, b) in enumerate(_BENT_SIDES))
    edges = tuple((i, i + 1, length, h) for i, (length, h) in
                  enumerate(zip(_BENT_LENGTHS, _BENT_EDGE_HEADING)))
    return TopoMap(nodes, np.full((5, 2), np.nan), np.array(_BENT_NODE_HEADING), edges)


def _bent_oracle(events, dist, yaw, cfg):
    """The chapter's rule on the bent corridor, spelled out along the chain: the state is a
    node and a direction of travel (the four edge directions, 0.9, 1.6 and their reverses;
    the bend is within 45°, so either eastward direction walks the whole chain east). A move
    of d metres from n reaches each node j ahead at path length L_j with weight
    N(L_j; d, σ) (dropped below 1e-9) × p(nothing | the nodes between) × p(percept | j),
    the walk ending past the first node beyond d + 4σ; a turn of more than 90° between
    events puts the robot, now facing back, at any node within d + 3σ behind or ahead,
    weighted by its percept alone."""
    tmap = _bent()
    table = np.asarray(cfg.perception_table, float)
    dirs = sorted([-np.pi + 0.9, -np.pi + 1.6, 0.9, 1.6])
    east = [np.cos(x - 1.25) > 0 for x in dirs]
    cum = np.concatenate([[0.0], np.cumsum(_BENT_LENGTHS)])     # chain position of each node

    def lik(n, d, pair):
        swap = np.cos(dirs[d] - _BENT_NODE_HEADING[n]) < 0      # the node's sides swapped
        return node_likelihood(pair[::-1] if swap else pair, tmap.nodes[n], table)

    def ahead(n, eastward):
        js = range(n + 1, 5) if eastward else range(n - 1, -1, -1)
        return [(j, abs(cum[j] - cum[n])) for j in js]

    out, bel = [], None
    for e, (k, pair) in enumerate(events):
        new = np.zeros((5, 4))
        if bel is not None:
            k0 = events[e - 1][0]
            d_m, turn = dist[k] - dist[k0], float(np.angle(np.exp(1j * (yaw[k] - yaw[k0]))))
            sig = cfg.sigma_distance[0] + cfg.sigma_distance[1] * d_m
            for n in range(5):
                for d in range(4):
                    if bel[n, d] == 0:
                        continue
                    # the direction nearest the old one turned by the odometry's turn
                    d2 = min(range(4), key=lambda i: abs(np.angle(np.exp(
                        1j * (dirs[i] - dirs[d] - turn)))))
                    if abs(turn) > np.pi / 2:
                        reach = [(n, 0.0), *ahead(n, east[d2]), *ahead(n, east[d])]
                        for j, L in reach:
                            if L <= d_m + 3 * sig:
                                new[j, d2] += bel[n, d] * lik(j, d2, pair)
                        continue
                    nothing, last = 1.0, 0.0
                    for j, L in ahead(n, east[d2]):
                        if last > d_m + 4 * sig:
                            break
                        w = np.exp(-0.5 * ((d_m - L) / sig) ** 2)
                        if w > 1e-9:
                            new[j, d2] += w * bel[n, d] * nothing * lik(j, d2, pair)
                        nothing *= node_likelihood(("nothing", "nothing"), tmap.nodes[j], table)
                        last = L
        if new.sum() <= 0:
            new = np.array([[lik(n, d, pair) for d in range(4)] for n in range(5)])
        bel = new / new.sum()
        out.append(bel.sum(axis=1))
    return np.array(out)


_TABLE_OF_ONES_OWN = (
    (0.70, 0.40, 0.05, 0.01, 0.30),
    (0.30, 0.55, 0.00, 0.00, 0.05),
    (0.00, 0.05, 0.90, 0.09, 0.15),
    (0.00, 0.00, 0.05, 0.90, 0.50),
)


@pytest.mark.parametrize("case", ["ahead", "ahead_turning", "turned_back"])
def test_localize_topological_number_for_number(case):
    """localize_topological against the rule spelled out along the chain (_bent_oracle), to
    1e-12 on every node after every event, on three moves: 1 m straight on (σ = 0.6 + 0.4 ×
    1 m = 1 m: n2 lies at exactly d + 4σ = 5 m from n0, so n3 just beyond is still reached
    and n4 is not), a 1.2 rad turn (less than 90°: the robot goes on in the direction the
    turn points to), and turning back after 3 m (σ = 0.5 m: n4 lies exactly d + 3σ = 4.5 m
    from n1). Odometry headings start at 1 rad; the first event's percept rules some states
    out in the first case (an open door where n1 has a wall)."""
    from loctool.pipeline.topological import TopoConfig, localize_topological

    # "nothing" on both sides is possible at every node, so every reachable node counts
    broad = ("nothing", "nothing")
    events = [(0, ("open_door", "closed_door")), (1, broad), (2, ("open_door", "open_door"))]
    if case != "ahead":
        events[0] = (0, broad)
    if case == "ahead":
        cfg = TopoConfig(sigma_distance=(0.6, 0.4), perception_table=_TABLE_OF_ONES_OWN)
        dist, yaw = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 1.0])
    elif case == "ahead_turning":
        cfg = TopoConfig(sigma_distance=(0.6, 0.4))
        dist, yaw = np.array([0.0, 2.0, 3.0]), np.array([1.0, 2.2, 2.2])
    else:
        cfg = TopoConfig(sigma_distance=(0.5, 0.0))
        dist, yaw = np.array([0.0, 3.0, 6.0]), np.array([1.0, 1.0 + np.pi, 1.0 + np.pi])
    bel, mode = localize_topological(_bent(), events, dist, yaw, cfg)
    want = _bent_oracle(events, dist, yaw, cfg)
    np.testing.assert_allclose(bel, want, rtol=1e-12, atol=0)
    assert mode.tolist() == np.argmax(want, axis=1).tolist()


@pytest.mark.parametrize("turn", [1.3, np.pi / 2])
def test_a_turn_of_less_than_90_degrees_takes_the_branch_it_points_to(turn):
    """A crossing C with arms east (E), north (N) and south (S), 2 m each, walls everywhere
    but C's left: an open door at C seen facing east, north or south (facing west it would
    be on the right: ruled out), so the belief is C's, in those three directions alike.
    Turning left by 1.3 rad or exactly 90° (not a turn back) and driving 2 m: facing east
    the robot is now facing north and reaches N; facing north it faces west, where C has no
    arm; facing south it faces east and reaches E. N and E share the belief, S has none."""
    from loctool.pipeline.topological import TopoConfig, TopoMap, localize_topological

    wall = {"wall": 1.0}
    nodes = (Node("C", {"open_door": 1.0}, wall), Node("E", wall, wall),
             Node("N", wall, wall), Node("S", wall, wall))
    edges = ((0, 1, 2.0, 0.0), (0, 2, 2.0, np.pi / 2), (0, 3, 2.0, -np.pi / 2))
    tmap = TopoMap(nodes, np.full((4, 2), np.nan), np.zeros(4), edges)
    events = [(0, ("open_door", "nothing")), (1, ("nothing", "nothing"))]
    bel, mode = localize_topological(tmap, events, np.array([0.0, 2.0]),
                                     np.array([0.0, turn]), TopoConfig())
    np.testing.assert_allclose(bel[0], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(bel[1], [0.0, 0.5, 0.5, 0.0], rtol=1e-12)
    assert mode.tolist() == [0, 1]


def test_a_turn_back_counts_each_node_once_on_a_map_whose_edges_loop():
    """A hand-drawn map whose headings do not close: A → B → C east, and C → B east too, so
    walking east never ends (B, C, B, ...). Belief at A facing east (its open door on the
    left), then a turn back after 5 m: A facing west, and B and C (reached walking on east,
    each once), are where the robot may be, weighted by p(nothing, nothing): 0.05 × 0.7 at
    A (its open door now on the right), 0.7 × 0.7 at B and at C."""
    from loctool.pipeline.topological import TopoConfig, TopoMap, localize_topological

    wall = {"wall": 1.0}
    nodes = (Node("A", {"open_door": 1.0}, wall), Node("B", wall, wall), Node("C", wall, wall))
    edges = ((0, 1, 1.0, 0.0), (1, 2, 1.0, 0.0), (2, 1, 1.0, 0.0))
    tmap = TopoMap(nodes, np.full((3, 2), np.nan), np.zeros(3), edges)
    events = [(0, ("open_door", "nothing")), (1, ("nothing", "nothing"))]
    bel, _ = localize_topological(tmap, events, np.array([0.0, 5.0]), np.array([0.0, np.pi]),
                                  TopoConfig(sigma_distance=(0.5, 0.0)))
    want = np.array([0.05 * 0.7, 0.49, 0.49])
    np.testing.assert_allclose(bel[1], want / want.sum(), rtol=1e-12)
