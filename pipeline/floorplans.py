"""Procedural floor plans: a seeded, reproducible family of buildings for `loctool simulate`.

``generate(seed)`` draws a building, the robot and its sensors from
``np.random.default_rng(seed)`` alone, so the same seed gives the same world, routes and
settings on every machine; localization methods can then be benchmarked on worlds they
were not tuned on. The draws come in a fixed order (robot and sensors, kind, size, layout),
so the robot of a seed is the same whichever ``kind`` or ``size`` is asked for.

Kinds (drawn uniformly when ``kind`` is None):

- ``rooms``: the building divided recursively into rooms with doorways; some dividing
  walls are doubled into corridors 1.5–2.5 m wide.
- ``corridors``: a grid of corridors 1.5–2.5 m wide, the blocks between them divided into
  rooms that open off the corridors.
- ``hall``: large open halls with pillars, shelf rows and clutter, plus a strip of rooms
  along one or two sides.
- ``ring``: a corridor ring (1.6–3 m wide per side) around a block of rooms;
  ``generate(seed, kind="ring", size=(22, 14))`` is a 22 m × 14 m office like the built-in
  one, a world to test on that nothing was tuned on.
- ``symmetric``: a layout (rooms, ring or hall) mirrored left–right, or both ways, with
  any furniture mirrored too: near-symmetric on purpose, for false-convergence tests.

Sizes are whole metres, w × h with w ≥ h: a third small (10–20 m), a third medium
(20–40 m × 12–30 m), 35 % large (40–80 m × 30–60 m). Rooms and halls get clutter (boxes,
cabinets, tables, pillars; shelf rows in halls), kept 1 m from doorways, 1.3 m from each
other and out of the corridors, so that the free space stays connected for the routes.

Construction: a raster of 5 cm tiles (walls 0.1–0.2 m inside, 0.2–0.3 m outside) on which
free rectangles (rooms, corridors, halls) are cut, joined by doorways (1.25–1.55 m, between
halls 2–4 m) along a random spanning tree of the rectangles' adjacency (rooms prefer the
corridor, a few more doors close loops). The world's wall segments are the boundaries
between wall tiles and free or outside tiles, collinear runs merged: a few hundred
segments for a small building, 700–2,300 for an 80 m × 60 m one (`pipeline.simulate`
raycasts each scan only against the walls within the laser's range of it).

Routes: Dijkstra (scipy.sparse.csgraph) on a 0.2 m lattice of tiles whose every point keeps
``CLEARANCE`` (0.45 m) from the walls (a distance transform of the tiles, the error of the
raster subtracted), then simplified to straight legs that keep the clearance (a sight test
sampled every 2.5 cm on the same raster). The controller of `pipeline.simulate` turns on the
spot and drives straight, so each leg is what the robot drives.

Robot and sensors (``GeneratedWorld.overrides``, dotted keys of the simulate stage, applied
below a user's own settings), ranges chosen to cover real robots:

- laser beams one of 181, 271, 360, 541, 720, 1081 (SICK LMS200 181 over 180°; LMS1xx 271
  or 541 over 270°; RPLidar / LDS 360 or 720 over 360°; Hokuyo UST and UTM 1081 over 270°),
  field of view one of 180°, 240°, 270°, 360°;
- range_max one of 5.6 m (Hokuyo URG-04LX), 8, 10 m (UST-10LX), 12 m (RPLidar A2), 20 m
  (UST-20LX, SICK TiM), 25, 30 m (UTM-30LX, SICK LMS1xx);
- range noise σ 0.005–0.03 m, dropout 0–0.03;
- laser mounted 0–0.25 m ahead of base_link and −0.05–0.05 m to the side; the nominal
  profile's mounting (``robot.laser.x``/``y``, what localization reads) is the same;
- odometry's systematic errors E_d 0.99–1.01, E_b 0.97–1.03 (Borenstein's UMBmark robots),
  slip constants k_r, k_l log-uniform 1e-5–1e-3 m;
- top speed v_max 0.3–1.0 m/s (TurtleBot 2 to Pioneer 3-DX);
- and not drawn: a turn on the spot ends within 1 mrad of its heading
  (``simulate.motion.turn_tolerance``; with slip of 1e-4 m and more the default 1e-7 rad
  keeps the robot dithering on the spot for minutes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .errors import ConfigError, DataError
from .worlds import Kidnap, RunPlan, World

F64 = NDArray[np.float64]
Rect = tuple[int, int, int, int]       # r0, c0, r1, c1 in tiles, half-open; row 0 at y = 0

TILE = 0.05                 # m per raster tile
CLEARANCE = 0.45            # m every route keeps from every wall
KINDS = ("rooms", "corridors", "hall", "ring", "symmetric")
MIN_SIDE, MAX_SIDE = 10.0, 100.0        # m, a building's width and height
DEFAULT_ROUTE_M = 60.0      # m, the length of the default route
KIDNAP_MIN_JUMP = 5.0       # m, how far a kidnapping carries the robot at least
BEAMS = (181, 271, 360, 541, 720, 1081)
FOV_DEG = (180, 240, 270, 360)
RANGE_MAX = (5.6, 8.0, 10.0, 12.0, 20.0, 25.0, 30.0)

TURN_TOLERANCE = 1e-3       # rad: a turn on the spot ends this close (slip makes 1e-7 dither)
_SIGHT_STEP = 0.025         # m between the samples of a sight test
_NODE = 4                   # tiles between route-lattice nodes (0.2 m)
_GAP = 1.3                  # m between a piece of furniture and any other (and walls, islands)
_JAMB = 4                   # tiles of wall kept each side of a doorway
_PLAN_STREAM = 0x9A7E       # the seed sequence of the default plans: [seed, this, index]


def _n(metres: float) -> int:
    """Metres as a whole number of tiles."""
    return int(round(metres / TILE))


# ----------------------------------------------------------------------------------------
# what a seed draws before the layout: robot, sensors, kind, size

@dataclass(frozen=True)
class FloorSpec:
    """A seed's draws before the layout: kind, size (w, h) in m and the simulate settings."""

    seed: int
    kind: str
    size: tuple[float, float]
    overrides: dict[str, object]


