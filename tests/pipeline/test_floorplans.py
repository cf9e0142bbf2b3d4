"""Procedural floor plans (pipeline/floorplans.py): reproducible, varied, routes that keep
their clearance, maps whose outside is unknown, and `loctool simulate family:SEED`."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import yaml

from loctool.formats.config import load_config, nested_settings
from loctool.formats.gridmap import read_grid_map, write_grid_map
from loctool.formats.logs import open_log
from loctool.formats.worldio import load_scenario, read_world
from loctool.pipeline import floorplans as fp
from loctool.pipeline.errors import ConfigError
from loctool.pipeline.gridmap import FREE, OCCUPIED, UNKNOWN, world_grid
from loctool.pipeline.records import GroundTruth, Scan
from loctool.pipeline.simulate import LaserSim, _walls_within, raycast
from loctool.pipeline.stages import SimulateStage
from loctool.pipeline.worlds import RunPlan

SEEDS = range(50)


def distance_to_walls(points: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Exact distance (N,) from points (N, 2) to the nearest of the segments (K, 4)."""
    p0, d = segments[:, :2], segments[:, 2:] - segments[:, :2]
    l2 = np.maximum((d ** 2).sum(axis=1), 1e-12)
    out = np.empty(len(points))
    for k in range(0, len(points), 512):
        q = points[k:k + 512, None, :]
        t = np.clip(((q - p0) * d).sum(axis=-1) / l2, 0.0, 1.0)
        out[k:k + 512] = np.linalg.norm(q - (p0 + t[..., None] * d), axis=-1).min(axis=1)
    return out


def driven_legs(plan: RunPlan) -> list[tuple[np.ndarray, np.ndarray]]:
    """The straight legs the robot drives: from the start through the waypoints, the leg
    after a kidnapping starting from where the robot was put."""
    pts = [np.array(plan.start[:2])] + [np.array(w) for w in plan.waypoints]
    legs = list(zip(pts[:-1], pts[1:]))
    if plan.kidnap is not None:
        k = plan.kidnap.after_waypoint
        legs[k + 1] = (np.array(plan.kidnap.to[:2]), pts[k + 2])
    return legs


def sampled(legs: list[tuple[np.ndarray, np.ndarray]], step: float = 0.02) -> np.ndarray:
    return np.concatenate([a + np.linspace(0.0, 1.0, int(np.hypot(*(b - a)) / step) + 2)[:, None]
                           * (b - a) for a, b in legs])


@pytest.fixture(scope="module")
def small_worlds() -> dict[str, fp.GeneratedWorld]:
    """One small building of each kind."""
    sizes = {"rooms": (18, 14), "corridors": (20, 15), "hall": (24, 18), "ring": (22, 14),
             "symmetric": (24, 18)}
    return {k: fp.generate(11, k, sizes[k]) for k in fp.KINDS}


def test_same_seed_same_world_and_plans_other_seeds_differ():
    a, b = fp.generate(7), fp.generate(7)
    assert (a.kind, a.size, a.overrides) == (b.kind, b.size, b.overrides)
    np.testing.assert_array_equal(a.world.segments, b.world.segments)
    np.testing.assert_array_equal(a.free, b.free)
    assert a.plans(2, 30.0, kidnap=True) == b.plans(2, 30.0, kidnap=True)
    # a route does not depend on how many are asked for
    assert a.plans(1, 30.0)[0] == a.plans(3, 30.0)[0]
    c = fp.generate(8)
    assert c.world.segments.shape != a.world.segments.shape or \
        not np.array_equal(c.world.segments, a.world.segments)
    assert c.plans(1, 30.0) != a.plans(1, 30.0)
    # the robot of a seed does not depend on the kind or size asked for
    assert fp.generate(7, "ring", (22, 14)).overrides == a.overrides
    assert fp.draw_spec(7) == fp.draw_spec(7) and fp.draw_spec(7).kind == a.kind


