"""Map files: line maps (`map_lines.yaml`), beacon maps and topological maps."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.pipeline.errors import FormatError
from loctool.pipeline.linemap import LINE_MAP_FORMAT_VERSION, LineMap
from loctool.pipeline.topological import TYPES, Node, TopoMap

from .config import read_yaml, short_repr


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


def _finite(value: object, n: int, where: str) -> np.ndarray:
    """``value`` as ``n`` finite numbers (a FormatError naming ``where`` otherwise)."""
    try:
        a = np.array(value, float).reshape(-1)
    except (TypeError, ValueError) as err:
        raise FormatError(f"{where} must be {n} number(s), got {short_repr(value)}") from err
    if a.size != n:
        raise FormatError(f"{where} must be {n} number(s), got {short_repr(value)}")
    if not np.isfinite(a).all():
        raise FormatError(f"{where} must be finite, got {short_repr(value)}")
    return a


def _entries(data: dict, key: str, path: Path) -> list:
    """The list under ``key`` (an empty one for null), refused when it is not a list."""
    rows = data[key] or []
    if not isinstance(rows, list):
        raise FormatError(f"{path}: `{key}` must be a list, got {short_repr(rows)}")
    return rows


def _covariance(value: object, where: str) -> np.ndarray:
    """A 2 × 2 covariance: finite, symmetric and positive semi-definite (an EKF adds it to
    the innovation covariance; a negative eigenvalue would make that indefinite)."""
    C = _finite(value, 4, where).reshape(2, 2)
    scale = max(float(np.abs(C).max()), 1e-300)
    if abs(C[0, 1] - C[1, 0]) > 1e-9 * scale:
        raise FormatError(f"{where} must be symmetric, got {short_repr(value)}")
    if np.linalg.eigvalsh(C).min() < -1e-12 * scale:
        raise FormatError(f"{where} must be positive semi-definite (a covariance), got "
                          f"{short_repr(value)}")
    return C


def read_line_map(path: Path) -> tuple[LineMap, np.ndarray, str]:
    """A map_lines.yaml (also a hand-written one: only alpha and r are required). Every
    value must be finite, `cov` a symmetric positive semi-definite 2 × 2; a problem is a
    FormatError naming the file and `lines[i].key`."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "lines" not in data:
        raise FormatError(f"{path} is not a line map (needs a `lines` list)")
    rows = _entries(data, "lines", path)
    n = len(rows)
    a, r = np.zeros(n), np.zeros(n)
    cov = np.tile(np.diag([1e-4, 1e-4]), (n, 1, 1))
    p0, p1 = np.full((n, 2), np.nan), np.full((n, 2), np.nan)
    cred = np.ones(n)
    for i, row in enumerate(rows):
        where = f"{path}: lines[{i}]"
        if not isinstance(row, dict) or "alpha" not in row or "r" not in row:
            raise FormatError(f"{where} needs alpha and r (and optionally p0, p1, cov, "
                              f"credibility), got {short_repr(row)}")
        a[i] = _finite(row["alpha"], 1, f"{where}.alpha")[0]
        r[i] = _finite(row["r"], 1, f"{where}.r")[0]
        if "cov" in row:
            cov[i] = _covariance(row["cov"], f"{where}.cov")
        if "p0" in row and "p1" in row:
            p0[i] = _finite(row["p0"], 2, f"{where}.p0")
            p1[i] = _finite(row["p1"], 2, f"{where}.p1")
        cred[i] = _finite(row.get("credibility", 1.0), 1, f"{where}.credibility")[0]
    m = LineMap(a, r, cov, p0, p1, np.zeros(n, np.int64), np.zeros(n, np.int64))
    return m, cred, str(data.get("frame_id", "map"))


