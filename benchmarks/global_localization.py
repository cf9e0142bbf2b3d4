"""Global localization on worlds loctool was not tuned on: the generated floor-plan family.

Cases (fixed before any tuning; `cases()`):
- 30 unknown starts, seeds 1000–1029: kinds rooms, corridors, hall, ring in turn, every
  third building drawn at 40 × 30 m to 80 × 60 m, the others at the size the seed draws;
- the held-back world's twin: a 22 × 14 m ring corridor, a map_server map whose outside is
  unknown, 360 beams over 360°, the laser 12 cm ahead;
- 5 near-symmetric buildings (seeds 3000–3004), which count for false convergence only;
- 10 kidnappings (seeds 4000–4009): carried ≥ 5 m halfway through a 60 m route.
Each with the robot and laser the seed draws (pipeline.floorplans). The map handed to
localization cycles over the world file (rasterised by loctool), a map_server map with the
outside unknown (gridmap.world_grid) and the grid `build-map` makes of another run through
the same building along the same route (slam.anchor=ground_truth, so the map is in the world
frame, with SLAM's imperfections; kidnappings use the first two kinds only, since their
route cannot be mapped in one run). Every run goes through `loctool simulate`'s and
`loctool localize`'s own code (logs written as MCAP, read back); figures by
`metrics.global_run_scores`.

Per method (mcl, grid): global success (within 20 cm / 5° by 10 m of travel and staying
there), travel until then, false convergence (share of steps converged while > 0.5 m off),
spurious recoveries (runs without kidnapping), kidnappings recovered within 15 s, updates/s.
Targets: mcl success ≥ 95 %, grid ≥ 90 %, false convergence ≤ 1 %, 0 spurious recoveries,
kidnap ≥ 90 %. Beside them, AMCL (`amcl` binding, bench extra: beam model, tracking from
the true start; it cannot start globally) and loctool's MCL tracking the same way, ATE.

    python benchmarks/global_localization.py [--only N ...] [--methods mcl grid] [--quick]
        [--keep DIR] [--json OUT.json] [--no-amcl] [--amcl-cases N] [--jobs N]

``--jobs`` (2) cases run side by side, each in its own worker; each localization is one
process, so updates/s are measured with the other cases running beside it.

``--quick`` is the test's subset (tests/pipeline/test_world_family.py).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from loctool.cli.main import run as loctool
from loctool.formats.config import load_config, nested_settings
from loctool.formats.gridmap import write_grid_map
from loctool.formats.logwriter import LOG_NAMES
from loctool.formats.worldio import write_simulated_run, write_world
from loctool.pipeline.floorplans import generate
from loctool.pipeline.gridmap import world_grid
from loctool.pipeline.metrics import global_run_scores
from loctool.pipeline.simulate import simulate_plan
from loctool.pipeline.stages import SimulateStage
from loctool.pipeline.worlds import RunPlan, Scenario

NONSYM = ("rooms", "corridors", "hall", "ring")
#: the loctool executable beside this interpreter; a localization run may take this long
LOCTOOL = str(Path(sys.executable).with_name("loctool"))
RUN_TIMEOUT_S = 240
MAPS = ("map_server", "world", "build_map")


@dataclass(frozen=True)
class Case:
    """One (world, start) pair: the building's seed, kind and size, the route, the map."""

    name: str
    seed: int
    kind: str | None
    size: tuple[float, float] | None
    map: str
    kidnap: bool = False
    length_m: float = 40.0
    role: str = "success"           # success | symmetric (false convergence only)
    extra: dict[str, object] = field(default_factory=dict)


def _large(i: int) -> tuple[float, float]:
    rng = np.random.default_rng([7, i])
    w = int(rng.integers(40, 81))
    return float(w), float(rng.integers(30, min(w, 60) + 1))


def cases() -> list[Case]:
    out = [Case(f"u{i:02d}", 1000 + i, NONSYM[i % 4], _large(i) if i % 3 == 0 else None,
                MAPS[i % 3]) for i in range(30)]
    out.append(Case("heldback", 2000, "ring", (22.0, 14.0), "map_server", extra={
        "simulate.laser.beams": 360, "simulate.laser.fov": 2 * np.pi, "robot.laser.x": 0.12,
        "robot.laser.y": 0.0}))
    out += [Case(f"s{i}", 3000 + i, "symmetric", None, MAPS[i % 3], role="symmetric")
            for i in range(5)]
    out += [Case(f"k{i}", 4000 + i, NONSYM[i % 4], None, MAPS[i % 2], kidnap=True,
                 length_m=60.0) for i in range(10)]
    return out


