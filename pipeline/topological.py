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

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .geometry import wrap_angle
from .schema import check_order, param, require

F64 = NDArray[np.float64]

TYPES = ("wall", "closed_door", "open_door", "open_hallway", "foyer")
PERCEPTS = ("nothing", "closed_door", "open_door", "open_hallway")

#: p(percept | type): the chapter's table verbatim (rows: percepts, columns: types). Two of
#: its columns do not sum to 1 as printed: open door 0.951, open hallway 1.001. They are
#: kept so that the chapter's worked example comes out number for number; nothing here
#: renormalises them (a perception_table in a config may fix them)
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


# -- maps, percepts from laser scans, and localization over a run ----------------------------



@dataclass(frozen=True)
class TopoConfig:
    """`loctool localize --method topological` (min_scans at most 100000; the perception
    table 4 × 5 probabilities)."""

    perception_table: tuple[tuple[float, ...], ...] = param(
        tuple(tuple(float(v) for v in row) for row in CHAPTER_TABLE),
        "p(percept | type): rows nothing, closed_door, open_door, open_hallway; columns "
        "wall, closed_door, open_door, open_hallway, foyer (the chapter's table)")
    percept_topic: str | None = param(None, "read the percepts from this std_msgs/String "
                                      "topic ('left,right', e.g. 'open_door,nothing') "
                                      "instead of detecting them in the laser scans")
    window: float = param(0.45, "half length along the robot of the side strip a percept "
                          "is read from", unit="m", min=0.05)
    reference: tuple[float, float] = param((0.8, 3.0), "the wall's lateral distance is the "
                                           "median over this range along the robot",
                                           unit="m")
    recess_min: float = param(0.05, "a side set back at least this much is a closed door",
                              unit="m", min=0.0)
    opening_min: float = param(0.4, "... at least this much, an opening", unit="m", min=0.0)
    hallway_width: float = param(1.5, "openings at least this wide are hallways, narrower "
                                 "ones open doors", unit="m", min=0.0)
    min_scans: int = param(3, "a percept must hold for this many consecutive scans", min=1,
                           max=100_000)
    merge_distance: float = param(0.6, "left and right percepts this close along the path "
                                  "are one node", unit="m", min=0.0)
    sigma_distance: tuple[float, float] = param((0.3, 0.05), "odometry distance between "
                                                "nodes: std = a + b × distance", unit="m, -")

    def __post_init__(self) -> None:
        table = self.perception_table
        require(len(table) == len(PERCEPTS) and all(len(r) == len(TYPES) for r in table),
                f"perception_table must have {len(PERCEPTS)} rows ({', '.join(PERCEPTS)}) of "
                f"{len(TYPES)} values ({', '.join(TYPES)})")
        require(all(0.0 <= v <= 1.0 for r in table for v in r),
                "perception_table values are probabilities: each in [0, 1]")
        require(0.0 <= self.reference[0] < self.reference[1],
                f"reference must be [near, far] with 0 <= near < far, got "
                f"{list(self.reference)}")
        check_order(self, "recess_min", "opening_min", strict=False)
        require(self.sigma_distance[0] > 0 and self.sigma_distance[1] >= 0,
                f"sigma_distance [a, b] needs a > 0 and b >= 0 (std = a + b × distance), got "
                f"{list(self.sigma_distance)}")


@dataclass(frozen=True)
class TopoMap:
    """Nodes (with optional positions and the heading their left/right refer to) and
    undirected edges (i, j, length, heading from i to j)."""

    nodes: tuple[Node, ...]
    xy: F64                 # (N, 2), NaN where unknown
    heading: F64            # (N,)
    edges: tuple[tuple[int, int, float, float], ...]