def read_beacon_map(path: Path) -> np.ndarray:
    """Beacons (M, 3) as x, y, radius from a beacon map or a world file (`beacons:` list),
    every value finite and radius >= 0."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "beacons" not in data:
        raise FormatError(f"{path} is not a beacon map (needs a `beacons` list of {{x, y}})")
    out = []
    for i, b in enumerate(_entries(data, "beacons", path)):
        where = f"{path}: beacons[{i}]"
        if not isinstance(b, dict) or "x" not in b or "y" not in b:
            raise FormatError(f"{where} needs x and y (and optionally radius), got "
                              f"{short_repr(b)}")
        xyr = _finite([b["x"], b["y"], b.get("radius", 0.05)], 3, f"{where}: x, y, radius")
        if xyr[2] < 0:
            raise FormatError(f"{where}.radius must be >= 0, got {xyr[2]:g}")
        out.append(xyr)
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


def read_topological_map(path: Path) -> TopoMap:
    """A topological map: `nodes` (name, left, right as a type or {type: probability},
    optional x, y, heading) and `edges` ({from, to, length, heading}); names unique,
    numbers finite, lengths > 0, probabilities in [0, 1] summing to 1."""
    data = read_yaml(path)
    if not isinstance(data, dict) or "nodes" not in data:
        raise FormatError(f"{path} is not a topological map (needs a `nodes` list)")
    nodes, xy, hd, index = _topo_nodes(path, data)
    edges = _topo_edges(path, data, index)
    return TopoMap(tuple(nodes), np.array(xy, float).reshape(-1, 2), np.array(hd, float),
                   tuple(edges))


def _topo_side(path: Path, v: Any, where: str) -> dict[str, float]:
    """What a node shows on one side: a type, or types with probabilities summing to 1."""
    d = {v: 1.0} if isinstance(v, str) else v
    if not isinstance(d, dict) or not d or not all(t in TYPES for t in d):
        raise FormatError(f"{path}: {where} must be one of {', '.join(TYPES)} or a "
                          f"mapping of them to probabilities, not {short_repr(v)}")
    probs = {t: float(_finite(p, 1, f"{path}: {where}.{t}")[0]) for t, p in d.items()}
    if any(not 0.0 <= p <= 1.0 for p in probs.values()):
        raise FormatError(f"{path}: {where} probabilities must be in [0, 1], got "
                          f"{short_repr(v)}")
    total = sum(probs.values())
    if abs(total - 1.0) > 1e-6:
        raise FormatError(f"{path}: {where} probabilities sum to {total:g}, not 1")
    return probs


def _topo_nodes(path: Path, data: dict[str, Any]
                ) -> tuple[list[Node], list[list[float]], list[float], dict[str, int]]:
    """The nodes, their optional x, y (NaN when unknown), headings, and index by name."""
    nodes: list[Node] = []
    xy: list[list[float]] = []
    hd: list[float] = []
    index: dict[str, int] = {}
    for i, n in enumerate(_entries(data, "nodes", path)):
        if not isinstance(n, dict) or "name" not in n:
            raise FormatError(f"{path}: nodes[{i}] needs a name (and left, right), got "
                              f"{short_repr(n)}")
        name = str(n["name"])
        if name in index:
            raise FormatError(f"{path}: nodes[{i}] repeats the name {name!r} of "
                              f"nodes[{index[name]}]; node names must be unique")
        nodes.append(Node(name, _topo_side(path, n.get("left", "wall"), f"nodes[{i}].left"),
                          _topo_side(path, n.get("right", "wall"), f"nodes[{i}].right")))
        # x, y are optional (NaN when unknown); given ones must be numbers
        xy.append([_optional(n, "x", f"{path}: nodes[{i}].x"),
                   _optional(n, "y", f"{path}: nodes[{i}].y")])
        hd.append(float(_finite(n.get("heading", 0.0), 1, f"{path}: nodes[{i}].heading")[0]))
        index[name] = i
    return nodes, xy, hd, index


def _topo_edges(path: Path, data: dict[str, Any], index: dict[str, int]
                ) -> list[tuple[int, int, float, float]]:
    """The edges (from, to, length > 0, heading) between known nodes."""
    edges = []
    for i, e in enumerate(_entries(data, "edges", path) if "edges" in data else []):
        where = f"{path}: edges[{i}]"
        if not isinstance(e, dict) or not {"from", "to", "length"} <= set(e):
            raise FormatError(f"{where} needs from, to and length (and optionally heading), "
                              f"got {short_repr(e)}")
        ends = []
        for key in ("from", "to"):
            if str(e[key]) not in index:
                raise FormatError(f"{where}.{key} names the unknown node {short_repr(e[key])}")
            ends.append(index[str(e[key])])
        length = float(_finite(e["length"], 1, f"{where}.length")[0])
        if length <= 0:
            raise FormatError(f"{where}.length must be > 0 (metres), got {length:g}")
        heading = float(_finite(e.get("heading", 0.0), 1, f"{where}.heading")[0])
        edges.append((ends[0], ends[1], length, heading))
    return edges


def _optional(node: dict[str, Any], key: str, where: str) -> float:
    """An optional coordinate: NaN when absent (or null), else a finite number."""
    if node.get(key) is None:
        return float("nan")
    return float(_finite(node[key], 1, where)[0])