def quick_cases() -> list[Case]:
    """The test's subset: two small buildings (a ring, rooms) from unknown starts."""
    return [Case("q0", 5000, "ring", (16.0, 12.0), "map_server", length_m=25.0),
            Case("q1", 5001, "rooms", (14.0, 12.0), "world", length_m=25.0)]


def _simulate(folder: Path, sc: Scenario, settings: dict[str, object], seed: int) -> Path:
    """One run of ``sc`` as `loctool simulate` writes it (its own code); the log's path."""
    cfg = load_config(SimulateStage, [], [], base=nested_settings(settings))
    run = simulate_plan(sc, 0, sc.runs[0], cfg.simulate, cfg.robot, seed, "mcap",
                        LOG_NAMES["mcap"])
    write_simulated_run(folder, "mcap", run, cfg.robot, cfg.simulate.compression)
    return folder / LOG_NAMES["mcap"]


def prepare(case: Case, work: Path) -> dict[str, Any]:
    """The case's log, map and kidnapping time, written under ``work``."""
    gw = generate(case.seed, case.kind, case.size)
    settings = {**gw.overrides, **case.extra}
    plan = gw.route(np.random.default_rng([case.seed, 1]), case.length_m, case.kidnap)
    sc = Scenario(case.name, gw.world, (plan,), overrides=settings)
    work.mkdir(parents=True)
    log = _simulate(work / "run", sc, settings, case.seed)
    truth = yaml.safe_load((work / "run" / "truth.yaml").read_text())
    kid = next((e["stamp_ns"] for e in truth.get("events", []) if e["type"] == "kidnap"), None)
    if case.map == "world":
        mp = work / "world.yaml"
        write_world(mp, gw.world)
    elif case.map == "map_server":
        mp = work / "map.yaml"
        write_grid_map(mp, world_grid(gw.world, 0.05, unknown_outside=True))
    else:
        other = RunPlan(*_other_route(gw, case, plan))
        log2 = _simulate(work / "other", Scenario(case.name, gw.world, (other,)), settings,
                         case.seed + 1)
        if loctool(["-q", "build-map", str(log2), "--set", "slam.anchor=ground_truth",
                    "-o", str(work / "slam")]) != 0:
            raise RuntimeError(f"{case.name}: build-map failed")
        mp = work / "slam" / "map.yaml"
    return {"log": log, "map": mp, "kidnap_ns": kid, "world": gw, "plan": plan,
            "settings": settings, "travel": _travel(log)}


def _other_route(gw, case: Case, plan: RunPlan) -> tuple:
    """The mapping run: the case's own route driven again (the simulation seeded apart:
    other odometry and laser noise), so that the map covers where the robot goes. A
    kidnapped route cannot be driven through in one go: its mapping run is a route of its
    own, long enough to see most of the building."""
    if plan.kidnap is None:
        return plan.start, plan.waypoints
    p = gw.route(np.random.default_rng([case.seed, 2]), max(80.0, 1.5 * sum(gw.size)))
    return p.start, p.waypoints


