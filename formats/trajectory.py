"""Trajectory files: TUM (`stamp x y z qx qy qz qw`), exactly as evo and the TUM tools read it."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np

from loctool.pipeline.errors import FormatError, LoctoolError
from loctool.pipeline.geometry import pose_matrices

from .graphio import read_graph

log = logging.getLogger("loctool")


#: quaternions further than this from unit norm are normalised with a warning (files
#: rounded to 4 decimals are off by ~1e-4 and are normalised silently)
QUAT_NORM_TOLERANCE = 1e-3

#: the largest stamp int64 nanoseconds hold (year 2262), in seconds
_MAX_STAMP_S = 9.2e9


def _units_hint(seconds: float) -> str:
    """What a stamp too large for seconds probably is."""
    for limit, unit, factor in ((1e17, "nanoseconds", "1e9"), (1e14, "microseconds", "1e6"),
                                (1e11, "milliseconds", "1e3")):
        if abs(seconds) >= limit:
            return f"stamps look like {unit}: divide by {factor} (TUM stamps are seconds)"
    return "TUM stamps are seconds and int64 nanoseconds end in the year 2262"


def _parse_stamp_ns(text: str, path: Path | None = None, lineno: int = 0) -> int:
    """A stamp in seconds as int64 nanoseconds, exact for decimal text."""
    where = f"{path} line {lineno}: " if path is not None else ""
    value = float(text)
    if not math.isfinite(value):
        raise FormatError(f"{where}stamp {text!r} is not a finite number of seconds")
    if abs(value) > _MAX_STAMP_S:
        raise FormatError(f"{where}stamp {text} is too large for seconds; "
                          + _units_hint(value))
    neg = text.startswith("-")
    sec, _, frac = text.lstrip("-+").partition(".")
    if "e" in text.lower():  # scientific notation: float precision is all there is
        return int(round(value * 1e9))
    ns = int(sec or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0)
    return -ns if neg else ns


def _read_text(path: Path, what: str) -> str:
    """A text file's contents; unreadable or binary files as one-line FormatErrors."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise FormatError(f"{path} is not a text {what} (byte {err.start} is not UTF-8 "
                          f"text): check the path; a {what} is a text file") from err
    except OSError as err:
        raise FormatError(f"cannot read {what} {path}: {err.strerror}") from err


def _check_finite(path: Path, values: np.ndarray, lines: np.ndarray, what: str) -> None:
    """Refuse NaN and inf with the first line that has one: they poison every metric."""
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        k = int(np.argmax(bad))
        raise FormatError(f"{path} line {lines[k]}: {what} holds a non-finite value "
                          f"({values[k][~np.isfinite(values[k])][0]}); every number must be "
                          "finite (fix or remove the line)")


