"""2D worlds (wall segments and retro-reflective beacons) and the built-in scenarios."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

WORLD_FORMAT_VERSION = 1


@dataclass(frozen=True)
class World:
    """Wall segments (K, 4) as x0, y0, x1, y1 and beacons (M, 3) as x, y, radius, in m."""

    segments: F64
    beacons: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    frame_id: str = "world"
    wall_height: float = 0.0  # > 0: a 3D world of walls this high, with floor and ceiling


@dataclass(frozen=True)
class Kidnap:
    """After reaching waypoint ``after_waypoint`` the robot is carried to ``to`` (x, y, th)."""

    after_waypoint: int
    to: tuple[float, float, float]


@dataclass(frozen=True)
class RunPlan:
    """One run through a world: start pose, waypoints, who steers, events."""

    start: tuple[float, float, float]
    waypoints: tuple[tuple[float, float], ...]
    final_heading: float | None = None
    controller: str = "truth"  # "truth": steers on the true pose; "odometry": on its belief
    kidnap: Kidnap | None = None
    label: str = ""


@dataclass(frozen=True)
class Scenario:
    """A world and the runs made through it."""

    name: str
    world: World
    runs: tuple[RunPlan, ...]
    sensor: str = "laser"  # "laser": planar LaserScan; "lidar3d": spinning LiDAR PointCloud2
    topology: dict | None = None  # a topological map of the world (written by simulate)
    #: settings the world brings (dotted config keys, e.g. a generated world's laser),
    #: applied below the user's --config and --set
    overrides: dict[str, object] = field(default_factory=dict)


def _box(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]]


def square_path(n_per_direction: int = 5, side: float = 4.0) -> Scenario:
    """Borenstein's bidirectional square: n runs clockwise, n counter-clockwise from (0,0,0)."""
    room = _box(-3.0, -side - 3.0, side + 3.0, side + 3.0)
    world = World(np.array(room, dtype=float))
    L = side
    ccw = ((L, 0.0), (L, L), (0.0, L), (0.0, 0.0))
    cw = ((L, 0.0), (L, -L), (0.0, -L), (0.0, 0.0))
    runs = [RunPlan((0.0, 0.0, 0.0), cw, 0.0, "odometry", label="cw")
            for _ in range(n_per_direction)]
    runs += [RunPlan((0.0, 0.0, 0.0), ccw, 0.0, "odometry", label="ccw")
             for _ in range(n_per_direction)]
    return Scenario("square-path", world, tuple(runs))


def office_world() -> World:
    """A 20 m x 12 m floor: a ring corridor around rooms, doors, alcoves, boxes, beacons.

    Deliberately asymmetric (boxes and alcoves at distinct places) so that global
    localization has a unique answer.
    """
    seg: list[list[float]] = []
    seg += [[20.0, 0.0, 20.0, 12.0], [20.0, 12.0, 0.0, 12.0], [0.0, 12.0, 0.0, 0.0]]  # outer
    seg += [[0.0, 0.0, 6.0, 0.0], [8.0, 0.0, 20.0, 0.0]]   # south wall, alcove at x 6..8
    # inner block 3..17 x 3..9 with two rooms; doors are gaps in the walls
    seg += [[3.0, 3.0, 9.0, 3.0], [10.0, 3.0, 17.0, 3.0]]  # south wall, door at x 9..10
    seg += [[17.0, 3.0, 17.0, 9.0]]                          # east wall
    seg += [[17.0, 9.0, 13.0, 9.0], [12.0, 9.0, 3.0, 9.0]]  # north wall, door at x 12..13
    seg += [[3.0, 9.0, 3.0, 3.0]]                            # west wall
    seg += [[11.0, 3.0, 11.0, 9.0]]                          # partition between the rooms
    # an alcove in the outer south wall and boxes in the corridors
    seg += [[6.0, 0.0, 6.0, -1.0], [6.0, -1.0, 8.0, -1.0], [8.0, -1.0, 8.0, 0.0]]
    seg += _box(18.6, 5.0, 19.4, 5.6)                        # box in the east corridor
    seg += _box(14.0, 10.9, 15.2, 11.5)                      # box in the north corridor
    seg += _box(0.4, 7.5, 1.0, 8.5)                          # cabinet in the west corridor
    beacons = [[2.9, 1.0, 0.05], [19.5, 1.5, 0.05], [19.5, 10.5, 0.05], [10.5, 11.7, 0.05],
               [0.3, 11.5, 0.05], [4.5, 2.9, 0.05], [16.0, 9.1, 0.05]]
    return World(np.array(seg, dtype=float), np.array(beacons, dtype=float))


