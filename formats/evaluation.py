"""What `loctool evaluate` reads: a trajectory from a file (TUM, KITTI, EuRoC, g2o) or from
a log (a pose topic, or a tf edge), and the estimate's (x, y, θ) covariances for the NEES.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from loctool.pipeline.errors import DataError
from loctool.pipeline.evaluate import PoseTrack
from loctool.pipeline.geometry import pose_matrices
from loctool.pipeline.streams import Dataset, TfBuffer

from . import load_dataset
from .trajectory import read_trajectory

F64 = NDArray[np.float64]
log = logging.getLogger("loctool")


def read_pose_track(path: Path, fmt: str = "auto", times: Path | None = None,
                    topic: str | None = None, tf: tuple[str, str] | None = None,
                    keep_duplicates: bool = False) -> PoseTrack:
    """A trajectory file (see :func:`loctool.formats.trajectory.read_trajectory`), or with
    ``topic`` or ``tf`` (parent, child) a log's pose topic or tf edge."""
    if topic is None and not tf:
        stamps, poses, origin = read_trajectory(path, fmt, times, keep_duplicates)
    else:
        stamps, poses, origin = read_log_trajectory(path, topic, tf)
    return PoseTrack(str(path), Path(path).name, stamps, poses, origin)


def read_log_trajectory(path: Path, topic: str | None, tf: tuple[str, str] | None
                        ) -> tuple[F64, F64, str]:
    """A log's trajectory, from ``topic`` (PoseStamped, PoseWithCovarianceStamped, Odometry)
    or else the tf edge ``tf`` (CHILD's pose in PARENT at every tf stamp): (stamps s, poses
    4 × 4, where from). Poses holding NaN/inf or a zero quaternion are left out (warned)."""
    ds = load_dataset(path)
    if topic is not None:
        stamps, pos, quat, origin = _from_topic(path, ds, topic)
    else:
        stamps, pos, quat, origin = _from_tf(path, ds, tf or ("", ""))
    stamps, pos, quat = _usable_poses(path, origin, stamps, pos, quat)
    return stamps / 1e9, pose_matrices(pos, quat), origin


def _from_topic(path: Path, ds: Dataset, topic: str
                ) -> tuple[NDArray[np.int64], F64, F64, str]:
    """The poses of a pose topic (stamps ns, positions, quaternions, where from)."""
    s = ds.streams.get(topic)
    if s is None or "position" not in s.columns:
        have = [t for t, x in ds.streams.items() if "position" in x.columns]
        raise DataError(f"{path}: no pose topic {topic}; pose topics: "
                        f"{', '.join(have) or 'none'}")
    return (np.asarray(s.stamps, np.int64), np.asarray(s["position"]),
            np.asarray(s["orientation"]), f"topic {topic} ({s.msgtype})")


def _from_tf(path: Path, ds: Dataset, tf: tuple[str, str]
             ) -> tuple[NDArray[np.int64], F64, F64, str]:
    """CHILD's pose in PARENT at every stamp of the log's tf messages."""
    tfs = ds.streams.get("tf")
    if tfs is None:
        raise DataError(f"{path}: no tf messages; use --topic")
    stamps = np.unique(np.asarray(tfs.stamps, np.int64))
    pos, quat, ok = TfBuffer(tfs, ds.frames).lookup(tf[0], tf[1], stamps)
    if not ok.any():
        raise DataError(f"{path}: tf {tf[0]} -> {tf[1]} has no pose at any tf stamp")
    return stamps[ok], pos[ok], quat[ok], f"tf {tf[0]} -> {tf[1]}"


def _usable_poses(path: Path, origin: str, stamps: NDArray[np.int64], pos: F64, quat: F64
                  ) -> tuple[NDArray[np.int64], F64, F64]:
    """A log's poses without those holding NaN/inf or a zero quaternion (a message cannot
    be fixed by hand as a file's line can: they are left out, with a warning)."""
    pos, quat = np.asarray(pos, float), np.asarray(quat, float)
    ok = (np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1)
          & (np.linalg.norm(np.nan_to_num(quat), axis=1) > 1e-9))
    if not ok.any():
        raise DataError(f"{path}: no pose of {origin} is finite with a nonzero quaternion")
    if not ok.all():
        log.warning("%s: %d of %d poses of %s hold NaN/inf or a zero quaternion and are left "
                    "out", path, int((~ok).sum()), len(ok), origin)
    return stamps[ok], pos[ok], quat[ok]


def read_covariances(cov_path: Path | None, est_path: Path, n: int) -> F64 | None:
    """The estimate's (n, 3, 3) covariances: the given file, or covariances.npy beside the
    estimate when it holds one per pose (else None; a bad one found there is warned of and
    left out, a bad one given is refused)."""
    path = cov_path or est_path.parent / "covariances.npy"
    if cov_path is None and not path.is_file():
        return None
    try:
        C = np.load(path)
    except (OSError, ValueError, EOFError) as err:
        raise DataError(f"cannot read covariances {path}: {err}") from err
    if not isinstance(C, np.ndarray):           # an .npz archive
        raise DataError(f"{path}: covariances must be one .npy array of shape (n, 3, 3)")
    if C.shape != (n, 3, 3):
        if cov_path is None:
            return None
        raise DataError(f"{path}: covariances of shape {C.shape}; the estimate has {n} "
                        "poses, so (n, 3, 3) x, y, θ covariances are needed")
    try:
        _check_covariances(path, np.asarray(C, float))
    except DataError as err:
        if cov_path is not None:
            raise
        log.warning("%s; no NEES computed", err)    # found beside EST, not asked for
        return None
    return C


def _check_covariances(path: Path, C: F64) -> None:
    """Covariances must be finite, symmetric and positive semi-definite (a singular one,
    such as a dead-reckoning start known exactly, is left out of the NEES)."""
    finite = np.isfinite(C).all(axis=(1, 2))
    if not finite.all():
        raise DataError(f"{path}: covariance {int(np.argmax(~finite))} holds NaN or inf; "
                        "NEES needs finite covariances")
    scale = np.maximum(np.abs(C).max(axis=(1, 2)), 1e-300)
    asym = np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale
    if asym.any():
        raise DataError(f"{path}: covariance {int(np.argmax(asym))} is not symmetric")
    psd = np.linalg.eigvalsh(C).min(axis=1) >= -1e-9 * scale
    if not psd.all():
        raise DataError(f"{path}: covariance {int(np.argmax(~psd))} is not positive "
                        "semi-definite (a negative variance); fix the file or drop "
                        "--covariances")