def _robot_overrides(rng: np.random.Generator) -> dict[str, object]:
    """The robot and its laser (see the module doc), as dotted config keys."""
    fov = int(rng.choice(FOV_DEG))
    return {
        "simulate.laser.beams": int(rng.choice(BEAMS)),
        "simulate.laser.fov": 2 * math.pi if fov == 360 else math.radians(fov),
        "simulate.laser.range_max": float(rng.choice(RANGE_MAX)),
        "simulate.laser.sigma": round(float(rng.uniform(0.005, 0.03)), 4),
        "simulate.laser.dropout": round(float(rng.uniform(0.0, 0.03)), 4),
        "robot.laser.x": round(float(rng.uniform(0.0, 0.25)), 3),
        "robot.laser.y": round(float(rng.uniform(-0.05, 0.05)), 3),
        "simulate.errors.E_d": round(float(rng.uniform(0.99, 1.01)), 5),
        "simulate.errors.E_b": round(float(rng.uniform(0.97, 1.03)), 4),
        "simulate.errors.k_r": float(f"{10 ** rng.uniform(-5.0, -3.0):.3g}"),
        "simulate.errors.k_l": float(f"{10 ** rng.uniform(-5.0, -3.0):.3g}"),
        "simulate.motion.v_max": round(float(rng.uniform(0.3, 1.0)), 2),
        "simulate.motion.turn_tolerance": TURN_TOLERANCE,
    }


def _draw_size(rng: np.random.Generator) -> tuple[float, float]:
    """Whole metres, w ≥ h: small, medium or (35 %) at least 40 m × 30 m."""
    u = rng.random()
    if u < 0.35:
        w = int(rng.integers(10, 21))
        h = int(rng.integers(10, w + 1))
    elif u < 0.65:
        w = int(rng.integers(20, 41))
        h = int(rng.integers(12, min(w, 30) + 1))
    else:
        w = int(rng.integers(40, 81))
        h = int(rng.integers(30, min(w, 60) + 1))
    return float(w), float(h)


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"a floor plan's seed must be a whole number >= 0, got {seed!r}")
    return int(seed)


def _spec(rng: np.random.Generator, seed: int, kind: str | None,
          size: tuple[float, float] | None) -> FloorSpec:
    overrides = _robot_overrides(rng)
    drawn_kind = str(rng.choice(KINDS))
    drawn_size = _draw_size(rng)
    if kind is not None and kind not in KINDS:
        raise ConfigError(f"unknown floor-plan kind {kind!r}; choose one of {', '.join(KINDS)}")
    if size is not None:
        try:
            w, h = (float(v) for v in size)
        except (TypeError, ValueError) as err:
            raise ConfigError(f"a floor plan's size must be [width, height] in m, got "
                              f"{size!r}") from err
        if not (MIN_SIDE <= w <= MAX_SIDE and MIN_SIDE <= h <= MAX_SIDE):
            raise ConfigError(f"a floor plan's size must be between {MIN_SIDE:g} and "
                              f"{MAX_SIDE:g} m each way, got {w:g} × {h:g} m")
        drawn_size = (round(round(w / TILE) * TILE, 6), round(round(h / TILE) * TILE, 6))
    return FloorSpec(seed, kind or drawn_kind, drawn_size, overrides)


def draw_spec(seed: int, kind: str | None = None,
              size: tuple[float, float] | None = None) -> FloorSpec:
    """The kind, size and settings ``generate(seed, kind, size)`` builds, without the layout."""
    seed = _check_seed(seed)
    return _spec(np.random.default_rng(seed), seed, kind, size)


# ----------------------------------------------------------------------------------------
# the layout: free rectangles on a raster, doorways, furniture

