"""Pose-graph files: g2o (VERTEX_SE2 / EDGE_SE2, VERTEX_SE3:QUAT / EDGE_SE3:QUAT) and TORO
(VERTEX2 / EDGE2, VERTEX3 / EDGE3, EQUIV), read the way GTSAM's readG2o / load2D read them.

Information matrices: EDGE_SE2 lists the upper triangle row by row (I11 I12 I13 I22 I23
I33) in x, y, θ; TORO's EDGE2 lists I11 I12 I22 I33 I13 I23. EDGE_SE3:QUAT and EDGE3 list
the 6 × 6 upper triangle in g2o's translation-first order, which is swapped block-wise to
GTSAM's rotation-first tangent. EQUIV i j merges pose j into pose i. A file without vertex
lines starts from the poses composed along its consecutive edges from the origin. Written
files use %.17g: every double survives the round trip.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from loctool.pipeline.errors import FormatError
from loctool.pipeline.posegraph import PoseGraph, se2_compose

_TRI6 = np.triu_indices(6)


def _info_from_tri(vals: list[float], n: int) -> np.ndarray:
    M = np.zeros((n, n))
    M[np.triu_indices(n)] = vals
    return M + np.triu(M, 1).T


def _swap_blocks(M: np.ndarray) -> np.ndarray:
    """g2o's (t, r) ordering to GTSAM's (r, t)."""
    P = np.r_[3:6, 0:3]
    return M[np.ix_(P, P)]


#: tag -> (dimension, tokens a line needs at least: tag, ids and numbers)
_TAGS: dict[str, tuple[int, int]] = {
    "VERTEX_SE2": (2, 5), "VERTEX2": (2, 5), "VERTEX_SE3:QUAT": (3, 9), "VERTEX3": (3, 8),
    "EDGE_SE2": (2, 12), "EDGE2": (2, 12), "EDGE_SE3:QUAT": (3, 31), "EDGE3": (3, 30),
}


def _numbers(tok: list[str], first: int, count: int, path: Path, lineno: int) -> list[float]:
    """``count`` finite numbers from ``tok[first:]``: a NaN or inf would be optimised into a
    graph full of nan, so it is refused here with its line."""
    vals = [float(v) for v in tok[first:first + count]]
    if not all(map(math.isfinite, vals)):
        bad = next(v for v in vals if not math.isfinite(v))
        raise FormatError(f"{path} line {lineno}: {tok[0]} holds {bad!r}; every value of a "
                          "pose graph must be a finite number (fix or remove the line)")
    return vals


def _unit_quat(q: list[float], path: Path, lineno: int, tag: str) -> list[float]:
    """q (x, y, z, w) as given (scipy normalises it); a zero quaternion is no rotation."""
    if math.hypot(*q) < 1e-9:
        raise FormatError(f"{path} line {lineno}: {tag} has a zero quaternion (qx qy qz qw "
                          "all 0); a rotation needs a unit quaternion, e.g. 0 0 0 1")
    return q


def _parse_line(tok: list[str], path: Path, lineno: int
                ) -> tuple[str, int, int | None, list[float], np.ndarray | None]:
    """One vertex or edge line: (kind, id_a, id_b, pose or measurement, information)."""
    tag = tok[0]
    need = _TAGS[tag][1]
    if len(tok) < need:
        raise FormatError(f"{path} line {lineno}: malformed {tag} line: needs {need - 1} "
                          f"values after the tag, found {len(tok) - 1}")
    a = int(tok[1])
    if tag in ("VERTEX_SE2", "VERTEX2"):
        return "vertex", a, None, _numbers(tok, 2, 3, path, lineno), None
    if tag == "VERTEX_SE3:QUAT":
        v = _numbers(tok, 2, 7, path, lineno)
        return "vertex", a, None, v[:3] + _unit_quat(v[3:7], path, lineno, tag), None
    if tag == "VERTEX3":
        x, y, z, ro, pi, ya = _numbers(tok, 2, 6, path, lineno)
        q = Rotation.from_euler("ZYX", [ya, pi, ro]).as_quat()
        return "vertex", a, None, [x, y, z, *q], None
    b = int(tok[2])
    if tag == "EDGE_SE2":
        v = _numbers(tok, 3, 9, path, lineno)
        return "edge", a, b, v[:3], _info_from_tri(v[3:9], 3)
    if tag == "EDGE2":
        v = _numbers(tok, 3, 9, path, lineno)
        i11, i12, i22, i33, i13, i23 = v[3:9]
        M = np.array([[i11, i12, i13], [i12, i22, i23], [i13, i23, i33]])
        return "edge", a, b, v[:3], M
    if tag == "EDGE_SE3:QUAT":
        v = _numbers(tok, 3, 28, path, lineno)
        pose = v[:3] + _unit_quat(v[3:7], path, lineno, tag)
        return "edge", a, b, pose, _swap_blocks(_info_from_tri(v[7:28], 6))
    v = _numbers(tok, 3, 27, path, lineno)                    # EDGE3
    x, y, z, ro, pi, ya = v[:6]
    q = Rotation.from_euler("ZYX", [ya, pi, ro]).as_quat()
    return "edge", a, b, [x, y, z, *q], _swap_blocks(_info_from_tri(v[6:27], 6))


Edge = tuple[int, int, list[float], np.ndarray]


def read_graph(path: Path) -> PoseGraph:
    """A g2o or TORO file as a PoseGraph (2D or 3D by its lines). Refused with the line:
    non-finite values, zero quaternions, a vertex id given twice, and (when the file has
    vertex lines) an edge or EQUIV naming a vertex the file does not have."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{path} is not a text g2o/TORO file (byte {err.start} is not UTF-8 "
                          "text): check the path") from err
    except OSError as err:
        raise FormatError(f"cannot read {path}: {err.strerror}") from err
    dim, verts, edges, edge_line, equiv = _parse(text, path)
    if dim is None or not edges:
        raise FormatError(f"{path}: no pose-graph edges (EDGE_SE2, EDGE_SE3:QUAT, EDGE2, "
                          "EDGE3) found")
    _check_references(path, verts, edges, edge_line, equiv)
    merge: dict[int, int] = {}
    for a, b, _ in equiv:
        merge[b] = merge.get(a, a)
    edges = [(merge.get(i, i), merge.get(j, j), z, M) for i, j, z, M in edges]
    edges = [e for e in edges if e[0] != e[1]]
    for b in merge:
        verts.pop(b, None)
    if not edges:
        raise FormatError(f"{path}: no edge joins two different poses (self-edges, and "
                          "edges EQUIV merged into one pose, constrain nothing)")
    return _graph(dim, verts, edges)