def test_kinds_and_sizes_across_seeds():
    specs = [fp.draw_spec(s) for s in SEEDS]
    assert {s.kind for s in specs} == set(fp.KINDS)
    w = np.array([s.size[0] for s in specs])
    h = np.array([s.size[1] for s in specs])
    assert w.min() >= 10 and h.min() >= 10 and w.max() <= 80 and h.max() <= 60
    assert w.min() <= 12 and h.min() <= 11            # down to about 10 m × 10 m
    assert w.max() >= 70 and h.max() >= 50            # up to about 80 m × 60 m
    assert np.mean((w >= 40) & (h >= 30)) >= 0.25
    for s in (0, 5):                                   # the spec is what generate builds
        g = fp.generate(s)
        assert (g.kind, g.size, g.overrides) == (specs[s].kind, specs[s].size,
                                                 specs[s].overrides)


def test_overrides_are_simulate_settings_in_their_ranges():
    for s in SEEDS:
        o = fp.draw_spec(s).overrides
        cfg = load_config(SimulateStage, base=nested_settings(o))   # every key is known
        lz, err = cfg.simulate.laser, cfg.simulate.errors
        assert lz.beams in fp.BEAMS
        assert round(math.degrees(lz.fov)) in fp.FOV_DEG
        assert 5.6 <= lz.range_max <= 30.0
        assert 0.005 <= lz.sigma <= 0.03 and 0.0 <= lz.dropout <= 0.03
        assert 0.0 <= cfg.robot.laser.x <= 0.25 and -0.05 <= cfg.robot.laser.y <= 0.05
        assert 0.99 <= err.E_d <= 1.01 and 0.97 <= err.E_b <= 1.03
        assert 1e-5 <= err.k_r <= 1e-3 and 1e-5 <= err.k_l <= 1e-3
        assert 0.3 <= cfg.simulate.motion.v_max <= 1.0
    # the user's settings win over the world's
    o = fp.draw_spec(3).overrides
    cfg = load_config(SimulateStage, overrides=["simulate.laser.beams=90"],
                      base=nested_settings(o))
    assert cfg.simulate.laser.beams == 90
    assert cfg.simulate.laser.range_max == o["simulate.laser.range_max"]


def test_ring_instance_is_a_22_by_14_ring_around_rooms():
    for seed in (0, 1, 2):
        g = fp.generate(seed, kind="ring", size=(22, 14))
        seg = g.world.segments
        assert g.size == (22.0, 14.0) and g.kind == "ring" and not g.symmetric
        assert seg[:, [0, 2]].min() == 0.0 and seg[:, [0, 2]].max() == 22.0
        assert seg[:, [1, 3]].min() == 0.0 and seg[:, [1, 3]].max() == 14.0
        # a closed loop of free tiles 0.9 m inside the outer walls (the ring corridor),
        # walls and at least two rooms inside it
        t = g.tile
        lo, hi_x, hi_y = int(0.9 / t), int((22 - 0.9) / t), int((14 - 0.9) / t)
        f = g.free
        assert f[lo, lo:hi_x].all() and f[hi_y, lo:hi_x].all()
        assert f[lo:hi_y, lo].all() and f[lo:hi_y, hi_x].all()
        inner = f[lo + int(1.5 / t):hi_y - int(1.5 / t), lo + int(1.5 / t):hi_x - int(1.5 / t)]
        assert (~inner).any()
        assert g.rooms >= 2
        assert 50 <= len(seg) <= 400


def test_symmetric_worlds_are_mirror_symmetric():
    mirrors = set()
    for seed in range(6):
        g = fp.generate(seed, kind="symmetric", size=(24, 18))
        assert g.symmetric and g.mirror in ("x", "xy")
        mirrors.add(g.mirror)
        cells = world_grid(g.world, 0.05, unknown_outside=False).cells
        np.testing.assert_array_equal(cells, cells[:, ::-1])
        np.testing.assert_array_equal(g.free, g.free[:, ::-1])
        if g.mirror == "xy":
            np.testing.assert_array_equal(cells, cells[::-1, :])
        mirrored = np.round(g.world.segments * [-1, 1, -1, 1] + [24, 0, 24, 0], 6)
        assert {tuple(sorted([tuple(s[:2]), tuple(s[2:])])) for s in mirrored} == \
            {tuple(sorted([tuple(s[:2]), tuple(s[2:])])) for s in g.world.segments}
    assert mirrors == {"x", "xy"}
    assert not fp.generate(0, kind="ring", size=(24, 18)).symmetric


