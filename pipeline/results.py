"""What a stage runner returns: its figures and artefacts as data, for formats/ to write.

Every stage is one library call (``localize(...)``, ``build_grid_map(...)``, …) that returns
a :class:`StageResult`. It holds the numbers (metrics, trajectory, covariances, tables,
arrays, maps, graphs) and descriptions of its figures; ``loctool.formats.results`` writes
them into the run folder (and ``result.mcap`` from the same objects). Nothing here touches a
file, so a runner can be called and checked from Python without a run folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .geometry import yaw_to_quat
from .gridmap import OccupancyGrid
from .linemap import LineMap
from .posegraph import PoseGraph

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Table:
    """Rows of a CSV file: ``columns`` in order, name → values (N,), and the printf format
    of each (``%d``, ``%.4f``, ``%s``; None: ``str``). ``crlf`` ends rows with \\r\\n, as
    Python's csv module does (the files that always had it keep it)."""

    columns: dict[str, Any]
    formats: dict[str, str | None] = field(default_factory=dict)
    crlf: bool = False

    def __len__(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


@dataclass(frozen=True)
class Figure:
    """A figure to draw: ``kind`` names a drawing of ``loctool.formats.plots`` (trajectory,
    belief, slam, lines, line_map, topological, pose_graph, evaluation, square_path) and
    ``args`` are its keyword arguments (arrays and titles, no file names)."""

    kind: str
    args: dict[str, Any]


@dataclass(frozen=True)
class Trajectory:
    """Poses of base_link at int64 ns stamps: positions (N, 3), quaternions x y z w (N, 4);
    ``matrices`` (N, 4, 4): the same poses as the stage computed them, when it did so as
    matrices (trajectory_kitti.txt is written from them, digit for digit)."""

    stamps: NDArray[np.int64]
    positions: F64
    quaternions: F64
    matrices: F64 | None = field(default=None, repr=False)

    @classmethod
    def planar(cls, stamps: NDArray[np.int64], poses: F64) -> Trajectory:
        """From (N, 3) x, y, θ poses (z = 0)."""
        p = np.asarray(poses, float)
        return cls(np.asarray(stamps, np.int64),
                   np.column_stack([p[:, :2], np.zeros(len(p))]), yaw_to_quat(p[:, 2]))


@dataclass(frozen=True)
class Segments:
    """Line segments (K, 4) x0 y0 x1 y1 in the map frame, shown as one marker layer."""

    segments: F64
    rgba: tuple[float, float, float, float] = (0.9, 0.1, 0.1, 1.0)
    width: float = 0.03


@dataclass(frozen=True)
class LineMapArtefact:
    """A line map and each feature's credibility (map_lines.yaml, /map_lines)."""

    map: LineMap
    credibility: F64


@dataclass(frozen=True)
class PointMap:
    """A 3D point map (map.ply), already thinned as the stage wants it."""

    points: F64


@dataclass
class StageResult:
    """Everything a stage run produced. Only ``metrics`` and ``summary`` are required; each
    other field, when set, becomes its artefact (see ``loctool.formats.results``):

    - ``trajectory`` → trajectory.tum (``kitti``: also trajectory_kitti.txt; /tf, /path)
    - ``covariances`` (N, 3, 3) or (N, 6, 6) → covariances.npy (and /pose)
    - ``grid`` → map.yaml + map.pgm + map.png (and /map)
    - ``line_map`` → map_lines.yaml (and /map_lines); ``graph`` → graph.g2o;
      ``cloud`` → map.ply
    - ``tables`` name → CSV; ``arrays`` name.npy → .npy, name.txt → text matrix;
      ``documents`` name → (comment, mapping) → YAML; ``figures`` name → PNG
    - ``markers`` topic → Segments → result.mcap marker layers (/loop_closures)
    """

    metrics: dict[str, Any]
    summary: str
    trajectory: Trajectory | None = None
    kitti: bool = False
    covariances: F64 | None = None
    grid: OccupancyGrid | None = None
    line_map: LineMapArtefact | None = None
    graph: PoseGraph | None = None
    cloud: PointMap | None = None
    tables: dict[str, Table] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    documents: dict[str, tuple[str, Any]] = field(default_factory=dict)
    figures: dict[str, Figure] = field(default_factory=dict)
    markers: dict[str, Segments] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)      # logged at info level
    warnings: list[str] = field(default_factory=list)   # logged as warnings