_LOOP_CW = ((18.5, 1.5), (18.5, 10.5), (1.5, 10.5), (1.5, 1.5))


def office() -> Scenario:
    """Two runs through the office: a loop and a half anti-clockwise, then another start."""
    w = office_world()
    run0 = RunPlan((1.5, 1.5, 0.0), _LOOP_CW + ((18.5, 1.5), (18.5, 6.0)), label="loop")
    run1 = RunPlan((18.5, 10.5, np.pi), ((1.5, 10.5), (1.5, 1.5), (18.5, 1.5), (18.5, 10.5),
                                         (9.5, 10.5)), label="reverse")
    return Scenario("office", w, (run0, run1))


def kidnap() -> Scenario:
    """The office loop, with the robot carried from the east corridor to the west one."""
    w = office_world()
    # after the kidnapping it keeps heading for the next waypoints from where it was put
    run = RunPlan((1.5, 1.5, 0.0), ((18.5, 1.5), (18.5, 8.0), (1.5, 1.5), (18.5, 1.5)),
                  kidnap=Kidnap(after_waypoint=1, to=(1.5, 6.0, -np.pi / 2)), label="kidnap")
    return Scenario("kidnap", w, (run,))


def lidar3d() -> Scenario:
    """The office floor as a 3D world (walls 3 m high, floor, ceiling) seen by a spinning
    LiDAR; one and a quarter loops of the ring corridor, so the run closes a loop."""
    w = office_world()
    world = World(w.segments, np.zeros((0, 3)), w.frame_id, wall_height=3.0)
    run = RunPlan((1.5, 1.5, 0.0), _LOOP_CW + ((18.5, 1.5), (18.5, 6.0)), label="loop")
    return Scenario("lidar3d", world, (run,), sensor="lidar3d")


#: the corridor's features: x of the centre, side, what the simulated world has there, and
#: what the topological map believes (a distribution where the map is unsure)
_CORRIDOR = (
    (4.0, "left", "open_door", "open_door"),
    (8.0, "right", "closed_door", {"closed_door": 0.6, "open_door": 0.4}),
    (12.0, "left", "open_hallway", "open_hallway"),
    (16.0, "left", "closed_door", "closed_door"), (16.0, "right", "open_door", "open_door"),
    (20.0, "right", "open_hallway", "open_hallway"),
    (24.0, "left", "open_door", {"open_door": 0.7, "closed_door": 0.3}),
    (28.0, "left", "closed_door", "closed_door"), (28.0, "right", "closed_door", "closed_door"),
    (32.0, "left", "open_hallway", "open_hallway"), (32.0, "right", "open_door", "open_door"),
    (36.0, "right", "closed_door", "closed_door"),
)