def test_route_legs_keep_their_clearance_and_kidnaps_land_free(small_worlds):
    for kind, g in small_worlds.items():
        seg = g.world.segments
        w, h = g.size
        for plan in g.plans(2, 40.0) + g.plans(2, 40.0, kidnap=True):
            pts = sampled(driven_legs(plan))
            assert distance_to_walls(pts, seg).min() >= 0.4, (kind, plan.label)
            assert ((pts >= 0) & (pts <= [w, h])).all()
            length = sum(np.hypot(*(b - a)) for a, b in driven_legs(plan))
            assert 0.7 * 40 <= length <= 1.2 * 40, (kind, length)
            if plan.kidnap is not None:
                k = plan.kidnap.after_waypoint
                assert 0 <= k < len(plan.waypoints) - 1
                to = np.array(plan.kidnap.to[:2])
                assert np.hypot(*(to - plan.waypoints[k])) >= 5.0
                col, row = np.floor(to / g.tile).astype(int)
                assert g.free[row, col] and g.clear[row, col]
                assert distance_to_walls(to[None], seg)[0] >= 0.45


def test_large_world_is_fast_and_its_routes_clear():
    t0 = time.perf_counter()
    g = fp.generate(21, kind="corridors", size=(80, 60))
    plans = g.plans(1, 60.0)
    assert time.perf_counter() - t0 < 2.0
    assert 300 <= len(g.world.segments) <= 2500
    pts = sampled(driven_legs(plans[0]), 0.05)
    assert distance_to_walls(pts, g.world.segments).min() >= 0.4


def test_world_grid_leaves_the_outside_unknown_and_round_trips(tmp_path, small_worlds):
    g = small_worlds["rooms"]
    grid = world_grid(g.world, 0.05, unknown_outside=True)
    xs, ys = grid.centres()
    outside = ((xs[None, :] < -0.01) | (xs[None, :] > g.size[0] + 0.01)
               | (ys[:, None] < -0.01) | (ys[:, None] > g.size[1] + 0.01))
    assert (grid.cells[outside] == UNKNOWN).all()
    # the routes' free space is free, and no free cell touches an unknown one
    nodes = g.free_poses(np.random.default_rng(0), 200)
    r, c = grid.to_cell(nodes[:, 0], nodes[:, 1])
    assert (grid.cells[r, c] == FREE).all()
    free = grid.cells == FREE
    unknown = np.pad(grid.cells == UNKNOWN, 1)
    assert not (free & (unknown[:-2, 1:-1] | unknown[2:, 1:-1] | unknown[1:-1, :-2]
                        | unknown[1:-1, 2:])).any()
    assert free.sum() * 0.05 ** 2 == pytest.approx(g.free.sum() * g.tile ** 2, rel=0.15)
    plain = world_grid(g.world, 0.05, unknown_outside=False)
    assert set(np.unique(plain.cells)) == {FREE, OCCUPIED}
    np.testing.assert_array_equal(plain.cells == OCCUPIED, grid.cells == OCCUPIED)
    write_grid_map(tmp_path / "map.yaml", grid)
    back = read_grid_map(tmp_path / "map.yaml")
    np.testing.assert_array_equal(back.cells, grid.cells)
    assert back.origin == pytest.approx(grid.origin)