class _Layout:
    """Free rectangles (rooms, corridors, halls) cut from a solid raster, doorways between
    them, and furniture; the builders below fill it, :meth:`raster` renders it."""

    def __init__(self, rng: np.random.Generator, shape: tuple[int, int], tex: int, tin: int,
                 size: tuple[float, float]) -> None:
        self.rng = rng
        self.H, self.W = shape
        self.tex, self.tin = tex, tin
        self.size = size
        self.rects: list[Rect] = []
        self.tags: list[str] = []
        self.doors: list[Rect] = []
        self.keep = np.zeros(shape, bool)       # no furniture here (doorways, mirror axes)
        self.furniture = np.zeros(shape, bool)

    @property
    def interior(self) -> Rect:
        """Inside the exterior walls."""
        return (self.tex, self.tex, self.H - self.tex, self.W - self.tex)

    def add(self, rect: Rect, tag: str) -> None:
        """A free rectangle: a room, a corridor or a hall."""
        self.rects.append(rect)
        self.tags.append(tag)

    def room_max(self, small: float, large: float) -> int:
        """The largest room side, growing with the building (rooms of a large one larger)."""
        scale = min(1.0, max(0.0, (max(self.size) - 10.0) / 70.0))
        return _n(float(self.rng.uniform(small, large)) * (1.0 + 0.8 * scale))

    def divide(self, rect: Rect, room_min: int, room_max: int, p_corridor: float,
               tag: str = "room") -> None:
        """Recursive division of ``rect`` into rooms no longer than ``room_max`` tiles; a
        dividing wall long enough is doubled into a corridor with chance ``p_corridor``."""
        t = self.tin
        stack = [rect]
        while stack:
            r0, c0, r1, c1 = stack.pop()
            h, w = r1 - r0, c1 - c0
            cols = w >= h                          # a wide rect is cut by a wall along y
            long, short = (w, h) if cols else (h, w)
            if long <= room_max or long < 2 * room_min + t:
                self.add((r0, c0, r1, c1), tag)
                continue
            cw = int(self.rng.integers(_n(1.5), _n(2.5) + 1))
            corridor = (short >= _n(8.0) and long >= 2 * room_min + 2 * t + cw
                        and self.rng.random() < p_corridor)
            width = cw + 2 * t if corridor else t
            lo, hi = room_min, long - room_min - width
            p = lo + int(round((hi - lo) * (self.rng.random() + self.rng.random()) / 2))
            if cols:
                first, second = (r0, c0, r1, c0 + p), (r0, c0 + p + width, r1, c1)
                strip = (r0, c0 + p + t, r1, c0 + p + t + cw)
            else:
                first, second = (r0, c0, r0 + p, c1), (r0 + p + width, c0, r1, c1)
                strip = (r0 + p + t, c0, r0 + p + t + cw, c1)
            if corridor:
                self.add(strip, "corridor")
            stack += [second, first]

    def connect(self, p_room: float, p_corridor: float) -> None:
        """Doorways: one per edge of a random spanning tree over the rectangles that face
        each other across a wall (corridors and halls preferred), then more at random
        (``p_room`` between rooms, ``p_corridor`` between a room and a corridor)."""
        R = np.array(self.rects, dtype=np.int64).reshape(-1, 4)
        n = len(R)
        r0, c0, r1, c1 = R.T
        ov_r = np.minimum(r1[:, None], r1[None]) - np.maximum(r0[:, None], r0[None])
        ov_c = np.minimum(c1[:, None], c1[None]) - np.maximum(c0[:, None], c0[None])
        touch = ((ov_r > 0) & (ov_c >= 0)) | ((ov_c > 0) & (ov_r >= 0))
        np.fill_diagonal(touch, False)
        _, cluster = connected_components(csr_matrix(touch), directed=False)
        need = _n(1.25) + 2 * _JAMB
        across = (((ov_r >= need) & (-ov_c >= 1) & (-ov_c <= self.tin))
                  | ((ov_c >= need) & (-ov_r >= 1) & (-ov_r <= self.tin)))
        cand = np.triu(across, 1) & (cluster[:, None] != cluster[None])
        ii, jj = np.nonzero(cand)
        tags = np.array(self.tags)
        open_ = (tags[ii] != "room") | (tags[jj] != "room")
        weight = self.rng.random(len(ii)) * np.where(open_, 0.3, 1.0)
        parent = list(range(n))

        def find(a: int) -> int:
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a

        spare = []
        for k in np.argsort(weight, kind="stable"):
            a, b = find(int(cluster[ii[k]])), find(int(cluster[jj[k]]))
            if a != b:
                parent[a] = b
                self._doorway(int(ii[k]), int(jj[k]))
            else:
                spare.append(k)
        for k in spare:
            both_rooms = not open_[k]
            if self.rng.random() < (p_room if both_rooms else p_corridor):
                self._doorway(int(ii[k]), int(jj[k]))

    def _doorway(self, i: int, j: int) -> None:
        """A doorway through the wall between rectangles ``i`` and ``j``; furniture is kept
        1 m away on both sides."""
        a, b = self.rects[i], self.rects[j]
        wide = self.tags[i] == "hall" and self.tags[j] == "hall"
        rows = min(a[2], b[2]) - max(a[0], b[0]) > 0     # they share rows: the wall runs along y
        ax = 0 if rows else 1                          # the axis along the wall (0: rows)
        o0, o1 = max(a[ax], b[ax]), min(a[ax + 2], b[ax + 2])
        first, second = (a, b) if a[1 - ax + 2] <= b[1 - ax] else (b, a)
        g0, g1 = first[1 - ax + 2], second[1 - ax]      # the wall's extent across
        room = o1 - o0 - 2 * _JAMB
        d = int(self.rng.integers(_n(2.0), _n(4.0) + 1)) if wide else \
            int(self.rng.integers(_n(1.25), _n(1.55) + 1))
        d = min(d, room)
        p = int(self.rng.integers(o0 + _JAMB, o1 - _JAMB - d + 1))
        m, k = _n(0.3), _n(1.0)
        if rows:
            door, keep = (p, g0, p + d, g1), (p - m, g0 - k, p + d + m, g1 + k)
        else:
            door, keep = (g0, p, g1, p + d), (g0 - k, p - m, g1 + k, p + d + m)
        self.doors.append(door)
        self.keep[_slices(keep)] = True

    # furniture -----------------------------------------------------------------------

    def _place(self, box: Rect, room: Rect, island: bool) -> bool:
        """Put ``box`` down if it stays inside ``room``, off the keep-out, ``_GAP`` from all
        other furniture and (an island) from the room's walls: the free space around it
        then stays connected with the routes' clearance."""
        g = _n(_GAP)
        if not (room[0] <= box[0] and box[2] <= room[2] and room[1] <= box[1]
                and box[3] <= room[3]) or box[2] <= box[0] or box[3] <= box[1]:
            return False
        if island and not (box[0] - g >= room[0] and box[2] + g <= room[2]
                           and box[1] - g >= room[1] and box[3] + g <= room[3]):
            return False
        if self.keep[_slices(box)].any():
            return False
        if self.furniture[_slices((box[0] - g, box[1] - g, box[2] + g, box[3] + g))].any():
            return False
        self.furniture[_slices(box)] = True
        return True

    def _island(self, room: Rect, h: int, w: int) -> bool:
        g = _n(_GAP)
        r_lo, r_hi = room[0] + g, room[2] - g - h
        c_lo, c_hi = room[1] + g, room[3] - g - w
        if r_hi < r_lo or c_hi < c_lo:
            return False
        r = int(self.rng.integers(r_lo, r_hi + 1))
        c = int(self.rng.integers(c_lo, c_hi + 1))
        return self._place((r, c, r + h, c + w), room, island=True)

    def _against_wall(self, room: Rect, depth: int, length: int) -> bool:
        """A cabinet or box with its back to one of the room's walls."""
        side = int(self.rng.integers(4))
        r0, c0, r1, c1 = room
        along = (c1 - c0) if side < 2 else (r1 - r0)
        across = (r1 - r0) if side < 2 else (c1 - c0)
        if across - depth < _n(2.2) or along < length:
            return False
        p = int(self.rng.integers(0, along - length + 1))
        if side == 0:
            box = (r0, c0 + p, r0 + depth, c0 + p + length)
        elif side == 1:
            box = (r1 - depth, c0 + p, r1, c0 + p + length)
        elif side == 2:
            box = (r0 + p, c0, r0 + p + length, c0 + depth)
        else:
            box = (r0 + p, c1 - depth, r0 + p + length, c1)
        return self._place(box, room, island=False)

    def _room_furniture(self, room: Rect, density: float) -> None:
        area = (room[2] - room[0]) * (room[3] - room[1]) * TILE ** 2
        n = min(int(self.rng.poisson(density * area / 16.0)), 5)
        for _ in range(n):
            for _try in range(6):
                u = self.rng.random()
                if u < 0.45:                          # a cabinet or a shelf against a wall
                    ok = self._against_wall(room, _n(self.rng.uniform(0.4, 0.6)),
                                            _n(self.rng.uniform(0.8, 2.0)))
                elif u < 0.75:                        # a box against a wall
                    ok = self._against_wall(room, _n(self.rng.uniform(0.4, 1.0)),
                                            _n(self.rng.uniform(0.4, 1.0)))
                elif u < 0.93:                        # a box, a table in the room
                    ok = self._island(room, _n(self.rng.uniform(0.4, 1.2)),
                                      _n(self.rng.uniform(0.4, 1.2)))
                else:                                 # a pillar
                    s = _n(self.rng.uniform(0.3, 0.5))
                    ok = self._island(room, s, s)
                if ok:
                    break

    def _hall_furniture(self, hall: Rect) -> None:
        """Rows of shelves, a grid of pillars and scattered clutter."""
        rng, g = self.rng, _n(_GAP)
        r0, c0, r1, c1 = hall
        h, w = r1 - r0, c1 - c0
        if min(h, w) >= _n(12.0) and rng.random() < 0.75:
            along_x = bool(rng.random() < 0.5)
            span_along, span_across = (w, h) if along_x else (h, w)
            depth = _n(rng.uniform(0.5, 1.0))
            aisle = _n(rng.uniform(2.0, 3.2))
            length = _n(rng.uniform(3.0, min(12.0, 0.45 * span_along * TILE)))
            rows = int(rng.integers(2, 7))
            blocks = int(rng.integers(1, 3))
            extent_across = rows * depth + (rows - 1) * aisle
            extent_along = blocks * length + (blocks - 1) * _n(2.5)
            free_along = span_along - 2 * g - extent_along
            free_across = span_across - 2 * g - extent_across
            if free_along >= 0 and free_across >= 0:
                a0 = int(rng.integers(0, free_along + 1)) + g
                b0 = int(rng.integers(0, free_across + 1)) + g
                for i in range(rows):
                    for k in range(blocks):
                        a = a0 + k * (length + _n(2.5))
                        b = b0 + i * (depth + aisle)
                        box = ((r0 + b, c0 + a, r0 + b + depth, c0 + a + length) if along_x
                               else (r0 + a, c0 + b, r0 + a + length, c0 + b + depth))
                        self._place(box, hall, island=True)
        if rng.random() < 0.8:
            s = _n(rng.uniform(0.3, 0.6))
            sx, sy = _n(rng.uniform(5.0, 9.0)), _n(rng.uniform(5.0, 9.0))
            x0 = c0 + g + int(rng.integers(0, sx))
            y0 = r0 + g + int(rng.integers(0, sy))
            for y in range(y0, r1 - g - s + 1, sy):
                for x in range(x0, c1 - g - s + 1, sx):
                    self._place((y, x, y + s, x + s), hall, island=True)
        area = h * w * TILE ** 2
        for _ in range(min(2 + int(rng.poisson(area / 80.0)), 16)):
            if rng.random() < 0.5:
                self._island(hall, _n(rng.uniform(0.6, 1.5)), _n(rng.uniform(0.6, 1.5)))
            else:
                self._against_wall(hall, _n(rng.uniform(0.5, 1.2)), _n(rng.uniform(0.8, 3.0)))

    def furnish(self, density: float = 1.0) -> None:
        """Clutter in every room and hall (none in corridors, none near doorways)."""
        for rect, tag in zip(self.rects, self.tags):
            if tag == "room":
                self._room_furniture(rect, density)
            elif tag == "hall":
                self._hall_furniture(rect)

    def raster(self) -> NDArray[np.bool_]:
        """Wall tiles (H, W): solid but for the rectangles and doorways, plus furniture."""
        wall = np.ones((self.H, self.W), bool)
        for rect in self.rects + self.doors:
            wall[_slices(rect)] = False
        return wall | self.furniture