def _unit_quaternions(path: Path, quat: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Quaternions normalised; a zero one is refused with its line, and norms further than
    QUAT_NORM_TOLERANCE from 1 are reported in one warning (how many, the worst)."""
    norm = np.linalg.norm(quat, axis=1)
    zero = norm < 1e-9
    if zero.any():
        raise FormatError(f"{path} line {lines[int(np.argmax(zero))]}: zero quaternion (qx qy "
                          "qz qw all 0); an orientation needs a unit quaternion, e.g. 0 0 0 1")
    off = np.abs(norm - 1.0)
    far = off > QUAT_NORM_TOLERANCE
    if far.any():
        k = int(np.argmax(off))
        log.warning("%s: %d of %d quaternions are not unit length (worst norm %.6g, line %d); "
                    "normalised", path, int(far.sum()), len(norm), norm[k], lines[k])
    return quat / norm[:, None]


def _time_order(path: Path, stamps: np.ndarray, rows: np.ndarray, lines: np.ndarray,
                keep_duplicates: bool = False, unit: str = "s") -> np.ndarray:
    """The row order to use: sorted by stamp (with a warning when the file is not), exact
    duplicate rows dropped (with a warning), and two different poses at one stamp refused
    (naming both lines) unless ``keep_duplicates`` (evo keeps both)."""
    order = np.argsort(stamps, kind="stable")
    if np.any(np.diff(stamps) < 0):
        k = int(np.argmax(np.diff(stamps) < 0)) + 1
        log.warning("%s: stamps go backwards (first at line %d); the poses are sorted by "
                    "stamp", path, lines[k])
    st, rw = stamps[order], rows[order]
    same = np.flatnonzero(st[1:] == st[:-1]) + 1
    if same.size == 0:
        return order
    exact = np.all(rw[same] == rw[same - 1], axis=1)
    if not keep_duplicates and not exact.all():
        k = int(same[np.argmax(~exact)])
        raise FormatError(f"{path} line {lines[order[k]]}: stamp {_stamp_text(st[k], unit)} "
                          f"again (first on line {lines[order[k - 1]]}) with a different "
                          "pose; one instant cannot "
                          "have two poses: remove one of the rows (loctool evaluate: "
                          "--keep-duplicate-stamps keeps both, as evo does)")
    if exact.any():
        log.warning("%s: %d exact duplicate rows (same stamp and pose) dropped", path,
                    int(exact.sum()))
        order = np.delete(order, same[exact])
    return order


def _stamp_text(stamp: float, unit: str) -> str:
    return f"{format_stamp(int(stamp))} s" if unit == "ns" else f"{stamp:.9g} {unit}"


def read_tum(path: Path, keep_duplicates: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps_ns int64 (N,), positions (N, 3), unit quaternions x, y, z, w (N, 4)) of a
    TUM file, sorted by stamp. Refused with the line: non-finite values, zero quaternions,
    stamps too large for seconds (the unit they look like is named), two poses at one stamp
    (unless ``keep_duplicates``)."""
    path = Path(path)
    text = _read_text(path, "trajectory")
    stamps, rows, linenos = [], [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.replace(",", " ").split()
        if len(tok) != 8:
            raise FormatError(f"{path} line {lineno}: TUM trajectory files must have 8 entries "
                              f"per row (stamp x y z qx qy qz qw), found {len(tok)}")
        try:
            stamps.append(_parse_stamp_ns(tok[0], path, lineno))
            rows.append([float(v) for v in tok[1:]])
        except ValueError as err:
            raise FormatError(f"{path} line {lineno}: not a number ({err})") from err
        linenos.append(lineno)
    if not rows:
        raise FormatError(f"{path} holds no poses")
    arr, lines = np.array(rows), np.array(linenos)
    _check_finite(path, arr, lines, "the pose")
    st = np.array(stamps, np.int64)
    order = _time_order(path, st, arr, lines, keep_duplicates, "ns")
    st, arr, lines = st[order], arr[order], lines[order]
    return st, arr[:, :3], _unit_quaternions(path, arr[:, 3:], lines)


def format_stamp(ns: int) -> str:
    """Seconds with 9 decimals from int64 nanoseconds, without float rounding."""
    sign = "-" if ns < 0 else ""
    ns = abs(int(ns))
    return f"{sign}{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def write_tum(path: Path, stamps_ns: np.ndarray, positions: np.ndarray,
              quaternions: np.ndarray) -> None:
    """Exactly TUM: 8 columns, stamp in seconds with 9 decimals, nothing else."""
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    quat = np.asarray(quaternions, np.float64).reshape(-1, 4)
    with open(path, "w") as fh:
        for s, p, q in zip(np.asarray(stamps_ns, np.int64), pos, quat):
            fh.write(f"{format_stamp(int(s))} {p[0]:.9f} {p[1]:.9f} {p[2]:.9f} "
                     f"{q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}\n")


def write_kitti(path: Path, poses: np.ndarray) -> None:
    """KITTI odometry format: the first three rows of each 4 × 4 pose, 12 numbers a line."""
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)[:, :3, :].reshape(-1, 12)
    np.savetxt(path, P, fmt="%.9e")


def _all_numbers(tok: list[str]) -> bool:
    try:
        [float(v) for v in tok]
    except ValueError:
        return False
    return True


def _numbers(path: Path, what: str) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a whitespace- or comma-separated numeric text file and their line
    numbers; rows of another width, words and non-finite values refused with the line."""
    text = _read_text(Path(path), what)
    rows, lines = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        if line.strip() and not line.lstrip().startswith("#"):
            rows.append(line.replace(",", " ").split())
            lines.append(lineno)
    if not rows:
        raise FormatError(f"{path} holds no rows")
    width = len(rows[0])
    for tok, lineno in zip(rows, lines):
        if len(tok) != width:
            raise FormatError(f"{path} line {lineno}: {len(tok)} values where the first row "
                              f"(line {lines[0]}) has {width}; every row needs the same columns")
    try:
        a = np.array(rows, float)
    except ValueError as err:
        k = next(k for k, tok in enumerate(rows) if not _all_numbers(tok))
        raise FormatError(f"{path} line {lines[k]}: not a number ({err})") from err
    _check_finite(Path(path), a, np.array(lines), f"the {what}")
    return a, np.array(lines)


def read_trajectory(path: Path, fmt: str = "auto", times: Path | None = None,
                    keep_duplicates: bool = False) -> tuple[np.ndarray, np.ndarray, str]:
    """(stamps in seconds (N,), poses (N, 4, 4), the format) of a TUM, KITTI (stamps from a
    times file, one per line, else the pose index), EuRoC CSV (ns stamps, w x y z) or g2o
    file (its vertices in id order; stamps from a times file, else the ids). Every reader
    refuses non-finite values and degenerate rotations with the line, sorts by stamp and
    refuses two poses at one stamp unless ``keep_duplicates``."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"trajectory {path} does not exist")
    if fmt == "auto":
        fmt = _sniff(path)
    if fmt == "tum":
        st, pos, quat = read_tum(path, keep_duplicates)
        return st / 1e9, pose_matrices(pos, quat), fmt
    if fmt == "euroc":
        st_s, T = _read_euroc(path, keep_duplicates)
        return st_s, T, fmt
    if fmt in ("kitti", "g2o"):
        T, ids = _read_kitti(path) if fmt == "kitti" else _read_g2o_vertices(path)
        if times is None:
            return ids, T, fmt
        st_s, T = _with_times(Path(times), T, path, keep_duplicates)
        return st_s, T, fmt
    raise FormatError(f"unknown trajectory format {fmt!r} (tum, kitti, euroc, g2o)")