def _parse(text: str, path: Path) -> tuple[int | None, dict[int, list[float]], list[Edge],
                                           list[int], list[tuple[int, int, int]]]:
    """The file's dimension, vertices, edges (with their line numbers) and EQUIV lines."""
    verts: dict[int, list[float]] = {}
    vert_line: dict[int, int] = {}
    edges: list[Edge] = []
    edge_line: list[int] = []
    equiv: list[tuple[int, int, int]] = []
    dim = None
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok or tok[0].startswith("#"):
            continue
        tag = tok[0]
        try:
            if tag in _TAGS:
                dim = _dim(dim, _TAGS[tag][0], path, lineno)
                kind, a, b, vals, M = _parse_line(tok, path, lineno)
                if kind == "vertex":
                    if a in verts:
                        raise FormatError(f"{path} line {lineno}: vertex {a} is defined "
                                          f"again (first on line {vert_line[a]}); give each "
                                          "vertex id once")
                    verts[a], vert_line[a] = vals, lineno
                elif b is not None and M is not None:           # an edge has both
                    edges.append((a, b, vals, M))
                    edge_line.append(lineno)
            elif tag == "EQUIV":
                equiv.append((int(tok[1]), int(tok[2]), lineno))
            # anything else (FIX, PARAMS_SE3OFFSET, landmarks) is no pose-graph edge
        except (IndexError, ValueError) as err:
            raise FormatError(f"{path} line {lineno}: malformed {tag} line ({err})") from err
    return dim, verts, edges, edge_line, equiv


def _check_references(path: Path, verts: dict[int, list[float]],
                      edges: list[Edge],
                      edge_line: list[int], equiv: list[tuple[int, int, int]]) -> None:
    """With vertex lines, every edge and EQUIV must name vertices the file defines (an
    unknown id would silently become a new pose); without them, EQUIV names edge ends."""
    known = set(verts) if verts else {e[0] for e in edges} | {e[1] for e in edges}
    what = "no VERTEX line" if verts else "no edge"
    if verts:
        for (a, b, _, _), lineno in zip(edges, edge_line):
            for v in (a, b):
                if v not in known:
                    raise FormatError(f"{path} line {lineno}: the edge {a} -> {b} names "
                                      f"vertex {v}, which has {what}; add the vertex or fix "
                                      "the id")
    for a, b, lineno in equiv:
        for v in (a, b):
            if v not in known:
                raise FormatError(f"{path} line {lineno}: EQUIV {a} {b} names vertex {v}, "
                                  f"which has {what}; fix the id or remove the line")


