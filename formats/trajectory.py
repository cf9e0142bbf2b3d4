"""Trajectory files: TUM (`stamp x y z qx qy qz qw`), exactly as evo and the TUM tools read it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from loctool.pipeline.errors import FormatError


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
