"""`--method topological`: the chapter's Dervish localization over a topological map's nodes,
from the laser's percepts (or percepts published on a std_msgs/String topic)."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import DataError
from ..gridmap import select_beams
from ..localization import LocalizationMethod, LocalizeRequest
from ..mapfit import Assessment
from ..odometry import Increments, relative_motion
from ..progress import Progress
from ..results import Figure, StageResult, Table
from ..sensors import motion_increments_of, planar_mount, truth_at
from ..streams import Dataset
from ..topological import (
    PERCEPTS,
    TopoConfig,
    TopoMap,
    localize_topological,
    node_accuracy,
    percept_events,
    scan_percepts,
    true_nodes,
)

log = logging.getLogger("loctool")
Event = tuple[int, tuple[str, str]]


def topic_events(messages: list[tuple[int, str]], topic: str, inc: Increments, source: str
                 ) -> tuple[NDArray[np.int64], list[Event]]:
    """Percept events from a std_msgs/String topic's messages, ``left,right`` each (in stamp
    order; the file's order need not be)."""
    stamps: list[int] = []
    events: list[Event] = []
    for t, text in sorted(messages):
        pair = tuple(p.strip() for p in text.split(","))
        if len(pair) != 2 or not all(p in PERCEPTS for p in pair):
            raise DataError(f"{source}: {topic} message at {t} ns says {text!r}; expected "
                            f"'left,right' with each one of {', '.join(PERCEPTS)}")
        if pair == ("nothing", "nothing") or not inc.stamps[0] <= t <= inc.stamps[-1]:
            continue
        events.append((len(stamps), (pair[0], pair[1])))
        stamps.append(t)
    return np.array(stamps, np.int64), events


def laser_events(ds: Dataset, cfg: Any, inc: Increments
                 ) -> tuple[NDArray[np.int64], list[Event]]:
    """Percept events from the laser: a side's percept held for min_scans while driving."""
    tc: TopoConfig = cfg.topological
    scans = ds.require("scan", " (or set topological.percept_topic)")
    stamps = np.asarray(scans.stamps)
    inside = (stamps >= inc.stamps[0]) & (stamps <= inc.stamps[-1])
    idx = np.nonzero(inside)[0]
    stamps = stamps[inside]
    deltas, _ = relative_motion(inc, stamps)
    mx, my, m_yaw = planar_mount(ds, cfg.robot, scans)
    ang, rng_, _ = select_beams(scans, idx, 4096, m_yaw)
    percepts = scan_percepts(rng_, ang, tc, (mx, my))
    # percepts count while the robot drives; turning on the spot sweeps the sides round
    moving = (np.hypot(deltas[:, 0], deltas[:, 1]) > 0.005) & (np.abs(deltas[:, 2]) < 0.02)
    travelled = np.concatenate([[0.0], np.cumsum(np.abs(inc.u[:, 0]))])
    return stamps, percept_events(percepts, np.interp(stamps, inc.stamps, travelled), tc,
                                  moving)


def run(req: LocalizeRequest, cfg: Any, rng: np.random.Generator, progress: Progress
        ) -> StageResult:
    """Dervish localization: the belief over (node, direction) at each percept event."""
    tmap = req.map.topo
    if tmap is None or not tmap.nodes:
        raise DataError(f"{req.map.source}: the topological map has no nodes")
    tc: TopoConfig = cfg.topological
    ds = req.dataset
    inc = motion_increments_of(ds, cfg.robot, cfg.odometry.source)
    if tc.percept_topic:
        if req.read_strings is None:
            raise DataError(f"{ds.source}: topological.percept_topic needs the log's topics")
        stamps, events = topic_events(req.read_strings(tc.percept_topic), tc.percept_topic,
                                      inc, ds.source)
    else:
        stamps, events = laser_events(ds, cfg, inc)
    if not events:
        raise DataError(f"{ds.source}: no percept (door or hallway) was detected in "
                        f"{stamps.size} scans; check the topological config's thresholds")
    log.info("%d percept events", len(events))
    # distance along the path (odometry's own steps: a U-turn between events counts whole)
    dist = np.interp(stamps, inc.stamps, np.concatenate([[0.0], np.cumsum(np.abs(inc.u[:, 0]))]))
    yaw = np.interp(stamps, inc.stamps, np.concatenate([[0.0], np.cumsum(inc.u[:, 1])]))
    beliefs, mode = localize_topological(tmap, events, dist, yaw, tc)
    return _result(tmap, events, stamps, dist, beliefs, mode, truth_at(ds, stamps))


def _result(tmap: TopoMap, events: list[Event], stamps: NDArray[np.int64], dist: np.ndarray,
            beliefs: np.ndarray, mode: NDArray[np.int64], truth: np.ndarray | None
            ) -> StageResult:
    """events.csv, beliefs.npy, topological.png and the metrics of a Dervish run."""
    names = [n.name for n in tmap.nodes]
    ev_k = np.array([k for k, _ in events])
    true_node = true_nodes(tmap, truth[ev_k, :2]) if truth is not None else \
        np.full(len(events), -1)
    cols: dict[str, object] = {
        "stamp_ns": stamps[ev_k].astype(np.int64), "distance_m": dist[ev_k],
        "left": [p[0] for _, p in events], "right": [p[1] for _, p in events],
        "most_likely": [names[i] for i in mode],
        "belief": beliefs[np.arange(len(events)), mode]}
    fmts: dict[str, str | None] = {"stamp_ns": "%d", "distance_m": "%.3f", "belief": "%.4f"}
    if truth is not None:
        cols["true_node"] = [names[i] if i >= 0 else "" for i in true_node]
    m: dict[str, Any] = {"method": "topological", "scans": int(stamps.size),
                         "events": len(events), "nodes": len(names),
                         "final_node": names[mode[-1]],
                         "final_belief": float(beliefs[-1, mode[-1]])}
    if truth is not None:
        m.update(node_accuracy(mode, true_node))
    p = m["final_belief"]
    verdict = Assessment(p >= 0.5, f"the most likely node, {m['final_node']}, holds {p:.0%} of "
                         "the belief at the end" + ("" if p >= 0.5 else
                                                     " (less than half: the events did not tell "
                                                     "the nodes apart)"))
    m.update(verdict.metrics())
    fig = Figure("topological", {
        "beliefs": beliefs, "names": names, "t": (stamps[ev_k] - stamps[0]) * 1e-9,
        "true_node": true_node, "labels": [f"{a[0][:1]}{b[0][:1]}" for _, (a, b) in events]})
    line = f"topological: {len(events)} events over {len(names)} nodes, now at {names[mode[-1]]}"
    if m.get("correct_share_after_3") is not None:
        line += f"; right node {100 * m['correct_share_after_3']:.0f}% after the first three"
    return StageResult(m, line, tables={"events.csv": Table(cols, fmts, crlf=True)},
                       arrays={"beliefs.npy": beliefs}, figures={"topological.png": fig},
                       warnings=verdict.warnings("topological"))


METHOD = LocalizationMethod(
    name="topological", help="Markov localization over a topological map's nodes (Dervish)",
    map_kinds=("topological",),
    sections=(("topological", TopoConfig, "Markov localization on a topological map"),),
    run=run)
