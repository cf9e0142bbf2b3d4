"""Occupancy grids: the map that grid Markov localization and MCL read.

Cells are indexed ``[row, col]`` with row 0 at the *lowest* y (the map frame's convention;
the image files store the top row first, and `formats.gridmap` flips). ``origin`` is the
map-frame pose of the lower-left corner of cell (0, 0), as in ROS map_server's map.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from .errors import DataError
from .worlds import World

F64 = NDArray[np.float64]

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
GRID_FORMAT_VERSION = 1


#: the largest occupancy grid loctool reads or rasterises: 10^8 cells (10000 × 10000, a
#: 500 m square at 5 cm), far above any real map; a larger one is refused before anything
#: is allocated (a PGM header claiming 200000 × 200000 pixels would need 40 GB)
MAX_GRID_CELLS = 100_000_000


def check_grid_size(width: float, height: float, source: str) -> None:
    """Refuse a grid of more than MAX_GRID_CELLS cells, naming the source."""
    if not (width * height <= MAX_GRID_CELLS):        # also catches nan and inf
        raise DataError(f"{source}: a {width:.0f} × {height:.0f} grid is more than the "
                        f"{MAX_GRID_CELLS:.0e} cells loctool handles; use a coarser "
                        "resolution or a smaller map")


@dataclass(frozen=True)
class OccupancyGrid:
    """``cells`` (H, W) int8: 0 free, 100 occupied, -1 unknown (nav_msgs/OccupancyGrid)."""

    cells: NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.cells.shape
        return int(h), int(w)

    @property
    def occupied(self) -> NDArray[np.bool_]:
        return self.cells == OCCUPIED

    @property
    def free(self) -> NDArray[np.bool_]:
        return self.cells == FREE

    def centres(self) -> tuple[F64, F64]:
        """x of each column's centre (W,), y of each row's centre (H,), map frame."""
        if abs(self.origin[2]) > 1e-12:
            raise DataError("occupancy grids with a rotated origin are not supported; "
                            "set origin yaw to 0 in map.yaml")
        h, w = self.shape
        xs = self.origin[0] + (np.arange(w, dtype=np.float64) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(h, dtype=np.float64) + 0.5) * self.resolution
        return xs.astype(np.float64), ys.astype(np.float64)

    def to_cell(self, x: F64, y: F64) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Row and column of map-frame points (may fall outside the grid)."""
        col = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(np.int64)
        return row, col