def _percept_side(pts_x: F64, pts_y: F64, no_return_x: F64, cfg: TopoConfig) -> str:
    """What one side shows, from its points' positions along (x) and across (|y|)."""
    # the side wall's distance: the larger of the medians ahead and behind (a wall across
    # the corridor's end ahead would otherwise pull it in)
    refs = []
    for sgn in (1.0, -1.0):
        m = (sgn * pts_x >= cfg.reference[0]) & (sgn * pts_x <= cfg.reference[1])
        if m.sum() >= 3:
            refs.append(float(np.median(pts_y[m])))
    if not refs:
        return "nothing"
    ref = max(refs)
    win = np.abs(pts_x) <= cfg.window
    lat = pts_y[win]
    n_open = int((np.abs(no_return_x) <= cfg.window).sum())
    if lat.size + n_open == 0:
        return "nothing"
    lat = np.concatenate([lat, np.full(n_open, np.inf)])
    extra = float(np.median(lat)) - ref
    if extra < cfg.recess_min:
        return "nothing"
    if extra < cfg.opening_min:
        return "closed_door"
    # width of the opening: the gap in the wall line around x = 0
    wall_x = pts_x[np.abs(pts_y - ref) < cfg.recess_min + 0.05]
    behind, ahead = wall_x[wall_x < 0], wall_x[wall_x > 0]
    a = float(behind.max()) if behind.size else -cfg.reference[1]
    b = float(ahead.min()) if ahead.size else cfg.reference[1]
    return "open_hallway" if b - a >= cfg.hallway_width else "open_door"


def scan_percepts(ranges: F64, angles: F64, cfg: TopoConfig,
                  mount_xy: tuple[float, float] = (0.0, 0.0)) -> list[tuple[str, str]]:
    """Per scan (S, B), beams with angles in base_link from the sensor at ``mount_xy``:
    the (left, right) percepts."""
    out = []
    for r, a in zip(ranges, angles):
        ok = np.isfinite(r)
        x = mount_xy[0] + r[ok] * np.cos(a[ok])
        y = mount_xy[1] + r[ok] * np.sin(a[ok])
        inf = np.isposinf(r)
        # a no-return beam on a side: where it crosses the strip, assume it went far
        nx = np.where(np.abs(np.sin(a[inf])) > 0.5, 1.0 / np.tan(a[inf]), np.inf)
        sides = []
        for sgn in (1.0, -1.0):
            m = sgn * y > 0.1
            nr = nx[sgn * np.sin(a[inf]) > 0.5]
            sides.append(_percept_side(x[m], sgn * y[m], nr, cfg))
        out.append((sides[0], sides[1]))
    return out