def corridor() -> Scenario:
    """Dervish's setting: a 40 m corridor, 2 m wide, with open and closed doors and open
    hallways on both sides; the robot drives to the far end and back. The scenario carries
    its topological map (a node per feature position, edges along the corridor)."""
    half, door, hall, recess = 1.0, 0.9, 2.0, 0.15
    seg: list[list[float]] = [[0.0, -half, 0.0, half], [40.0, -half, 40.0, half]]
    for side in ("left", "right"):
        sgn = 1.0 if side == "left" else -1.0
        y = sgn * half
        gaps = sorted((x, kind) for x, sd, kind, _ in _CORRIDOR if sd == side)
        x0 = 0.0
        for x, kind in gaps:
            w = hall if kind == "open_hallway" else door
            a, b = x - w / 2, x + w / 2
            seg.append([x0, y, a, y])
            x0 = b
            if kind == "closed_door":       # a door set back in its frame
                yr = y + sgn * recess
                seg += [[a, y, a, yr], [a, yr, b, yr], [b, yr, b, y]]
            elif kind == "open_door":       # a room 2.5 m deep behind it
                yr = y + sgn * 2.5
                seg += [[a, y, a - 1.0, y], [a - 1.0, y, a - 1.0, yr], [a - 1.0, yr, b + 1.0, yr],
                        [b + 1.0, yr, b + 1.0, y], [b + 1.0, y, b, y]]
            else:                           # a side corridor 6 m long
                yr = y + sgn * 6.0
                seg += [[a, y, a, yr], [a, yr, b, yr], [b, yr, b, y]]
        seg.append([x0, y, 40.0, y])
    xs = sorted({x for x, *_ in _CORRIDOR})
    nodes = []
    for i, x in enumerate(xs):
        sides = {sd: belief for xx, sd, _, belief in _CORRIDOR if xx == x}
        nodes.append({"name": f"n{i + 1}", "x": x, "y": 0.0, "heading": 0.0,
                      "left": sides.get("left", "wall"), "right": sides.get("right", "wall")})
    edges = [{"from": f"n{i + 1}", "to": f"n{i + 2}", "length": xs[i + 1] - xs[i],
              "heading": 0.0} for i in range(len(xs) - 1)]
    topo = {"format_version": 1, "frame_id": "world", "nodes": nodes, "edges": edges}
    run = RunPlan((1.0, 0.0, 0.0), ((39.0, 0.0), (1.0, 0.0)), label="there and back")
    return Scenario("corridor", World(np.array(seg, dtype=float)), (run,), topology=topo)


def parallel() -> Scenario:
    """Two identical parallel corridors (30 m × 2 m, alcoves at the same places) joined at
    both ends: the robot goes east through one, west through the other, and east through
    the first again. Locally the corridors are indistinguishable: the classic trap for
    loop closure (a match across the dividing wall fits as well as a true one)."""
    seg: list[list[float]] = []
    for yc in (0.0, 2.6):                       # corridor centre lines
        lo, hi = yc - 1.0, yc + 1.0
        for y, sgn in ((hi, 1.0), (lo, -1.0)):
            xs = [0.0]
            for ax in (6.0, 13.0, 21.0):        # alcoves 1 m wide, 0.5 m deep, both walls
                seg.append([xs[-1], y, ax - 0.5, y])
                seg += [[ax - 0.5, y, ax - 0.5, y + sgn * 0.5],
                        [ax - 0.5, y + sgn * 0.5, ax + 0.5, y + sgn * 0.5],
                        [ax + 0.5, y + sgn * 0.5, ax + 0.5, y]]
                xs.append(ax + 0.5)
            seg.append([xs[-1], y, 30.0, y])
    # joining halls at both ends; the dividing wall's ends closed
    seg += [[-2.0, -1.0, 0.0, -1.0], [-2.0, -1.0, -2.0, 3.6], [-2.0, 3.6, 0.0, 3.6],
            [0.0, 1.0, 0.0, 1.6], [30.0, -1.0, 32.0, -1.0], [32.0, -1.0, 32.0, 3.6],
            [32.0, 3.6, 30.0, 3.6], [30.0, 1.0, 30.0, 1.6]]
    seg = [s_ for s_ in seg if not (s_[0] == 0.0 and s_[2] == 0.0 and s_[1] in (-1.0, 3.6))]
    run = RunPlan((1.0, 0.0, 0.0), ((31.0, 0.0), (31.0, 2.6), (-1.0, 2.6), (-1.0, 0.0),
                                    (29.0, 0.0)), label="east, west, east")
    return Scenario("parallel", World(np.array(seg, dtype=float)), (run,))


BUILTIN_SCENARIOS = {"corridor": corridor, "parallel": parallel, "square-path": square_path,
                     "office": office, "kidnap": kidnap, "lidar3d": lidar3d}
