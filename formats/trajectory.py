"""Trajectory files: TUM (`stamp x y z qx qy qz qw`), exactly as evo and the TUM tools read it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loctool.pipeline.errors import FormatError
from loctool.pipeline.geometry import pose_matrices


def _parse_stamp_ns(text: str) -> int:
    neg = text.startswith("-")
    sec, _, frac = text.lstrip("-+").partition(".")
    if "e" in text.lower():  # scientific notation: float precision is all there is
        return int(round(float(text) * 1e9))
    ns = int(sec or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0)
    return -ns if neg else ns


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps_ns int64 (N,), positions (N, 3), quaternions x, y, z, w (N, 4)) of a TUM file."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        raise FormatError(f"cannot read trajectory {path}: {err.strerror}") from err
    stamps, rows = [], []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.replace(",", " ").split()
        if len(tok) != 8:
            raise FormatError(f"{path} line {lineno}: TUM trajectory files must have 8 entries "
                              f"per row (stamp x y z qx qy qz qw), found {len(tok)}")
        try:
            stamps.append(_parse_stamp_ns(tok[0]))
            rows.append([float(v) for v in tok[1:]])
        except ValueError as err:
            raise FormatError(f"{path} line {lineno}: not a number ({err})") from err
    if not rows:
        raise FormatError(f"{path} holds no poses")
    arr = np.array(rows)
    return np.array(stamps, np.int64), arr[:, :3], arr[:, 3:]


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


def _numbers(path: Path, what: str) -> np.ndarray:
    try:
        rows = [line.replace(",", " ").split() for line in Path(path).read_text().splitlines()
                if line.strip() and not line.lstrip().startswith("#")]
    except OSError as err:
        raise FormatError(f"cannot read {what} {path}: {err.strerror}") from err
    if not rows:
        raise FormatError(f"{path} holds no rows")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise FormatError(f"{path}: rows of different lengths {sorted(widths)}")
    try:
        return np.array(rows, float)
    except ValueError as err:
        raise FormatError(f"{path}: not a number ({err})") from err


def read_trajectory(path: Path, fmt: str = "auto", times: Path | None = None
                    ) -> tuple[np.ndarray, np.ndarray, str]:
    """(stamps in seconds (N,), poses (N, 4, 4), the format) of a TUM, KITTI (stamps from a
    times file, one per line, else the pose index), EuRoC CSV (ns stamps, w x y z) or g2o
    file (its vertices in id order; stamps from a times file, else the ids)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"trajectory {path} does not exist")
    if fmt == "auto":
        if path.suffix.lower() == ".csv":
            fmt = "euroc"
        elif path.suffix.lower() in (".g2o", ".graph"):
            fmt = "g2o"
        else:
            fmt = {8: "tum", 12: "kitti"}.get(_numbers(path, "trajectory").shape[1], "")
            if not fmt:
                raise FormatError(f"{path}: neither TUM (8 columns) nor KITTI (12); give "
                                  "the format (--est-format / --ref-format)")
    if fmt == "tum":
        st, pos, quat = read_tum(path)
        return st / 1e9, pose_matrices(pos, quat), fmt
    if fmt == "euroc":
        a = _numbers(path, "EuRoC trajectory")
        if a.shape[1] < 8:
            raise FormatError(f"{path}: an EuRoC CSV needs timestamp, p x y z, q w x y z")
        return a[:, 0] / 1e9, pose_matrices(a[:, 1:4], a[:, [5, 6, 7, 4]]), fmt
    if fmt == "kitti":
        a = _numbers(path, "KITTI trajectory")
        if a.shape[1] != 12:
            raise FormatError(f"{path}: KITTI poses have 12 numbers a row, found {a.shape[1]}")
        T = np.tile(np.eye(4), (len(a), 1, 1))
        T[:, :3, :] = a.reshape(-1, 3, 4)
        st = np.arange(len(a), dtype=float)
        if times is not None:
            st = _numbers(Path(times), "times file")[:, 0]
            if len(st) != len(a):
                raise FormatError(f"{times}: {len(st)} stamps for the {len(a)} poses of {path}")
        return st, T, fmt
    if fmt == "g2o":
        from .graphio import read_graph

        g = read_graph(path)
        T = np.tile(np.eye(4), (g.n, 1, 1))
        if g.dim == 2:
            c, s_ = np.cos(g.poses[:, 2]), np.sin(g.poses[:, 2])
            T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
            T[:, :2, 3] = g.poses[:, :2]
        else:
            T[:, :3, :3], T[:, :3, 3] = g.R, g.t
        st = np.asarray(g.ids, float)
        if times is not None:
            st = _numbers(Path(times), "times file")[:, 0]
            if len(st) != g.n:
                raise FormatError(f"{times}: {len(st)} stamps for the {g.n} vertices of {path}")
        return st, T, fmt
    raise FormatError(f"unknown trajectory format {fmt!r} (tum, kitti, euroc, g2o)")


def read_relations(path: Path) -> np.ndarray:
    """A relations file (Kümmerle et al.; Cartographer's text format): rows of
    `t1 t2 x y z roll pitch yaw`, stamps in seconds, angles in radians."""
    a = _numbers(Path(path), "relations file")
    if a.shape[1] != 8:
        raise FormatError(f"{path}: relations rows have 8 numbers (t1 t2 x y z roll pitch "
                          f"yaw), found {a.shape[1]}")
    return a


def write_errors_csv(path: Path, stamps_s: np.ndarray, *columns: np.ndarray) -> None:
    """evaluate's errors.csv: stamp (s) and the per-pose APE and RPE columns (RPE empty as
    nan where a pose starts no pair)."""
    names = ["stamp_s", "ape_translation_m", "ape_rotation_deg", "rpe_translation_m",
             "rpe_rotation_deg"]
    np.savetxt(path, np.column_stack([stamps_s, *columns]), delimiter=",",
               fmt=["%.9f"] + ["%.9g"] * len(columns), header=",".join(names), comments="")