def _graph(dim: int, verts: dict[int, list[float]],
           edges: list[Edge]) -> PoseGraph:
    """The PoseGraph of parsed vertices and edges (poses composed where vertices lack)."""
    ids = sorted(set(verts) | {e[0] for e in edges} | {e[1] for e in edges})
    index = {v: k for k, v in enumerate(ids)}
    ii = np.array([index[e[0]] for e in edges], np.int64)
    jj = np.array([index[e[1]] for e in edges], np.int64)
    info = np.array([e[3] for e in edges], float)
    g = PoseGraph(dim, np.array(ids, np.int64), i=ii, j=jj, info=info)
    meas = np.array([e[2] for e in edges], float)
    missing = [v for v in ids if v not in verts]
    if dim == 2:
        g.z = meas
        g.z[:, 2] = (g.z[:, 2] + np.pi) % (2 * np.pi) - np.pi
        poses = np.array([verts.get(v, [np.nan] * 3) for v in ids], float)
        if missing:
            poses = _compose_2d(g, poses)
        g.poses = poses
    else:
        g.zt = meas[:, :3]
        g.zR = Rotation.from_quat(meas[:, 3:7]).as_matrix()
        P = np.array([verts.get(v, [np.nan] * 3 + [0, 0, 0, 1]) for v in ids], float)
        g.t, g.R = P[:, :3], Rotation.from_quat(P[:, 3:7]).as_matrix()
        if missing:
            _compose_3d(g)
    return g


def _dim(cur: int | None, new: int, path: Path, lineno: int) -> int:
    if cur is not None and cur != new:
        raise FormatError(f"{path} line {lineno}: mixes 2D and 3D poses")
    return new


def _compose_2d(g: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """Poses without a vertex line from the consecutive edges (i → i+1), from the origin."""
    out = poses.copy()
    if not np.isfinite(out[0]).all():
        out[0] = 0.0
    step = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(g.i, g.j)) if b == a + 1}
    for k in range(1, g.n):
        if np.isfinite(out[k]).all():
            continue
        e = step.get((k - 1, k))
        out[k] = se2_compose(out[k - 1], g.z[e]) if e is not None else out[k - 1]
    return out


def _compose_3d(g: PoseGraph) -> None:
    step = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(g.i, g.j)) if b == a + 1}
    if not np.isfinite(g.t[0]).all():
        g.t[0], g.R[0] = 0.0, np.eye(3)
    for k in range(1, g.n):
        if np.isfinite(g.t[k]).all():
            continue
        e = step.get((k - 1, k))
        if e is None:
            g.t[k], g.R[k] = g.t[k - 1], g.R[k - 1]
        else:
            g.t[k] = g.t[k - 1] + g.R[k - 1] @ g.zt[e]
            g.R[k] = g.R[k - 1] @ g.zR[e]


def write_graph(path: Path, g: PoseGraph) -> None:
    """The graph as g2o with full double precision (%.17g)."""
    f = "%.17g"
    lines = []
    if g.dim == 2:
        for v, p in zip(g.ids, g.poses):
            lines.append(f"VERTEX_SE2 {v} " + " ".join(f % x for x in p))
        iu = np.triu_indices(3)
        for a, b, z, M in zip(g.i, g.j, g.z, g.info):
            lines.append(f"EDGE_SE2 {g.ids[a]} {g.ids[b]} " + " ".join(f % x for x in z) + " "
                         + " ".join(f % x for x in M[iu]))
    else:
        q = Rotation.from_matrix(g.R).as_quat()
        for v, t, qq in zip(g.ids, g.t, q):
            lines.append(f"VERTEX_SE3:QUAT {v} " + " ".join(f % x for x in (*t, *qq)))
        zq = Rotation.from_matrix(g.zR).as_quat()
        P = np.r_[3:6, 0:3]
        for a, b, t, qq, M in zip(g.i, g.j, g.zt, zq, g.info):
            Mg = M[np.ix_(P, P)]            # back to g2o's translation-first order
            lines.append(f"EDGE_SE3:QUAT {g.ids[a]} {g.ids[b]} "
                         + " ".join(f % x for x in (*t, *qq)) + " "
                         + " ".join(f % x for x in Mg[_TRI6]))
    Path(path).write_text("\n".join(lines) + "\n")