def _slices(rect: Rect) -> tuple[slice, slice]:
    return slice(max(rect[0], 0), max(rect[2], 0)), slice(max(rect[1], 0), max(rect[3], 0))


# ----------------------------------------------------------------------------------------
# the kinds: each fills a region of the layout (the whole interior, or the half or quarter
# a symmetric world mirrors; ``open_`` names the sides that lie on a mirror axis)

def _rooms(L: _Layout, region: Rect, open_: str = "") -> None:
    # the half of a small mirrored building: smaller rooms, so that it holds a few
    small, large = (3.5, 6.0) if open_ and max(L.size) < 40.0 else (4.5, 7.0)
    L.divide(region, _n(2.6), L.room_max(small, large), p_corridor=0.45)
    L.connect(p_room=0.15, p_corridor=0.35)
    L.furnish()


def _corridor_starts(rng: np.random.Generator, lo: int, hi: int, block: int, cw: int,
                     t: int) -> list[int]:
    """Where the corridors across [lo, hi) begin: blocks of about ``block`` tiles between."""
    span = hi - lo
    n = max(0, int(round((span - block) / (block + cw + 2 * t))))
    while n and (span - n * (cw + 2 * t)) / (n + 1) < _n(3.0):
        n -= 1
    if not n:
        return []
    b = (span - n * (cw + 2 * t)) / (n + 1)
    jitter = rng.uniform(-0.2, 0.2, n) * (b - _n(3.0)) / max(b, 1.0)
    return [int(lo + (k + 1) * b + k * (cw + 2 * t) + t + jitter[k] * b) for k in range(n)]