def _read_euroc(path: Path, keep_duplicates: bool) -> tuple[np.ndarray, np.ndarray]:
    """An EuRoC ground-truth CSV: stamps (s) and poses from its ns stamps, p and q w x y z."""
    a, lines = _numbers(path, "EuRoC trajectory")
    if a.shape[1] < 8:
        raise FormatError(f"{path}: an EuRoC CSV needs timestamp, p x y z, q w x y z")
    order = _time_order(path, a[:, 0], a[:, 1:8], lines, keep_duplicates, "ns")
    a, lines = a[order], lines[order]
    quat = _unit_quaternions(path, a[:, [5, 6, 7, 4]], lines)
    return a[:, 0] / 1e9, pose_matrices(a[:, 1:4], quat)


def _read_kitti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI poses (12 numbers a row, checked rigid) and their indices as stamps."""
    a, lines = _numbers(path, "KITTI trajectory")
    if a.shape[1] != 12:
        raise FormatError(f"{path}: KITTI poses have 12 numbers a row, found {a.shape[1]}")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    _check_rotations(path, T[:, :3, :3], lines)
    return T, np.arange(len(a), dtype=float)


def _read_g2o_vertices(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A pose graph's vertices as poses (in id order) and their ids as stamps."""
    g = read_graph(path)
    T = np.tile(np.eye(4), (g.n, 1, 1))
    if g.dim == 2:
        c, s_ = np.cos(g.poses[:, 2]), np.sin(g.poses[:, 2])
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
        T[:, :2, 3] = g.poses[:, :2]
    else:
        T[:, :3, :3], T[:, :3, 3] = g.R, g.t
    return T, np.asarray(g.ids, float)


def _sniff(path: Path) -> str:
    """The trajectory format by extension, else by the column count."""
    if path.suffix.lower() == ".csv":
        return "euroc"
    if path.suffix.lower() in (".g2o", ".graph"):
        return "g2o"
    fmt = {8: "tum", 12: "kitti"}.get(_numbers(path, "trajectory")[0].shape[1], "")
    if not fmt:
        raise FormatError(f"{path}: neither TUM (8 columns) nor KITTI (12); give "
                          "the format (--est-format / --ref-format)")
    return fmt


def _check_rotations(path: Path, R: np.ndarray, lines: np.ndarray) -> None:
    """Refuse rotation blocks that are no rotation (det far from 1: zeros, a reflection)."""
    det = np.linalg.det(R)
    bad = np.abs(det - 1.0) > 1e-2
    if bad.any():
        k = int(np.argmax(bad))
        raise FormatError(f"{path} line {lines[k]}: the rotation part has determinant "
                          f"{det[k]:.6g}, not 1; each row needs r11 r12 r13 tx r21 ... of a "
                          "rigid transform")


def _with_times(times: Path, T: np.ndarray, path: Path, keep_duplicates: bool
                ) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (s) from a times file, one a line, for the poses T; sorted and checked."""
    a, lines = _numbers(times, "times file")
    if len(a) != len(T):
        raise FormatError(f"{times}: {len(a)} stamps for the {len(T)} poses of {path}")
    st = a[:, 0]
    order = _time_order(times, st, T.reshape(len(T), -1), lines, keep_duplicates)
    return st[order], T[order]


def read_relations(path: Path) -> np.ndarray:
    """A relations file (Kümmerle et al.; Cartographer's text format): rows of
    `t1 t2 x y z roll pitch yaw`, stamps in seconds, angles in radians (non-finite values
    refused with the line)."""
    a, _ = _numbers(Path(path), "relations file")
    if a.shape[1] != 8:
        raise FormatError(f"{path}: relations rows have 8 numbers (t1 t2 x y z roll pitch "
                          f"yaw), found {a.shape[1]}")
    return a


def read_rigid_transform(path: Path, where: str, error: type[LoctoolError] = FormatError
                         ) -> np.ndarray:
    """A 4 × 4 rigid transform from a text file of 16 numbers (rows of the matrix); not
    16 numbers, non-finite values or a last row other than 0 0 0 1 are raised as ``error``
    naming ``where`` (the option or file that gave it)."""
    try:
        T = np.loadtxt(path).reshape(4, 4)
    except ValueError as err:
        raise error(f"{where}: needs 16 numbers (a 4×4 matrix)") from err
    if not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise error(f"{where}: needs a finite rigid 4×4 transform (last row 0 0 0 1)")
    return T
