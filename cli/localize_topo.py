"""`loctool localize --method topological`: the chapter's Dervish localization over nodes."""

from __future__ import annotations

import csv

import numpy as np
from loctool.formats import ReadOptions, load_dataset
from loctool.formats.maps import read_topological_map
from loctool.formats.plots import plot_topological
from loctool.pipeline.errors import DataError, UsageError
from loctool.pipeline.gridmap import select_beams
from loctool.pipeline.odometry import relative_motion
from loctool.pipeline.topological import (
    localize_topological,
    node_accuracy,
    percept_events,
    scan_percepts,
    true_nodes,
)

from .common import echo, log


def _topic_events(log_path, topic, inc, cfg):
    """Percept events from a std_msgs/String topic: 'left,right' per message."""
    from loctool.formats.dataset import read_string_topic
    from loctool.pipeline.topological import PERCEPTS

    msgs = read_string_topic(log_path, topic, ReadOptions(cfg.ingest, cfg.robot))
    stamps, events = [], []
    for t, text in sorted(msgs):                 # file order need not be time order
        pair = tuple(p.strip() for p in text.split(","))
        if len(pair) != 2 or not all(p in PERCEPTS for p in pair):
            raise DataError(f"{log_path}: {topic} message at {t} ns says {text!r}; expected "
                            f"'left,right' with each one of {', '.join(PERCEPTS)}")
        if pair == ("nothing", "nothing") or not inc.stamps[0] <= t <= inc.stamps[-1]:
            continue
        events.append((len(stamps), pair))
        stamps.append(t)
    return np.array(stamps, np.int64), events


def run_topological(rf, kind, log_path, map_path, cfg) -> None:
    if kind != "topological":
        raise UsageError(f"--method topological needs a topological map (a YAML with `nodes`);"
                         f" {map_path} is a {kind} map")
    from loctool.cli.localize_cmd import _increments, _truth_fn
    from loctool.cli.odometry_cmd import planar_mount

    tmap = read_topological_map(map_path)
    if not tmap.nodes:
        raise DataError(f"{map_path}: the topological map has no nodes")
    tc = cfg.topological
    ds = load_dataset(log_path, ReadOptions(cfg.ingest, cfg.robot))
    inc = _increments(ds, cfg)
    if tc.percept_topic:
        stamps, events = _topic_events(log_path, tc.percept_topic, inc, cfg)
    else:
        scans = ds.require("scan", " (or set topological.percept_topic)")
        stamps = np.array(scans.stamps)
        inside = (stamps >= inc.stamps[0]) & (stamps <= inc.stamps[-1])
        idx = np.nonzero(inside)[0]
        stamps = stamps[inside]
        deltas, _ = relative_motion(inc, stamps)
        mx, my, m_yaw = planar_mount(ds, cfg.robot, scans)
        ang, rng_, _ = select_beams(scans, idx, 4096, m_yaw)
        percepts = scan_percepts(rng_, ang, tc, (mx, my))
        # percepts count while the robot drives; turning on the spot sweeps the sides round
        moving = (np.hypot(deltas[:, 0], deltas[:, 1]) > 0.005) & (np.abs(deltas[:, 2]) < 0.02)
        events = percept_events(percepts, np.interp(stamps, inc.stamps, np.concatenate(
            [[0.0], np.cumsum(np.abs(inc.u[:, 0]))])), tc, moving)
    # distance along the path (odometry's own steps: a U-turn between events counts whole)
    path = np.concatenate([[0.0], np.cumsum(np.abs(inc.u[:, 0]))])
    dist = np.interp(stamps, inc.stamps, path)
    heading = np.concatenate([[0.0], np.cumsum(inc.u[:, 1])])
    yaw = np.interp(stamps, inc.stamps, heading)
    if not events:
        raise DataError(f"{log_path}: no percept (door or hallway) was detected in "
                        f"{stamps.size} scans; check the topological config's thresholds")
    log.info("%d percept events", len(events))
    beliefs, mode = localize_topological(tmap, events, dist, yaw, tc)
    truth = _truth_fn(ds)(stamps)
    names = [n.name for n in tmap.nodes]
    ev_k = np.array([k for k, _ in events])
    stamps = np.asarray(stamps)
    true_node = true_nodes(tmap, truth[ev_k, :2]) if truth is not None else \
        np.full(len(events), -1)
    with open(rf.path("events.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["stamp_ns", "distance_m", "left", "right", "most_likely", "belief"]
                   + (["true_node"] if truth is not None else []))
        for e, (k, pair) in enumerate(events):
            row = [int(stamps[k]), f"{dist[k]:.3f}", pair[0], pair[1], names[mode[e]],
                   f"{beliefs[e, mode[e]]:.4f}"]
            if truth is not None:
                row.append(names[true_node[e]] if true_node[e] >= 0 else "")
            w.writerow(row)
    np.save(rf.path("beliefs.npy"), beliefs)
    m = {"method": "topological", "scans": int(stamps.size), "events": len(events),
         "nodes": len(names), "final_node": names[mode[-1]],
         "final_belief": float(beliefs[-1, mode[-1]])}
    if truth is not None:
        m.update(node_accuracy(mode, true_node))
    rf.metrics.update(m)
    plot_topological(rf.path("topological.png"), beliefs, names, (stamps[ev_k] - stamps[0]) * 1e-9,
                     true_node, [f"{a[0][:1]}{b[0][:1]}" for _, (a, b) in events])
    line = f"topological: {len(events)} events over {len(names)} nodes, now at {names[mode[-1]]}"
    if m.get("correct_share_after_3") is not None:
        line += f"; right node {100 * m['correct_share_after_3']:.0f}% after the first three"
    echo(line + f"; {rf.out}")