def _corridors(L: _Layout, region: Rect, open_: str = "") -> None:
    rng, t = L.rng, L.tin
    r0, c0, r1, c1 = region
    block = L.room_max(6.0, 10.0)
    cw = int(rng.integers(_n(1.5), _n(2.5) + 1))
    vs = _corridor_starts(rng, c0, c1, block, cw, t)
    hs = _corridor_starts(rng, r0, r1, block, cw, t)
    if not vs and not hs:                           # a small building: one corridor
        if c1 - c0 >= r1 - r0:
            vs = [c0 + (c1 - c0 - cw) // 2]
        else:
            hs = [r0 + (r1 - r0 - cw) // 2]
    for c in vs:
        L.add((r0, c, r1, c + cw), "corridor")
    for r in hs:
        L.add((r, c0, r + cw, c1), "corridor")
    col_lo, col_hi = [c0] + [c + cw + t for c in vs], [c - t for c in vs] + [c1]
    row_lo, row_hi = [r0] + [r + cw + t for r in hs], [r - t for r in hs] + [r1]
    room_max = L.room_max(4.0, 7.0)
    for a0, a1 in zip(row_lo, row_hi):
        for b0, b1 in zip(col_lo, col_hi):
            L.divide((a0, b0, a1, b1), _n(2.6), room_max, p_corridor=0.0)
    L.connect(p_room=0.08, p_corridor=0.5)
    L.furnish()


def _hall(L: _Layout, region: Rect, open_: str = "") -> None:
    rng, t = L.rng, L.tin
    r0, c0, r1, c1 = region
    sides = [s for s in "snwe" if s not in open_]
    rng.shuffle(sides)
    n_strips = int(rng.integers(1, 3))
    for s in sides[:n_strips]:
        across = (r1 - r0) if s in "sn" else (c1 - c0)
        depth = min(_n(rng.uniform(3.5, 6.0)), across - t - _n(5.0))   # the hall keeps 5 m
        if depth < _n(3.0):
            continue
        if s == "s":
            strip, r0 = (r0, c0, r0 + depth, c1), r0 + depth + t
        elif s == "n":
            strip, r1 = (r1 - depth, c0, r1, c1), r1 - depth - t
        elif s == "w":
            strip, c0 = (r0, c0, r1, c0 + depth), c0 + depth + t
        else:
            strip, c1 = (r0, c1 - depth, r1, c1), c1 - depth - t
        L.divide(strip, _n(2.6), L.room_max(3.5, 6.0), p_corridor=0.0)
    L.divide((r0, c0, r1, c1), _n(10.0), L.room_max(18.0, 30.0), p_corridor=0.0, tag="hall")
    L.connect(p_room=0.1, p_corridor=0.6)
    L.furnish()


def _ring(L: _Layout, region: Rect, open_: str = "") -> None:
    rng, t = L.rng, L.tin
    r0, c0, r1, c1 = region
    room_min = _n(2.6)
    width = {s: _n(rng.uniform(1.6, 3.0)) if s not in open_ else 0 for s in "snwe"}
    for s, (lo, hi) in (("s", (r0, r1)), ("n", (r0, r1)), ("w", (c0, c1)), ("e", (c0, c1))):
        other = "n" if s == "s" else "s" if s == "n" else "e" if s == "w" else "w"
        while width[s] > _n(1.5) and \
                hi - lo - width[s] - width[other] - 2 * t < room_min:
            width[s] -= 1                   # a small building: narrower corridors
    bs = r0 + width["s"] + (t if width["s"] else 0)
    bn = r1 - width["n"] - (t if width["n"] else 0)
    bw = c0 + width["w"] + (t if width["w"] else 0)
    be = c1 - width["e"] - (t if width["e"] else 0)
    if width["s"]:
        L.add((r0, c0, r0 + width["s"], c1), "corridor")
    if width["n"]:
        L.add((r1 - width["n"], c0, r1, c1), "corridor")
    if width["w"]:
        L.add((r0, c0, r1, c0 + width["w"]), "corridor")
    if width["e"]:
        L.add((r0, c1 - width["e"], r1, c1), "corridor")
    L.divide((bs, bw, bn, be), room_min, L.room_max(4.5, 7.0), p_corridor=0.35)
    L.connect(p_room=0.1, p_corridor=0.25)
    L.furnish()


_BUILDERS = {"rooms": _rooms, "corridors": _corridors, "hall": _hall, "ring": _ring}


def _symmetric(L: _Layout) -> str:
    """Build one half (or quarter) with a base kind, keep furniture off the mirror axes;
    return the axes to mirror: "x" (left–right) or "xy" (both ways)."""
    w, h = L.size
    mirror = "xy" if L.rng.random() < 0.5 and w >= 20.0 and h >= 16.0 else "x"
    base = str(L.rng.choice(("rooms", "ring", "hall")))
    half_w, half_h = w / 2, (h / 2 if mirror == "xy" else h)
    if base == "hall" and min(half_w, half_h) < 15.0:
        base = "rooms"                  # a hall's half too small to hold more than pillars
    r0, c0, r1, c1 = L.interior
    c1 = (L.W + 1) // 2
    open_ = "e"
    g2 = _n(_GAP) // 2 + 1
    L.keep[:, L.W // 2 - g2:] = True
    if mirror == "xy":
        r1 = (L.H + 1) // 2
        open_ += "n"
        L.keep[L.H // 2 - g2:, :] = True
    _BUILDERS[base](L, (r0, c0, r1, c1), open_)
    return mirror


def _mirrored(wall: NDArray[np.bool_], mirror: str) -> NDArray[np.bool_]:
    """The left half copied, mirrored, onto the right (and the bottom onto the top)."""
    wall = wall.copy()
    k = wall.shape[1] // 2
    wall[:, wall.shape[1] - k:] = wall[:, :k][:, ::-1]
    if "y" in mirror:
        k = wall.shape[0] // 2
        wall[wall.shape[0] - k:, :] = wall[:k, :][::-1]
    return wall


def _fill_pockets(wall: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Free tiles not 4-connected to the largest free area are walled in (never reached)."""
    labels, n = ndimage.label(~wall)
    if n <= 1:
        return wall
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    return labels != int(np.argmax(counts))


# ----------------------------------------------------------------------------------------
# wall segments from the raster

def _runs(sign: NDArray[np.int8]) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                           NDArray[np.int64]]:
    """Runs of one nonzero value along axis 1 of ``sign`` (n, m): (row, start, end) with
    ``end`` exclusive."""
    n, m = sign.shape
    pad = np.zeros((n, 1), sign.dtype)
    change = np.diff(np.concatenate([pad, sign, pad], axis=1), axis=1) != 0   # (n, m + 1)
    idx = np.flatnonzero(change)
    row, k = idx // (m + 1), idx % (m + 1)
    starts = np.flatnonzero((k < m) & (sign[row, np.minimum(k, m - 1)] != 0))
    return row[starts], k[starts], k[starts + 1]


def boundary_segments(wall: NDArray[np.bool_], tile: float) -> F64:
    """The boundaries (K, 4) x0, y0, x1, y1 in m between wall tiles and free or outside
    tiles of ``wall`` (H, W; row 0 at y = 0), collinear runs merged into one segment."""
    P = np.pad(wall, 1).astype(np.int8)
    # vertical boundaries: between columns j-1 and j of the raster, at x = j*tile
    v = (P[:, 1:] - P[:, :-1]).T                      # (W+1, H+2): along y per boundary line
    xj, a, b = _runs(v)
    vert = np.column_stack([xj, a - 1, xj, b - 1])
    h = P[1:, :] - P[:-1, :]                          # (H+1, W+2): along x per boundary line
    yi, a, b = _runs(h)
    horiz = np.column_stack([a - 1, yi, b - 1, yi])
    seg = np.concatenate([vert, horiz]).astype(np.float64) * tile
    return np.round(seg, 6)


# ----------------------------------------------------------------------------------------
# routes

@dataclass(frozen=True)
class _RouteGraph:
    """The 0.2 m lattice routes are planned on: node positions (N, 2) in m, the 8-connected
    graph between nodes whose joining line keeps the clearance, the nodes of its largest
    component, and the clear-tile raster of the sight tests."""

    xy: F64
    graph: csr_matrix
    main: NDArray[np.int64]
    clear: NDArray[np.bool_]


def clear_tiles(free: NDArray[np.bool_], tile: float) -> NDArray[np.bool_]:
    """Tiles every point of which keeps CLEARANCE plus half a sight step from every wall:
    the distance transform between tile centres, less the half diagonal of the wall tile
    and of the tile itself (the raster's worst error)."""
    centre = ndimage.distance_transform_edt(free) * tile
    return centre >= CLEARANCE + 0.5 * _SIGHT_STEP + tile * math.sqrt(2.0)


def _route_graph(free: NDArray[np.bool_], tile: float) -> _RouteGraph:
    clear = clear_tiles(free, tile)
    H, W = clear.shape
    rows, cols = np.arange(2, H, _NODE), np.arange(2, W, _NODE)
    nr, nc = len(rows), len(cols)
    gi, gj = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    ii, jj = gi.ravel(), gj.ravel()
    src, dst, length = [], [], []
    k = np.arange(_NODE + 1)
    for a, b in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ok = (ii + a < nr) & (jj + b >= 0) & (jj + b < nc)
        i, j = ii[ok], jj[ok]
        # every tile the line between the two node centres passes through is clear
        tr = rows[i][:, None] + a * k[None, :]
        tc = cols[j][:, None] + b * k[None, :]
        good = clear[tr, tc].all(axis=1)
        src.append(i[good] * nc + j[good])
        dst.append((i[good] + a) * nc + j[good] + b)
        length.append(np.full(int(good.sum()), _NODE * tile * math.hypot(a, b)))
    n = nr * nc
    graph = csr_matrix((np.concatenate(length), (np.concatenate(src), np.concatenate(dst))),
                       shape=(n, n))
    node_clear = clear[np.ix_(rows, cols)].ravel()
    if not node_clear.any():
        raise DataError("the generated building has no free space wide enough for a route "
                        f"keeping {CLEARANCE} m from the walls; try another seed or size")
    _, label = connected_components(graph, directed=False)
    counts = np.bincount(label[node_clear])
    main = np.flatnonzero(node_clear & (label == int(np.argmax(counts))))
    xy = np.column_stack([((cols + 0.5) * tile)[jj], ((rows + 0.5) * tile)[ii]])
    return _RouteGraph(xy.astype(np.float64), graph, main, clear)


def _in_sight(clear: NDArray[np.bool_], tile: float, p: F64, q: F64) -> bool:
    """Whether the straight leg p → q keeps the clearance: samples every _SIGHT_STEP all on
    clear tiles (a point between two samples is within half a step of one)."""
    n = int(math.ceil(math.hypot(*(q - p)) / _SIGHT_STEP)) + 1
    pts = p[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (q - p)[None, :]
    c = np.floor(pts / tile).astype(np.int64)
    return bool(clear[c[:, 1], c[:, 0]].all())


def _simplify(pts: F64, clear: NDArray[np.bool_], tile: float) -> F64:
    """The lattice path ``pts`` (n, 2) as straight legs that keep the clearance: from each
    corner the farthest later node in sight (galloping, then bisection), greedily."""
    n = len(pts)
    keep, i = [0], 0
    while i < n - 1:
        lo, hi, step = i + 1, n, 2          # lo: in sight (a lattice edge); hi: not, or n
        while lo < n - 1:
            j = min(i + step, n - 1)
            if _in_sight(clear, tile, pts[i], pts[j]):
                lo, step = j, step * 2
            else:
                hi = j
                break
        while hi < n and hi - lo > 1:
            mid = (lo + hi) // 2
            if _in_sight(clear, tile, pts[i], pts[mid]):
                lo = mid
            else:
                hi = mid
        keep.append(lo)
        i = lo
    return pts[keep]


def _walk(g: _RouteGraph, start: int, length_m: float, rng: np.random.Generator,
          tile: float) -> list[tuple[float, float]]:
    """Waypoints of about ``length_m`` of driving from node ``start``: shortest paths to
    random goals far along the building, each simplified to straight legs."""
    wps: list[tuple[float, float]] = []
    cur, remaining = start, float(length_m)
    on_main = np.zeros(len(g.xy), bool)
    on_main[g.main] = True
    for _ in range(200):
        if remaining < 1.0 and wps:
            break
        dist, pred = dijkstra(g.graph, directed=False, indices=cur, return_predecessors=True,
                              limit=max(remaining, 1.0))
        reach = on_main & np.isfinite(dist) & (dist > 0.6)
        if not reach.any():
            break
        far = reach & (dist >= 0.6 * min(remaining, float(dist[reach].max())))
        goal = int(rng.choice(np.flatnonzero(far)))
        path = [goal]
        while path[-1] != cur:
            path.append(int(pred[path[-1]]))
        legs = _simplify(g.xy[path[::-1]], g.clear, tile)
        wps += [(float(x), float(y)) for x, y in legs[1:]]
        remaining -= float(np.linalg.norm(np.diff(legs, axis=0), axis=1).sum())
        cur = goal
    if not wps:
        raise DataError("no route fits in the generated building's free space; try another "
                        "seed or size")
    return wps


# ----------------------------------------------------------------------------------------
# the generated world

@dataclass(frozen=True, eq=False)
class GeneratedWorld:
    """A generated building: its walls as a :class:`World`, the simulate settings of its
    robot (dotted keys), the free-space raster ``free`` (H, W) of ``tile`` m tiles (row 0
    at y = 0, True inside the building's free space) routes are planned on, and routes."""

    seed: int
    kind: str
    size: tuple[float, float]
    symmetric: bool
    world: World
    overrides: dict[str, object]
    free: NDArray[np.bool_]
    tile: float = TILE
    mirror: str = ""                 # "x": mirrored left–right; "xy": both ways
    rooms: int = 0                   # rooms and halls (corridors not counted)
    doors: int = 0
    name: str = field(default="")

    @cached_property
    def _graph(self) -> _RouteGraph:
        return _route_graph(self.free, self.tile)

    @property
    def clear(self) -> NDArray[np.bool_]:
        """Tiles (H, W) every point of which keeps CLEARANCE from the walls."""
        return self._graph.clear

    def free_poses(self, rng: np.random.Generator, n: int) -> F64:
        """``n`` random poses (n, 3) x, y, theta on route nodes (clearance kept, reachable)."""
        g = self._graph
        idx = rng.choice(g.main, size=n)
        return np.column_stack([g.xy[idx], rng.uniform(-math.pi, math.pi, n)])

    def route(self, rng: np.random.Generator | int, length_m: float, kidnap: bool = False,
              label: str = "") -> RunPlan:
        """One run: a random start (random heading) and about ``length_m`` of straight legs
        keeping CLEARANCE; with ``kidnap`` the robot is carried halfway to a random free pose
        at least KIDNAP_MIN_JUMP away, and drives the rest of the route from there."""
        if not (length_m > 0 and math.isfinite(length_m)):
            raise ConfigError(f"a route's length must be a positive number of m, got "
                              f"{length_m!r}")
        rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
        g = self._graph
        start = int(rng.choice(g.main))
        heading = float(rng.uniform(-math.pi, math.pi))
        pose = (float(g.xy[start, 0]), float(g.xy[start, 1]), heading)
        if not kidnap:
            wps = _walk(g, start, length_m, rng, self.tile)
            return RunPlan(pose, tuple(wps), label=label)
        first = _walk(g, start, 0.5 * length_m, rng, self.tile)
        far = g.main[np.hypot(*(g.xy[g.main] - np.array(first[-1])).T) >= KIDNAP_MIN_JUMP]
        if not len(far):
            raise DataError(f"the generated building has no free pose {KIDNAP_MIN_JUMP} m from "
                            "the kidnapping point; try a larger size")
        to = int(rng.choice(far))
        to_pose = (float(g.xy[to, 0]), float(g.xy[to, 1]), float(rng.uniform(-math.pi, math.pi)))
        second = _walk(g, to, 0.5 * length_m, rng, self.tile)
        return RunPlan(pose, tuple(first + second), label=label,
                       kidnap=Kidnap(after_waypoint=len(first) - 1, to=to_pose))

    def plans(self, n_starts: int, length_m: float = DEFAULT_ROUTE_M,
              kidnap: bool = False) -> tuple[RunPlan, ...]:
        """``n_starts`` routes, route i drawn from ``default_rng([seed, _PLAN_STREAM, i])``
        (so the first routes do not depend on how many are asked for)."""
        label = "kidnap" if kidnap else "route"
        return tuple(self.route(np.random.default_rng([self.seed, _PLAN_STREAM, i]), length_m,
                                kidnap, f"{label} {i}") for i in range(int(n_starts)))


def generate(seed: int, kind: str | None = None,
             size: tuple[float, float] | None = None) -> GeneratedWorld:
    """The building of ``seed`` (see the module doc): ``kind`` and ``size`` (w, h in m)
    drawn from the seed when None. Same seed and arguments, same world, bit for bit."""
    seed = _check_seed(seed)
    rng = np.random.default_rng(seed)
    spec = _spec(rng, seed, kind, size)
    w, h = spec.size
    tex = int(rng.integers(_n(0.2), _n(0.3) + 1))
    tin = int(rng.integers(_n(0.1), _n(0.2) + 1))
    L = _Layout(rng, (_n(h), _n(w)), tex, tin, spec.size)
    mirror = ""
    if spec.kind == "symmetric":
        mirror = _symmetric(L)
    else:
        _BUILDERS[spec.kind](L, L.interior)
    wall = L.raster()
    if mirror:
        wall = _mirrored(wall, mirror)
    wall = _fill_pockets(wall)
    world = World(boundary_segments(wall, TILE))
    n_rooms = sum(t != "corridor" for t in L.tags) * (2 if mirror == "x" else
                                                      4 if mirror == "xy" else 1)
    return GeneratedWorld(
        seed=seed, kind=spec.kind, size=(float(w), float(h)), symmetric=bool(mirror),
        world=world, overrides=dict(spec.overrides), free=~wall, tile=TILE, mirror=mirror,
        rooms=n_rooms, doors=len(L.doors), name=f"family:{seed}:{spec.kind}")
