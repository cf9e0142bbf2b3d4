"""Map files: line maps (`map_lines.yaml`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from loctool.pipeline.errors import FormatError
from loctool.pipeline.linemap import LINE_MAP_FORMAT_VERSION, LineMap

from .config import read_yaml


def write_line_map(path: Path, m: LineMap, credibility: np.ndarray, frame_id: str = "map"
                   ) -> None:
    """map_lines.yaml: one entry per feature, readable and editable by hand."""
    lines = []
    for i in range(len(m)):
        lines.append({
            "alpha": round(float(m.alpha[i]), 9), "r": round(float(m.r[i]), 9),
            "p0": [round(float(v), 6) for v in m.p0[i]],
            "p1": [round(float(v), 6) for v in m.p1[i]],
            "cov": [[float(m.cov[i, 0, 0]), float(m.cov[i, 0, 1])],
                    [float(m.cov[i, 1, 0]), float(m.cov[i, 1, 1])]],
            "credibility": round(float(credibility[i]), 6),
            "seen": int(m.n_s[i]), "missed": int(m.n_u[i]),
        })
    doc = {"format_version": LINE_MAP_FORMAT_VERSION, "frame_id": frame_id, "lines": lines}
    text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)
    path.write_text(text)


def read_line_map(path: Path) -> tuple[LineMap, np.ndarray, str]:
    """A map_lines.yaml (also a hand-written one: only alpha and r are required)."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "lines" not in data:
        raise FormatError(f"{path} is not a line map (needs a `lines` list)")
    rows = data["lines"] or []
    n = len(rows)
    a, r = np.zeros(n), np.zeros(n)
    cov = np.tile(np.diag([1e-4, 1e-4]), (n, 1, 1))
    p0, p1 = np.full((n, 2), np.nan), np.full((n, 2), np.nan)
    cred = np.ones(n)
    for i, row in enumerate(rows):
        try:
            a[i], r[i] = float(row["alpha"]), float(row["r"])
            if "cov" in row:
                cov[i] = np.array(row["cov"], float).reshape(2, 2)
            if "p0" in row and "p1" in row:
                p0[i], p1[i] = np.array(row["p0"], float), np.array(row["p1"], float)
            cred[i] = float(row.get("credibility", 1.0))
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{path}: lines[{i}] needs alpha and r (and optionally p0, p1, "
                              f"cov, credibility): {err}") from err
    m = LineMap(a, r, cov, p0, p1, np.zeros(n, np.int64), np.zeros(n, np.int64))
    return m, cred, str(data.get("frame_id", "map"))


def read_beacon_map(path: Path) -> np.ndarray:
    """Beacons (M, 3) as x, y, radius from a beacon map or a world file (`beacons:` list)."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "beacons" not in data:
        raise FormatError(f"{path} is not a beacon map (needs a `beacons` list of {{x, y}})")
    out = []
    for i, b in enumerate(data["beacons"] or []):
        try:
            out.append([float(b["x"]), float(b["y"]), float(b.get("radius", 0.05))])
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{path}: beacons[{i}] needs x and y") from err
    return np.array(out, float).reshape(-1, 3)


def map_kind(path: Path) -> str:
    """The kind of a map file by its YAML keys: image → grid, lines → lines, nodes →
    topological, beacons → beacons, segments → world (a world file may hold beacons too)."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(f"{path} is not a map (a YAML mapping)")
    for key, kind in (("image", "grid"), ("lines", "lines"), ("nodes", "topological"),
                      ("segments", "world"), ("beacons", "beacons")):
        if key in data:
            return kind
    raise FormatError(f"{path}: no map kind recognised (keys image, lines, nodes, beacons, "
                      "segments)")


def read_topological_map(path: Path):
    """A topological map: `nodes` (name, left, right as a type or {type: probability},
    optional x, y, heading) and `edges` ({from, to, length, heading})."""
    from loctool.pipeline.topological import TYPES, Node, TopoMap

    data = read_yaml(path)
    if not isinstance(data, dict) or "nodes" not in data:
        raise FormatError(f"{path} is not a topological map (needs a `nodes` list)")
    nodes, xy, hd, index = [], [], [], {}

    def side(v, where):
        d = {v: 1.0} if isinstance(v, str) else v
        if not isinstance(d, dict) or not all(t in TYPES for t in d):
            raise FormatError(f"{path}: {where} must be one of {', '.join(TYPES)} or a "
                              f"mapping of them to probabilities, not {v!r}")
        total = sum(float(p) for p in d.values())
        if abs(total - 1.0) > 1e-6:
            raise FormatError(f"{path}: {where} probabilities sum to {total:g}, not 1")
        return {t: float(p) for t, p in d.items()}

    for i, n in enumerate(data["nodes"] or []):
        try:
            name = str(n["name"])
            nodes.append(Node(name, side(n.get("left", "wall"), f"nodes[{i}].left"),
                              side(n.get("right", "wall"), f"nodes[{i}].right")))
            xy.append([float(n.get("x", np.nan)), float(n.get("y", np.nan))])
            hd.append(float(n.get("heading", 0.0)))
        except (KeyError, TypeError, ValueError) as err:
            raise FormatError(f"{path}: nodes[{i}] needs a name (and left, right): {err}"
                              ) from err
        index[name] = i
    edges = []
    for i, e in enumerate(data.get("edges") or []):
        try:
            edges.append((index[str(e["from"])], index[str(e["to"])], float(e["length"]),
                          float(e.get("heading", 0.0))))
        except KeyError as err:
            raise FormatError(f"{path}: edges[{i}] names unknown node or lacks from/to/length: "
                              f"{err}") from err
    return TopoMap(tuple(nodes), np.array(xy, float).reshape(-1, 2), np.array(hd, float),
                   tuple(edges))
