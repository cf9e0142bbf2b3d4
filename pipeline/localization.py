"""The contract every localization method keeps: what it is given, what it returns, and the
pieces the methods share (the initial pose, the errors against the truth, the figures).

A method is a :class:`LocalizationMethod`: its name and help text, the map kinds it accepts,
the config sections it reads, and ``run(request, cfg, rng, progress) -> StageResult``. The
registry (``pipeline.methods.METHODS``) is what `loctool localize --method` offers; adding a
method is its module (with ``METHOD``), its config file, its tests, and its line there.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .beacons import BeaconConfig, detections, first_fix
from .errors import DataError, UsageError
from .geometry import quat_to_yaw
from .gridmap import OccupancyGrid, check_grid_size, rasterise_segments, resample_grid, select_beams
from .linemap import LineMap
from .metrics import planar_errors, pose_errors
from .progress import Progress
from .results import Figure, StageResult
from .sensors import ScanMotion, planar_mount, scan_motion, truth_at
from .streams import Dataset, Stream

if TYPE_CHECKING:       # the topological method's own module imports this one
    from .topological import TopoMap

F64 = NDArray[np.float64]
log = logging.getLogger("loctool")

#: the map kinds, as `loctool localize --map` recognises them by their keys, in words
MAP_KINDS = {"grid": "an occupancy grid (map_server map.yaml)", "world": "a world file",
             "lines": "a line map (map_lines.yaml)", "beacons": "a beacon map",
             "topological": "a topological map"}


@dataclass(frozen=True)
class MapInput:
    """A map as formats/ read it: its kind and the one object of that kind (a world file
    carries walls and beacons; a line map its features' credibility)."""

    kind: str
    source: str
    grid: OccupancyGrid | None = None
    segments: F64 | None = None        # world walls, (K, 4)
    beacons: F64 | None = None         # (M, 3) x, y, radius
    line_map: LineMap | None = None
    credibility: F64 | None = None
    topo: TopoMap | None = None


@dataclass(frozen=True)
class LocalizeRequest:
    """One localization run: the log's streams, the map, the start, what to snapshot.

    ``initial_pose``: x, y, θ in the map, or None (the method's default: a global start, the
    config's pose or the first ground-truth pose); ``fix_beacons``: with ``--initial-pose
    triangulation``, the beacons a ToTal fix is taken from; ``read_strings``: reads a
    std_msgs/String topic of the log (I/O stays in formats/)."""

    dataset: Dataset
    map: MapInput
    initial_pose: tuple[float, float, float] | None = None
    fix_beacons: F64 | None = None
    snapshot_s: tuple[float, ...] = ()
    read_strings: Callable[[str], list[tuple[int, str]]] | None = None


Run = Callable[[LocalizeRequest, Any, np.random.Generator, Progress], StageResult]


@dataclass(frozen=True)
class LocalizationMethod:
    """A method `loctool localize` offers: ``sections`` are (name, config class, doc) of the
    config sections it reads, added to the localize stage's config."""

    name: str
    help: str
    map_kinds: tuple[str, ...]
    sections: tuple[tuple[str, type, str], ...]
    run: Run = field(repr=False)

    def check_map(self, kind: str, source: str) -> None:
        """A usage error naming what the method needs when the map is of another kind."""
        if kind not in self.map_kinds:
            names = [MAP_KINDS[k] for k in self.map_kinds]
            needs = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
            raise UsageError(f"--method {self.name} cannot use the {kind} map {source}: it "
                             f"needs {needs}")


def occupancy(m: MapInput, resolution: float, resample: bool) -> OccupancyGrid:
    """The map as an occupancy grid: a world's walls or a line map's segments rasterised at
    ``resolution``; a map_server map as it is, or resampled to ``resolution`` when
    ``resample`` (the grid belief's cells must be the map's)."""
    if m.grid is not None:
        if not resample or abs(m.grid.resolution - resolution) < 1e-9:
            return m.grid
        log.info("map resolution %.3f m resampled to the belief's %.3f m", m.grid.resolution,
                 resolution)
        scale = m.grid.resolution / resolution
        check_grid_size(m.grid.shape[1] * scale, m.grid.shape[0] * scale,
                        f"{m.source} resampled to {resolution:g} m")
        return resample_grid(m.grid, resolution)
    if m.segments is not None:
        return rasterise_segments(m.segments, resolution)
    if m.line_map is not None:
        seg = np.column_stack([m.line_map.p0, m.line_map.p1])
        seg = seg[np.all(np.isfinite(seg), axis=1)]
        if not len(seg):
            raise DataError(f"{m.source}: the line map has no segment end points (p0, p1) to "
                            "rasterise")
        return rasterise_segments(seg, resolution)
    raise UsageError(f"{m.source} is a {m.kind} map; an occupancy grid needs a map_server "
                     "map.yaml, a world file or a line map")


def start_pose(req: LocalizeRequest, configured: tuple[float, float, float] | None,
               stamps: NDArray[np.int64]) -> tuple[F64, str]:
    """A known start: --initial-pose, else the config's pose, else the first ground-truth
    pose; (pose, where it came from). A usage error when there is none."""
    if req.initial_pose is not None:
        return np.asarray(req.initial_pose, float), "--initial-pose"
    if configured is not None:
        return np.asarray(configured, float), "the config"
    truth = truth_at(req.dataset, stamps[:1])
    if truth is not None:
        return truth[0], "the first ground-truth pose"
    raise UsageError("give the initial pose: --initial-pose x,y,theta (or the method's "
                     "initial_pose key); the log has no ground truth to take it from")


def trajectory_figure(poses: F64, covariances: F64 | None, truth: F64 | None, title: str,
                      label: str, segments: F64 | None = None) -> Figure:
    """localize.png: the estimate (3σ ellipses every 2 m) over the truth and the map."""
    return Figure("trajectory", {
        "est_xy": poses[:, :2], "covs": covariances,
        "truth_xy": None if truth is None else truth[:, :2], "every_m": 2.0,
        "title": title, "label": label, "map_segments": segments})


def errors(motion: ScanMotion, ds: Dataset, poses: F64) -> F64 | None:
    """(S, 3) estimate − truth at the scans, or None without ground truth."""
    truth = truth_at(ds, motion.stamps)
    return None if truth is None else pose_errors(poses, truth)


def path_distance(deltas: F64) -> F64:
    """Distance travelled at each scan (S,), from the odometry deltas."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(deltas[1:, 0], deltas[1:, 1]))])


@dataclass(frozen=True)
class KnownStart:
    """Where a filter from a known pose starts: the scans from there on (the motion trimmed
    when a ToTal fix came later than the first scan), the pose and its covariance, and
    ``first``, the index of that scan in the untrimmed selection."""

    motion: ScanMotion
    pose: F64
    covariance: F64
    first: int = 0


def known_start(req: LocalizeRequest, motion: ScanMotion, mount: tuple[float, float, float],
                configured: tuple[float, float, float] | None,
                sigma: tuple[float, float, float], beacon_cfg: BeaconConfig) -> KnownStart:
    """The start of the EKF and of triangulation: a ToTal fix when ``req.fix_beacons`` is
    given (the run then starts at that scan), else :func:`start_pose`."""
    if req.fix_beacons is None:
        pose, origin = start_pose(req, configured, motion.stamps)
        log.info("initial pose from %s: %s", origin, np.round(pose, 3))
        return KnownStart(motion, pose, np.diag(np.square(sigma)))
    det, bcfg = detections(motion.scans, motion.index, beacon_cfg)
    k0, pose, cov = first_fix(det, req.fix_beacons, mount, bcfg)
    deltas = motion.deltas[k0:].copy()
    deltas[0] = 0.0
    trimmed = dataclasses.replace(motion, index=motion.index[k0:], stamps=motion.stamps[k0:],
                                  deltas=deltas, delta_covs=motion.delta_covs[k0:])
    return KnownStart(trimmed, pose, cov + np.diag([1e-6, 1e-6, 1e-6]), k0)


def associated_errors(stamps: NDArray[np.int64], poses: F64, gt: Stream
                      ) -> tuple[NDArray[np.int64], F64]:
    """(estimate indices, errors x, y, θ) against the ground-truth messages nearest in time
    (within 50 ms): how the EKF and triangulation runs are judged."""
    yaw = quat_to_yaw(np.asarray(gt["orientation"]))
    return planar_errors(stamps, poses, np.asarray(gt.stamps),
                         np.asarray(gt["position"])[:, :2], yaw)


@dataclass(frozen=True)
class BeamInputs:
    """What the grid and MCL filters read from a log: the scans' motion, the laser's mounting,
    ``beams`` evenly spaced beams of each scan (angles in base_link, ranges: NaN unusable,
    +inf no return) and the start: None (global) or (pose, its standard deviations)."""

    motion: ScanMotion
    mount: tuple[float, float, float]
    angles: F64
    ranges: F64
    range_max: float
    initial: tuple[F64, F64] | None


def beam_inputs(req: LocalizeRequest, cfg: Any, method: str, beams: int,
                initial_sigma: tuple[float, float, float]) -> BeamInputs:
    """The scans, motion and beams a grid or MCL run works on (logged)."""
    ds = req.dataset
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    mount = planar_mount(ds, cfg.robot, motion.scans)
    ang, rng_, rmax = select_beams(motion.scans, motion.index, beams, mount[2])
    initial = None if req.initial_pose is None else (np.asarray(req.initial_pose, float),
                                                     np.asarray(initial_sigma, float))
    log.info("%s localization from %s over %d scans (%d beams each)", method,
             "an unknown start" if initial is None else f"pose {list(req.initial_pose or ())}",
             motion.stamps.size, beams)
    return BeamInputs(motion, mount, ang, rng_, float(np.nanmax(rmax)), initial)