def percept_events(percepts: list[tuple[str, str]], dist: F64, cfg: TopoConfig,
                   moving: NDArray[np.bool_] | None = None
                   ) -> list[tuple[int, tuple[str, str]]]:
    """Node events: runs of the same non-nothing percept on a side (at least min_scans
    long, while the robot drives rather than turns: ``moving``) become one event at the
    run's middle; left and right events closer than merge_distance along the path are one
    node with both percepts."""
    side_events: list[tuple[int, int, str]] = []
    if moving is None:
        moving = np.ones(len(percepts), bool)
    for s in (0, 1):
        seq = [p[s] if moving[k] else "nothing" for k, p in enumerate(percepts)] + ["nothing"]
        start = 0
        for k in range(1, len(seq)):
            if seq[k] != seq[k - 1]:
                if seq[k - 1] != "nothing" and k - start >= cfg.min_scans:
                    side_events.append(((start + k - 1) // 2, s, seq[k - 1]))
                start = k
    side_events.sort()
    events: list[tuple[int, list[str]]] = []
    for k, s, p in side_events:
        if events and dist[k] - dist[events[-1][0]] <= cfg.merge_distance and \
                events[-1][1][s] == "nothing":
            events[-1][1][s] = p
        else:
            pair = ["nothing", "nothing"]
            pair[s] = p
            events.append((k, pair))
    return [(k, (p[0], p[1])) for k, p in events]


def localize_topological(tmap: TopoMap, events: list[tuple[int, tuple[str, str]]],
                         dist: F64, yaw: F64, cfg: TopoConfig) -> tuple[F64, NDArray]:
    """Belief over the nodes after each event: (E, N) and the most likely node (E,).

    The state is a node and the robot's direction of travel in the map (its odometry
    heading plus an unknown offset, resolved by the belief: one hypothesis per direction
    an edge leaves a node). Between events the robot travelled ``dist`` along the graph;
    a move from n' to n passing nodes m costs N(distance; path length, σ) ·
    Π p(nothing, nothing | m) · p(percept | n) (the chapter's rule; σ = a + b × distance,
    ``sigma_distance``). The walk along the graph ends past the first node beyond
    distance + 4σ, and weights below 1e-9 are dropped. A turn of more than 90° between two
    events (the robot turned back somewhere in between) puts it, facing back, at any node
    within distance + 3σ on either side, weighted by the percept alone."""
    table = np.asarray(cfg.perception_table, float)
    N = len(tmap.nodes)
    out_edges: list[list[tuple[int, float, float]]] = [[] for _ in range(N)]
    for i, j, length, h in tmap.edges:
        out_edges[i].append((j, length, h))
        out_edges[j].append((i, length, float(wrap_angle(h + np.pi))))
    dirs = sorted({round(float(wrap_angle(h)), 6) for e in out_edges for _, _, h in e})
    D = len(dirs)

    def oriented(n: int, d: int, pair: tuple[str, str]) -> tuple[str, str]:
        # sides swap when the robot travels against the node's reference heading
        return (pair[1], pair[0]) if np.cos(dirs[d] - tmap.heading[n]) < 0 else pair

    def lik(n: int, d: int, pair: tuple[str, str]) -> float:
        return node_likelihood(oriented(n, d, pair), tmap.nodes[n], table)

    def step(n: int, d: int) -> tuple[int, float] | None:
        best = None
        for j, length, h in out_edges[n]:
            if abs(wrap_angle(h - dirs[d])) < np.pi / 4:
                best = (j, length)
        return best

    beliefs, mode = [], []
    bel = None
    prev_k = None
    for k, pair in events:
        new = np.zeros((N, D))
        if bel is None:
            for n in range(N):
                for d in range(D):
                    new[n, d] = lik(n, d, pair)
        else:
            travelled = float(dist[k] - dist[prev_k])
            turn = float(wrap_angle(yaw[k] - yaw[prev_k]))
            sig = cfg.sigma_distance[0] + cfg.sigma_distance[1] * travelled
            for n in range(N):
                for d in range(D):
                    if bel[n, d] <= 0:
                        continue
                    d2 = int(np.argmin(np.abs(wrap_angle(np.asarray(dirs) - dirs[d] - turn))))
                    if abs(turn) > np.pi / 2:
                        # turned back somewhere between the events: any node within the
                        # distance travelled, either way, is as likely as any other
                        for d_walk in (d, d2):
                            cur, length = n, 0.0
                            seen = {n}
                            while True:
                                if d_walk == d2 or cur != n:
                                    new[cur, d2] += bel[n, d] * lik(cur, d2, pair)
                                nxt = step(cur, d_walk)
                                if nxt is None or nxt[0] in seen or \
                                        length + nxt[1] > travelled + 3 * sig:
                                    break
                                cur, length = nxt[0], length + nxt[1]
                                seen.add(cur)
                        continue
                    passed: list[int] = []
                    p, cur, length = bel[n, d], n, 0.0
                    while True:
                        nxt = step(cur, d2)
                        if nxt is None or length > travelled + 4 * sig:
                            break
                        cur, length = nxt[0], length + nxt[1]
                        w = np.exp(-0.5 * ((travelled - length) / sig) ** 2)
                        if w > 1e-9:
                            new[cur, d2] += w * progress(
                                p, [tmap.nodes[m] for m in passed], tmap.nodes[cur],
                                oriented(cur, d2, pair), table)
                        passed.append(cur)
        if new.sum() <= 0:     # nothing explains the event: start over, uniform
            new = np.array([[lik(n, d, pair) for d in range(D)] for n in range(N)])
        bel = new / new.sum()
        prev_k = k
        beliefs.append(bel.sum(axis=1))
        mode.append(int(np.argmax(bel.sum(axis=1))))
    return np.array(beliefs).reshape(-1, N), np.array(mode, np.int64)


def true_nodes(tmap: TopoMap, xy: F64, within: float = 1.5) -> NDArray[np.int64]:
    """The node nearest each true position (E, 2), −1 when none lies within ``within`` m
    (or the map's nodes have no positions)."""
    if not np.isfinite(tmap.xy).all() or not len(xy):
        return np.full(len(xy), -1)
    d = np.hypot(xy[:, 0:1] - tmap.xy[None, :, 0], xy[:, 1:2] - tmap.xy[None, :, 1])
    near = np.argmin(d, axis=1)
    return np.where(d[np.arange(len(xy)), near] < within, near, -1)


def node_accuracy(mode: NDArray[np.int64], true_node: NDArray[np.int64],
                  skip: int = 3) -> dict:
    """How often the most likely node is the true one, overall and after the first
    ``skip`` events, over the events at a node."""
    at = true_node >= 0
    if not at.any():
        return {}
    ok = at & (np.arange(len(mode)) >= skip)
    return {"correct_share_after_3": float((mode[ok] == true_node[ok]).mean()) if ok.any()
            else None,
            "correct_share": float((mode[at] == true_node[at]).mean()),
            "events_at_a_node": int(at.sum())}