def test_raycast_against_the_walls_in_range_is_the_same():
    g = fp.generate(4, kind="hall", size=(40, 30))
    poses = g.free_poses(np.random.default_rng(1), 64)
    angles = poses[:, 2:3] + np.linspace(-np.pi, np.pi, 90)[None, :]
    for reach in (5.6, 30.0):
        near = _walls_within(g.world, poses[:, :2], reach)
        assert len(near.segments) <= len(g.world.segments)
        full, _ = raycast(g.world, poses[:, :2], angles, reach)
        part, _ = raycast(near, poses[:, :2], angles, reach)
        np.testing.assert_array_equal(full, part)
    assert len(_walls_within(g.world, poses[:1, :2], 5.6).segments) < len(g.world.segments)


def test_scenario_file_names_a_generated_world(tmp_path):
    p = tmp_path / "gen.yaml"
    p.write_text(yaml.safe_dump({"world": {"generate": 5, "kind": "ring", "size": [22, 14]}}))
    sc = load_scenario(str(p))
    g = fp.generate(5, "ring", (22, 14))
    np.testing.assert_array_equal(sc.world.segments, g.world.segments)
    assert sc.runs == g.plans(1, fp.DEFAULT_ROUTE_M) and sc.overrides == g.overrides
    p.write_text(yaml.safe_dump({"world": {"generate": 5, "kind": "ring", "size": [22, 14]},
                                 "runs": {"count": 2, "length_m": 20, "kidnap": True}}))
    sc = load_scenario(str(p))
    assert len(sc.runs) == 2 and all(r.kidnap is not None for r in sc.runs)
    p.write_text(yaml.safe_dump({"world": {"generate": 5},
                                 "runs": [{"start": [2, 2, 0], "waypoints": [[3, 2]]}]}))
    assert load_scenario(str(p)).runs[0].waypoints == ((3.0, 2.0),)
    p.write_text(yaml.safe_dump({"world": {"generate": 5, "sise": [20, 20]}}))
    with pytest.raises(ConfigError, match="unknown key `sise`"):
        load_scenario(str(p))
    p.write_text(yaml.safe_dump({"world": {"generate": 5, "size": [5, 20]}}))
    with pytest.raises(ConfigError, match="gen.yaml.*between 10 and 100 m"):
        load_scenario(str(p))
    with pytest.raises(ConfigError, match="family:SEED:KIND"):
        load_scenario("family:3:castle")
    with pytest.raises(ConfigError, match="family:SEED"):
        load_scenario("family:x")
    assert load_scenario("family:3:ring").name == "family:3:ring"


def test_simulate_family_writes_the_worlds_laser_and_a_truth_inside(loctool, tmp_path):
    out = tmp_path / "sim"
    r = loctool("-q", "simulate", "family:3", "-o", out,
                "--set", "simulate.physics_rate_hz=50", "--set", "simulate.imu.rate_hz=10",
                "--set", "simulate.odometry_rate_hz=10",
                "--set", "simulate.ground_truth_rate_hz=10", "--set", "simulate.laser.rate_hz=5")
    assert r.code == 0, r
    g = fp.generate(3)
    beams = g.overrides["simulate.laser.beams"]
    assert isinstance(LaserSim().beams, int) and beams != LaserSim().beams
    np.testing.assert_allclose(read_world(out / "world.yaml").segments, g.world.segments)
    run = yaml.safe_load((out / "run.yaml").read_text())
    assert run["config"]["simulate"]["laser"]["beams"] == beams
    assert run["config"]["robot"]["laser"]["x"] == g.overrides["robot.laser.x"]
    truth = yaml.safe_load((out / "run_000" / "truth.yaml").read_text())
    assert truth["scenario"] == "family:3:corridors" and truth["distance_m"] > 40
    scans, positions = 0, []
    with open_log(out / "run_000" / "log.mcap") as reader:
        for _, _, rec in reader.messages():
            if isinstance(rec, Scan):
                assert len(rec.ranges) == beams
                scans += 1
            elif isinstance(rec, GroundTruth):
                positions.append(rec.position[:2])
    assert scans > 100
    xy = np.array(positions)
    w, h = g.size
    assert ((xy > 0.3) & (xy < np.array([w - 0.3, h - 0.3]))).all()
    # the route driven keeps away from the walls
    assert distance_to_walls(xy, g.world.segments).min() > 0.3