def _wall_cells(seg: F64, lo: F64, resolution: float
                ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Rows and columns of the cells wall segments (K, 4) cross, on a grid whose lower-left
    corner is ``lo``: every wall sampled at a quarter cell, all walls at once (np.linspace's
    t per wall)."""
    d = seg[:, 2:] - seg[:, :2]
    n = np.maximum((np.hypot(d[:, 0], d[:, 1]) / (0.25 * resolution)).astype(int) + 2, 2)
    wall = np.repeat(np.arange(len(seg)), n)
    ends = np.cumsum(n)
    t = (np.arange(ends[-1]) - np.repeat(ends - n, n)) * np.repeat(1.0 / (n - 1), n)
    t[ends - 1] = 1.0
    c = np.floor((seg[wall, 0] + t * d[wall, 0] - lo[0]) / resolution).astype(np.int64)
    r = np.floor((seg[wall, 1] + t * d[wall, 1] - lo[1]) / resolution).astype(np.int64)
    return r, c


def rasterise_segments(segments: F64, resolution: float, margin: float = 1.0
                       ) -> OccupancyGrid:
    """A grid from wall segments (K, 4): walls occupied, the space they enclose free, and
    what is reachable from the grid's border (outside the building) unknown."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    if not len(seg):
        raise DataError("the map has no wall segments to rasterise")
    # walls on round coordinates fall on cell centres, not on cell borders
    lo = np.minimum(seg[:, :2], seg[:, 2:]).min(axis=0) - margin - 0.5 * resolution
    hi = np.maximum(seg[:, :2], seg[:, 2:]).max(axis=0) + margin
    w, h = (np.ceil((hi - lo) / resolution).astype(int) + 1)
    check_grid_size(w, h, f"the map rasterised at {resolution:g} m")
    cells = np.zeros((h, w), np.int8)
    r, c = _wall_cells(seg, lo, resolution)
    cells[r, c] = OCCUPIED
    # free space connected to the border is outside: unknown
    labels, _ = ndimage.label(cells != OCCUPIED)
    border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    outside = np.isin(labels, border[border > 0])
    cells[outside] = UNKNOWN
    return OccupancyGrid(cells, float(resolution), (float(lo[0]), float(lo[1]), 0.0))


def world_grid(world: World, resolution: float, unknown_outside: bool = True,
               margin: float = 1.0, inside: F64 | None = None) -> OccupancyGrid:
    """The world's walls rasterised at ``resolution`` (m) with ``margin`` (m) around them.

    Cell centres lie on multiples of ``resolution``, so walls on round coordinates fall on
    cell centres and a mirror-symmetric world gives a mirror-symmetric grid. Every cell that
    is not a wall is free; with ``unknown_outside`` (a ROS map_server map whose outside is
    unknown) only those reachable, 4-connected, from the building's inside free space stay
    free and the rest (outside, inside thick walls and furniture) is unknown. The inside is
    the free areas holding the ``inside`` points (N, 2), by default the largest free area
    that does not touch the grid's border.
    """
    seg = np.asarray(world.segments, float).reshape(-1, 4)
    if not len(seg):
        raise DataError("the world has no wall segments to rasterise")
    if not resolution > 0:
        raise DataError(f"a grid's resolution must be > 0 m, got {resolution!r}")
    pts = seg.reshape(-1, 2)
    m = int(np.ceil(margin / resolution))
    k_lo = np.floor(pts.min(axis=0) / resolution + 1e-6).astype(np.int64) - m
    k_hi = np.ceil(pts.max(axis=0) / resolution - 1e-6).astype(np.int64) + m
    w, h = (k_hi - k_lo + 1)
    check_grid_size(float(w), float(h), f"the world rasterised at {resolution:g} m")
    lo = (k_lo - 0.5) * resolution                    # the lower-left corner of cell (0, 0)
    cells = np.zeros((int(h), int(w)), np.int8)
    r, c = _wall_cells(seg, lo, resolution)
    cells[r, c] = OCCUPIED
    if unknown_outside:
        labels, n = ndimage.label(cells != OCCUPIED)
        if inside is not None:
            p = np.asarray(inside, float).reshape(-1, 2)
            rows = np.floor((p[:, 1] - lo[1]) / resolution).astype(np.int64)
            cols = np.floor((p[:, 0] - lo[0]) / resolution).astype(np.int64)
            ok = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
            keep = np.unique(labels[rows[ok], cols[ok]])
        else:
            border = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0],
                                               labels[:, -1]]))
            counts = np.bincount(labels.ravel(), minlength=n + 1)
            counts[0] = 0
            counts[border] = 0
            keep = np.array([int(np.argmax(counts))]) if counts.any() else np.zeros(0, int)
        keep = keep[keep > 0]
        if not len(keep):
            raise DataError("the world encloses no free space (no inside to keep free); "
                            "close its outer walls or give points inside")
        cells[(cells != OCCUPIED) & ~np.isin(labels, keep)] = UNKNOWN
    return OccupancyGrid(cells, float(resolution), (float(lo[0]), float(lo[1]), 0.0))


def distance_field(grid: OccupancyGrid, max_distance: float = np.inf) -> NDArray[np.float32]:
    """Distance (m) from each cell centre to the nearest occupied cell centre (the
    likelihood field's input), capped at ``max_distance``."""
    occ = grid.occupied
    if not occ.any():
        raise DataError("the occupancy grid has no occupied cell: nothing to localize against")
    d = ndimage.distance_transform_edt(~occ, sampling=grid.resolution)
    return np.minimum(d, max_distance).astype(np.float32)


class FreeSpace:
    """Uniform poses over the grid's free cells."""

    def __init__(self, grid: OccupancyGrid):
        self.grid = grid
        self.cells = np.flatnonzero(grid.free)
        if self.cells.size == 0:
            raise DataError("the occupancy grid has no free cell to place the robot in")

    def sample(self, n: int, rng: np.random.Generator) -> F64:
        k = self.cells[rng.integers(0, self.cells.size, n)]
        row, col = np.divmod(k, self.grid.shape[1])
        res, (ox, oy, _) = self.grid.resolution, self.grid.origin
        return np.column_stack([ox + (col + rng.random(n)) * res,
                                oy + (row + rng.random(n)) * res,
                                rng.uniform(-np.pi, np.pi, n)])


def far_distance(grid: OccupancyGrid, sigma_hit: float) -> float:
    """Where the likelihood field stops growing: 3σ and a cell."""
    return 3.0 * sigma_hit + grid.resolution