def localize(case: Case, prep: dict[str, Any], method: str, out: Path,
             initial: tuple[float, float, float] | None = None) -> dict[str, Any]:
    """`loctool localize` of the case's log; its metrics and the scores of the run."""
    argv = ["-q", "localize", str(prep["log"]), "--method", method, "--map", str(prep["map"]),
            "-o", str(out), "--snapshots", ""]
    if initial is not None:
        argv += ["--initial-pose", ",".join(f"{v:.6f}" for v in initial)]
    t0 = time.perf_counter()
    try:      # a subprocess, as CI runs it: a run past RUN_TIMEOUT_S counts as failed
        code = subprocess.run([LOCTOOL, *argv], timeout=RUN_TIMEOUT_S,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
    except subprocess.TimeoutExpired:
        code = None
    wall = time.perf_counter() - t0
    if code != 0:
        return {"case": case.name, "method": method,
                "error": f"timeout after {RUN_TIMEOUT_S} s" if code is None else f"exit {code}"}
    m = json.loads((out / "metrics.json").read_text())
    with open(out / "status.csv") as fh:
        rows = list(csv.DictReader(fh))
    stamps = np.array([int(r["stamp_ns"]) for r in rows])
    t = (stamps - stamps[0]) * 1e-9
    err = np.column_stack([[float(r["error_m"]) for r in rows], np.zeros(len(rows)),
                           [float(r["error_rad"]) for r in rows]])
    conv = np.array([r["converged"] == "1" for r in rows])
    dist = np.interp(stamps, *prep["travel"])
    rec = [int(np.searchsorted(stamps, s)) for s in m["recovery_stamps_ns"]]
    kid = prep["kidnap_ns"]
    sc = global_run_scores(t, dist, err, conv, rec,
                           None if kid is None else (kid - stamps[0]) * 1e-9)
    return {"case": case.name, "method": method, "wall_s": wall,
            "updates_per_second": m.get("updates_per_second"), "ate_rmse_m": m.get("ate_rmse_m"),
            "map_fit_median": m.get("map_fit_median"), "localized": m.get("localized"), **sc}


def _travel(log: Path) -> tuple[np.ndarray, np.ndarray]:
    """The log's ground-truth stamps and the true distance travelled at each (read once per
    case; each method's scans interpolate it)."""
    from loctool.formats import ReadOptions, load_dataset
    from loctool.pipeline.stages import LocalizeStage
    cfg = load_config(LocalizeStage, [], [])
    gt = load_dataset(log, ReadOptions(cfg.ingest, cfg.robot)).require("ground_truth")
    xy = np.asarray(gt["position"])[:, :2]
    d = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return np.asarray(gt.stamps), d


def summarise(results: list[dict[str, Any]], roles: dict[str, Case]) -> dict[str, Any]:
    """The per-method figures of the table."""
    out = {}
    for method in sorted({r["method"] for r in results}):
        rs = [r for r in results if r["method"] == method]
        ok = [r for r in rs if "error" not in r]
        succ = [r for r in ok if roles[r["case"]].role == "success"]
        n_succ = sum(1 for r in rs if roles[r["case"]].role == "success")
        nokid = [r for r in ok if not roles[r["case"]].kidnap]
        kid = [r for r in ok if roles[r["case"]].kidnap]
        after = [r["success_after_m"] for r in succ if r["success"]]
        steps = sum(r["steps"] for r in ok)
        out[method] = {
            "success": f"{sum(r['success'] for r in succ)}/{n_succ}",
            "success_share": sum(r["success"] for r in succ) / max(n_succ, 1),
            "success_after_m_median": float(np.median(after)) if after else None,
            "false_convergence_share": sum(r["false_convergence_steps"] for r in ok)
            / max(steps, 1),
            "spurious_recoveries": sum(r["spurious_recoveries"] for r in nokid),
            "kidnap_recovered": f"{sum(r['kidnap_recovered'] for r in kid)}/{len(kid)}",
            "kidnap_recovered_share": sum(r["kidnap_recovered"] for r in kid) / max(len(kid), 1)
            if kid else None,
            "updates_per_second_median": float(np.median(
                [r["updates_per_second"] for r in ok if r["updates_per_second"]])) if ok else None,
            "errors": len(rs) - len(ok),
        }
    return out


def amcl_tracking(case: Case, prep: dict[str, Any], out: Path) -> dict[str, Any] | None:
    """AMCL (beam model, tracking from the true start: all its binding can do) beside
    loctool's MCL doing the same, on a map_server or world map; ATE of each."""
    sys.path.insert(0, str(Path(__file__).parent))
    try:
        import amcl  # noqa: F401
    except ImportError:
        return None
    from _common import load_run
    from mcl import ate, run_amcl

    from loctool.formats.gridmap import grid_from_map_file
    from loctool.pipeline.mcl import MclConfig
    from loctool.pipeline.odometry import integrate
    from loctool.pipeline.stages import LocalizeStage
    if case.map == "build_map":
        return None
    scans, stamps, deltas, truth, inc = load_run(prep["log"], LocalizeStage)
    dr = integrate(inc)
    odo = np.column_stack([np.interp(stamps, dr.stamps, dr.poses[:, c]) if c < 2 else
                           np.interp(stamps, dr.stamps, np.unwrap(dr.poses[:, 2]))
                           for c in range(3)])
    grid = grid_from_map_file(prep["map"], "world" if case.map == "world" else "grid", 0.05)
    cfg = MclConfig(model="beam")
    mount = (float(prep["settings"].get("robot.laser.x", 0.1)),
             float(prep["settings"].get("robot.laser.y", 0.0)))
    t0 = time.perf_counter()
    poses, per_update = run_amcl(scans, grid, deltas, truth, odo, cfg, mount)
    theirs = {"amcl_ate_m": ate(poses, truth), "amcl_ms_per_update": per_update * 1e3,
              "amcl_s": time.perf_counter() - t0}
    ours = localize(case, prep, "mcl", out, initial=tuple(truth[0]))
    return {"case": case.name, **theirs, "mcl_tracking_ate_m": ours.get("ate_rmse_m")}


def run_case(c: Case, work: Path, methods: list[str], with_amcl: bool
             ) -> tuple[list[dict[str, Any]], dict[str, Any] | None, list[str]]:
    """One case: its log and map, each method's run, AMCL's tracking if asked; the results
    and the lines to print (a worker process runs it)."""
    t0 = time.perf_counter()
    prep = prepare(c, work)
    sim_s = time.perf_counter() - t0
    gw = prep["world"]
    results, lines = [], []
    for method in methods:
        r = localize(c, prep, method, work / method)
        r["sim_s"] = sim_s
        results.append(r)
        lines.append(f"{c.name:8s} {gw.kind:9s} {gw.size[0]:4.0f}x{gw.size[1]:<3.0f} "
                     f"{c.map:10s} {method:4s} " + (r.get("error") or
                     f"success {r['success']!s:5s} after {_f(r['success_after_m'])} m, "
                     f"false conv {r['false_convergence_steps']}/{r['steps']}, "
                     f"spurious rec {r['spurious_recoveries']}, "
                     + (f"kidnap {_f(r.get('kidnap_recovered_s'))} s, " if c.kidnap else "")
                     + f"{_f(r['updates_per_second'], 0)} upd/s, {r['wall_s']:.1f} s"))
    peer = amcl_tracking(c, prep, work / "mcl_tracking") if with_amcl else None
    if peer is not None:
        lines.append(f"{c.name:8s} tracking from the true start: AMCL ATE "
                     f"{peer['amcl_ate_m']:.3f} m ({peer['amcl_ms_per_update']:.1f} ms/update), "
                     f"loctool MCL ATE {_f(peer['mcl_tracking_ate_m'], 3)} m")
    return results, peer, lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--methods", nargs="*", default=["mcl", "grid"])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--no-amcl", action="store_true")
    ap.add_argument("--amcl-cases", type=int, default=6, help="cases AMCL tracks")
    ap.add_argument("--jobs", type=int, default=2, help="cases run side by side (each "
                    "localization is one process; updates/s are measured under that load)")
    a = ap.parse_args()
    todo = quick_cases() if a.quick else cases()
    if a.only:
        todo = [c for c in todo if c.name in a.only]
    roles = {c.name: c for c in todo}
    work = a.keep or Path(tempfile.mkdtemp(prefix="loctool-family-"))
    # AMCL tracks the first cases its binding can run (a given map file, no kidnapping)
    amcl = set() if a.no_amcl else set([c.name for c in todo if not c.kidnap and c.role ==
                                        "success" and c.map != "build_map"][:a.amcl_cases])
    results, peers = [], []
    t_all = time.perf_counter()
    try:
        with ProcessPoolExecutor(a.jobs) as pool:
            futures = [pool.submit(run_case, c, work / c.name, a.methods, c.name in amcl)
                       for c in todo]
            for fut in as_completed(futures):
                rs, peer, lines = fut.result()
                results += rs
                peers += [peer] if peer is not None else []
                print("\n".join(lines), flush=True)
    finally:
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    order = {c.name: i for i, c in enumerate(todo)}
    results.sort(key=lambda r: (order[r["case"]], a.methods.index(r["method"])))
    peers.sort(key=lambda p: order[p["case"]])
    summary = summarise(results, roles)
    print(f"\n{len(todo)} cases in {time.perf_counter() - t_all:.0f} s")
    for method, s in summary.items():
        print(f"{method}: success {s['success']} ({s['success_share']:.0%}; target "
              f"{'95' if method == 'mcl' else '90'} %), median travel until then "
              f"{_f(s['success_after_m_median'])} m, false convergence "
              f"{s['false_convergence_share']:.2%} of steps (target <= 1 %), spurious "
              f"recoveries {s['spurious_recoveries']} (target 0), kidnap recovered within 15 s "
              f"{s['kidnap_recovered']}, median {_f(s['updates_per_second_median'], 0)} "
              f"updates/s, {s['errors']} runs failed")
    if peers:
        a_ate = [p["amcl_ate_m"] for p in peers]
        o_ate = [p["mcl_tracking_ate_m"] for p in peers if p["mcl_tracking_ate_m"] is not None]
        print(f"tracking from the true start on {len(peers)} cases: AMCL ATE median "
              f"{np.median(a_ate):.3f} m, loctool MCL {np.median(o_ate):.3f} m")
    if a.json:
        a.json.write_text(json.dumps({"results": results, "summary": summary,
                                      "peers": peers}, indent=1, default=float))


def _f(v, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


if __name__ == "__main__":
    main()