def field_floor(grid: OccupancyGrid, sigma_hit: float, z_hit: float, z_rand: float,
                range_max: float) -> float:
    """The likelihood field's value at :func:`far_distance`: what an end point off the map
    scores (a map whose cells all lie near a wall never reaches it inside)."""
    d = far_distance(grid, sigma_hit)
    return float(np.float32(np.log(z_hit * np.exp(-0.5 * (d / sigma_hit) ** 2)
                                    + z_rand / range_max)))


def log_likelihood_field(grid: OccupancyGrid, sigma_hit: float, z_hit: float,
                         z_rand: float, range_max: float) -> NDArray[np.float32]:
    """log p(endpoint in a cell) of the likelihood-field model:
    log(z_hit · exp(−d²/2σ²) + z_rand / range_max), d the distance to the nearest obstacle,
    for unknown cells too (AMCL's convention: only an end point off the map scores as the
    farthest distance). A map_server map leaves the inside of thick walls unknown: an end
    point a few centimetres into a wall is a hit, not a miss; unknown space far from every
    wall still scores as far.

    AMCL's convention (amcl_laser.cpp): the Gaussian is left unnormalised, without the
    1/(σ√2π) of Thrun et al.'s z_hit · N(d; 0, σ) (table 6.3), so against z_rand / range_max
    the hit part weighs σ√2π times what Thrun's does (0.38 at σ = 0.15 m). MCL and grid
    Markov localization share this field, and their figures in the README were measured
    with it: normalising would change both, and would need them measured again."""
    d = distance_field(grid, far_distance(grid, sigma_hit)).astype(np.float64)
    ll = np.log(z_hit * np.exp(-0.5 * (d / sigma_hit) ** 2) + z_rand / range_max)
    return ll.astype(np.float32)


def select_beams(stream, scan_idx: NDArray[np.int64], n_beams: int, mount_yaw: float
                 ) -> tuple[F64, F64, F64]:
    """``n_beams`` evenly spaced beams of each scan in ``scan_idx`` (AMCL's max_beams step).

    Returns angles (S, B) in base_link (the mount's yaw added), ranges (S, B) with NaN for
    no usable reading and +inf for a no-return (at or beyond range_max), and range_max (S,).
    """
    off = np.asarray(stream["offsets"])
    nb_all = np.diff(off)
    amin = np.asarray(stream["angle_min"], float)
    inc = np.asarray(stream["angle_increment"], float)
    rmin = np.asarray(stream["range_min"], float)
    rmax = np.asarray(stream["range_max"], float)
    ranges_all = stream["ranges"]
    S = len(scan_idx)
    A = np.full((S, n_beams), np.nan)
    R = np.full((S, n_beams), np.nan)
    for nb in np.unique(nb_all[scan_idx]):
        rows = np.nonzero(nb_all[scan_idx] == nb)[0]
        k = np.asarray(scan_idx)[rows]
        b = min(int(nb), n_beams)
        j = np.linspace(0, nb - 1, b).round().astype(np.int64)
        r = np.asarray(ranges_all[(off[k][:, None] + j[None, :]).reshape(-1)],
                       float).reshape(k.size, b)
        with np.errstate(invalid="ignore"):
            noreturn = np.isposinf(r) | (np.isfinite(r) & (r >= rmax[k, None]))
            bad = ~np.isfinite(r) & ~noreturn | (r < rmin[k, None])
        r = np.where(noreturn, np.inf, np.where(bad, np.nan, r))
        A[rows, :b] = amin[k, None] + inc[k, None] * j[None, :] + mount_yaw
        R[rows, :b] = r
    return A, R, rmax[np.asarray(scan_idx)]


def resample_grid(grid: OccupancyGrid, resolution: float) -> OccupancyGrid:
    """The grid at another resolution: a new cell is occupied if any old cell whose centre
    it holds is, else free if any is free, else unknown."""
    h, w = grid.shape
    scale = grid.resolution / resolution
    W, H = int(np.ceil(w * scale)), int(np.ceil(h * scale))
    r = np.minimum(((np.arange(h) + 0.5) * scale).astype(np.int64), H - 1)
    c = np.minimum(((np.arange(w) + 0.5) * scale).astype(np.int64), W - 1)
    flat = (r[:, None] * W + c[None, :]).ravel()
    occ = np.bincount(flat, weights=(grid.cells == OCCUPIED).ravel(), minlength=H * W)
    free = np.bincount(flat, weights=(grid.cells == FREE).ravel(), minlength=H * W)
    cells = np.full(H * W, UNKNOWN, np.int8)
    cells[free > 0] = FREE
    cells[occ > 0] = OCCUPIED
    return OccupancyGrid(cells.reshape(H, W), float(resolution), grid.origin)
