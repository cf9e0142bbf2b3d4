"""Localization on real logs nobody on this project recorded: the CARMEN logs in
``$LOCTOOL_DATA/carmen`` (intel, fr079, mit-csail, fr-clinic, laserazosSM3).

Per log, with its robot profile (``configs/examples/carmen_<log>.yaml``, fitted from the log
by `loctool calibrate odometry --reference`; ``--profile default`` runs the built-in one):
- ``build-map`` of the log: the map, and the reference, its SLAM trajectory at the
  keyframes (the scans the graph holds; in between trajectory.tum is the odometry);
- ``localize --method mcl`` and ``--method grid`` from an unknown start, ``--method ekf``
  on the line map ``build-map --type lines`` makes from the SLAM poses, from the
  reference's first pose;
- scored after the first 10 m of travel: APE RMSE at the keyframes (no alignment: the
  map's frame is the reference's), recoveries, the travel until converged, localized;
- second visit (``--second-visit``): the map of the log's first half, the second half
  localized in it (mcl, grid, unknown start); the reference is the full log's SLAM
  trajectory SE(2)-aligned onto the first half's; APE over all its keyframes, and over
  those within 1 m of the first half's path alone (``revisited``: the second half also
  drives where the first half never went, and the map knows nothing there);
- kidnapping (``--kidnap LOG``): 30 s cut out of the log's middle; mcl's estimate must be
  back within 20 cm and 5° of the reference within 15 s of the cut;
- wrong map: laserazosSM3 in mit-csail's map, every method: localized must be false;
- AMCL beside (``--amcl``, the bench extra's binding): tracking from the reference's first
  pose, AMCL and loctool's MCL, APE after 10 m.
Targets (issue 19): APE ≤ 0.10 m (mcl, ekf), ≤ 0.15 m (grid); 0 recoveries; converged
within 10 m on at least 4 of the 5 logs; the kidnapping recovered within 15 s; every
right-map run localized: true, every wrong-map run false.

    python benchmarks/real_localization.py [--logs NAME ...] [--methods mcl grid ekf]
        [--work DIR] [--second-visit] [--kidnap NAME] [--no-wrong-map]
        [--profile fitted|default] [--amcl] [--json OUT.json]

``--work`` keeps the maps between runs (they are rebuilt only when missing).
"""

from __future__ import annotations

import argparse
import bz2
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from loctool.formats.trajectory import read_tum
from loctool.pipeline.geometry import compose2, quat_to_yaw, wrap_angle
from loctool.pipeline.metrics import umeyama
from loctool.pipeline.posegraph import se2_between

REPO = Path(__file__).resolve().parents[1]
LOCTOOL = str(Path(sys.executable).with_name("loctool"))
LOGS = {"intel": "intel.clf.bz2", "fr079": "fr079.clf.bz2", "mit-csail": "mit-csail.clf.bz2",
        "fr-clinic": "fr-clinic_robotlaser.clf.bz2", "laserazosSM3": "laserazosSM3.log"}
#: APE is scored after this much travel (issue 19: the first 10 m are the global start's)
SCORE_AFTER_M = 10.0
TARGET_APE = {"mcl": 0.10, "ekf": 0.10, "grid": 0.15}
KIDNAP_CUT_S, KIDNAP_WITHIN_S = 30.0, 15.0
OK_M, OK_RAD = 0.2, float(np.radians(5.0))
#: second visit: a keyframe revisits a place when the first half passed this close to it
REVISIT_M = 1.0


def data_dir() -> Path:
    d = os.environ.get("LOCTOOL_DATA")
    if not d:
        sys.exit("LOCTOOL_DATA is not set (the folder with carmen/; CI sets ../shared/data)")
    return Path(d) / "carmen"


def profile(name: str, which: str) -> list[str]:
    """The --config arguments of a log's robot profile."""
    return [] if which == "default" else [
        "--config", str(REPO / "configs" / "examples" / f"carmen_{name}.yaml")]


def loctool(*argv: str) -> tuple[int, float, str]:
    """One loctool command as CI runs it: exit code, wall time, stderr."""
    t0 = time.perf_counter()
    p = subprocess.run([LOCTOOL, "-q", *argv], stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True)
    return p.returncode, time.perf_counter() - t0, p.stderr


def build(log: Path, out: Path, prof: list[str], *extra: str) -> Path:
    """build-map of the log into ``out`` (kept when it is there already)."""
    if not (out / "metrics.json").exists():
        code, _, err = loctool("build-map", str(log), *prof, "-o", str(out), "--force", *extra)
        if code != 0:
            raise RuntimeError(f"build-map {log} failed: {err.strip()}")
    return out


def planar(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM file's stamps (ns) and x, y, θ."""
    st, pos, q = read_tum(path)
    return st, np.column_stack([pos[:, :2], quat_to_yaw(q)])


def keyframe_reference(map_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """The SLAM trajectory at its keyframes: the trajectory.tum rows whose poses are the
    graph's vertices (graph.g2o holds the keyframes in order)."""
    st, P = planar(map_dir / "trajectory.tum")
    V = np.array([[float(v) for v in ln.split()[2:5]]
                  for ln in (map_dir / "graph.g2o").read_text().splitlines()
                  if ln.startswith("VERTEX_SE2")])
    idx = []
    j = 0
    for v in V:           # vertices come in trajectory order: search forward
        d = np.hypot(P[j:, 0] - v[0], P[j:, 1] - v[1]) + np.abs(wrap_angle(P[j:, 2] - v[2]))
        k = j + int(np.argmin(d))
        if d[k - j] < 1e-6:
            idx.append(k)
            j = k
    idx_a = np.unique(np.array(idx, int))
    return st[idx_a], P[idx_a]


def travel(P: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(P[:, :2], axis=0).T))])


def at_keyframes(st: np.ndarray, P: np.ndarray, ref_st: np.ndarray, ref_P: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The estimate's poses at the reference's stamps it has, the reference's there, and
    those stamps."""
    i = np.searchsorted(st, ref_st)
    ok = (i < len(st)) & (st[np.minimum(i, len(st) - 1)] == ref_st)
    return P[i[ok]], ref_P[ok], ref_st[ok]


def ape_stats(est: np.ndarray, ref: np.ndarray, keep: np.ndarray | None = None
              ) -> dict[str, Any]:
    """APE of matched poses after the first 10 m of the reference's travel (of those
    ``keep`` marks, when given)."""
    e = np.hypot(*(est[:, :2] - ref[:, :2]).T)
    eth = np.abs(wrap_angle(est[:, 2] - ref[:, 2]))
    after = (travel(ref) > SCORE_AFTER_M)[:len(e)]      # (travel has one row for none)
    if keep is not None:
        after &= keep
    if not after.any():
        return {"ape_rmse_m": None, "ape_median_m": None, "ape_rot_rmse_deg": None,
                "share_over_0.5m": None, "keyframes_scored": 0}
    return {"ape_rmse_m": float(np.sqrt(np.mean(e[after] ** 2))),
            "ape_median_m": float(np.median(e[after])),
            "ape_rot_rmse_deg": float(np.degrees(np.sqrt(np.mean(eth[after] ** 2)))),
            "share_over_0.5m": float((e[after] > 0.5).mean()),
            "keyframes_scored": int(after.sum())}


def score(run: Path, ref_st: np.ndarray, ref_P: np.ndarray,
          revisited: np.ndarray | None = None) -> dict[str, Any]:
    """The run's APE against the reference at the reference's stamps, after 10 m; with
    ``revisited`` (stamps), also at those alone (``revisited_*``)."""
    m = json.loads((run / "metrics.json").read_text())
    est, ref, st = at_keyframes(*planar(run / "trajectory.tum"), ref_st, ref_P)
    extra: dict[str, Any] = {}
    if revisited is not None:
        keep = np.isin(st, revisited)
        rv = ape_stats(est, ref, keep)
        extra = {"revisited_ape_rmse_m": rv["ape_rmse_m"],
                 "revisited_ape_median_m": rv["ape_median_m"],
                 "revisited_share": float(keep.mean()) if keep.size else None}
    return {**ape_stats(est, ref), **extra,
            "recoveries": m.get("recoveries", 0), "converged_after_m": m.get("converged_after_m"),
            "localized": m.get("localized"), "localized_reason": m.get("localized_reason"),
            "match_rate": m.get("match_rate"), "map_fit_median": m.get("map_fit_median")}


def localize(log: Path, method: str, map_yaml: Path, out: Path, prof: list[str],
             *extra: str) -> dict[str, Any]:
    code, wall, err = loctool("localize", str(log), "--method", method, "--map", str(map_yaml),
                              *prof, "-o", str(out), "--force", "--snapshots", "", *extra)
    if code != 0:
        return {"error": f"exit {code}: {err.strip()[-300:]}"}
    return {"wall_s": wall}


def start_pose(P: np.ndarray) -> str:
    return ",".join(f"{v:.6f}" for v in P[0])


def run_log(name: str, work: Path, methods: list[str], which: str) -> list[dict[str, Any]]:
    """Every method on one log in its own build-map map."""
    log = data_dir() / LOGS[name]
    prof = profile(name, which)
    mp = build(log, work / name / "map", prof)
    ref_st, ref_P = keyframe_reference(mp)
    out = []
    for method in methods:
        run = work / name / method
        if method == "ekf":
            lines = build(log, work / name / "lines", prof, "--type", "lines", "--poses",
                          str(mp / "trajectory.tum"))
            r = localize(log, "ekf", lines / "map_lines.yaml", run, prof,
                         "--initial-pose", start_pose(ref_P))
        else:
            r = localize(log, method, mp / "map.yaml", run, prof)
        if "error" not in r:
            r.update(score(run, ref_st, ref_P))
        out.append({"log": name, "case": "own map", "method": method, **r})
    return out


def _odometry_fields(tok: list[str]) -> list[int]:
    """The token indices of the (x, y, θ) poses a FLASER or ODOM line carries."""
    if tok[0] == "ODOM":
        return [1]
    if tok[0] == "FLASER":
        n = int(tok[1])
        return [2 + n, 5 + n]             # the laser's pose, then the odometry's
    return []


def cut_log(src: Path, dst: Path, keep, kidnap: bool = False) -> None:
    """A CARMEN log with only the laser and odometry lines ``keep(t, i)`` accepts (t: the
    line's timestamp, None without one; i: its index among the timed lines). With
    ``kidnap``, the odometry after a cut continues from where it stopped (FLASER and ODOM
    lines), so that the robot is carried across the cut unseen."""
    opener = bz2.open if src.suffix == ".bz2" else open
    last = first_after = None
    dropped = False
    with opener(src, "rt") as fh, open(dst, "w") as out:
        i = 0
        for ln in fh:
            tok = ln.split()
            if not tok or tok[0] not in ("FLASER", "ROBOTLASER1", "ODOM", "RAWLASER1"):
                out.write(ln)
                continue
            t = None
            if len(tok) > 3:
                try:
                    float(tok[-2])
                except ValueError:               # "... ipc_timestamp hostname logger_t"
                    t = float(tok[-3])
            if keep(t, i):
                fields = _odometry_fields(tok) if kidnap else []
                if fields:
                    j = fields[-1]
                    pose = np.array([float(v) for v in tok[j:j + 3]])
                    if dropped and first_after is None:
                        first_after = pose
                    if first_after is not None and last is not None:
                        # P ↦ last ⊕ (first_after⁻¹ ⊕ P), for each pose on the line
                        for f in fields:
                            q = np.array([float(v) for v in tok[f:f + 3]])
                            d = se2_between(first_after, q)
                            tok[f:f + 3] = [f"{v:.6f}" for v in compose2(last, d)]
                        ln = " ".join(tok) + "\n"
                    elif first_after is None:
                        last = pose
                out.write(ln)
            else:
                dropped = True
            i += 1


def line_times(src: Path) -> tuple[float, float, int]:
    """The first and last timestamp of a CARMEN log's laser and odometry lines, and their
    count."""
    ts: list[float] = []
    n = 0

    def grab(t, i):
        nonlocal n
        n += 1
        if t is not None:
            ts.append(t)
        return False
    cut_log(src, Path(os.devnull), grab)
    return (min(ts), max(ts), n) if ts else (0.0, 0.0, n)


def _halfway(name: str, work: Path, which: str, sub: str
             ) -> tuple[Path, list[str], float, int, Path]:
    """A log, its profile's arguments, the middle of its lines' time span, their count,
    and a folder ``sub`` of the log's work folder for the case."""
    log = data_dir() / LOGS[name]
    t0, t1, n = line_times(log)
    d = work / name / sub
    d.mkdir(parents=True, exist_ok=True)
    return log, profile(name, which), 0.5 * (t0 + t1), n, d


def second_visit(name: str, work: Path, which: str) -> list[dict[str, Any]]:
    """The map of the first half, the second half localized in it (mcl, grid)."""
    log, prof, mid, n, d = _halfway(name, work, which, "halves")
    first, second = d / "first.clf", d / "second.clf"
    if not second.exists():
        cut_log(log, first, lambda t, i: (t <= mid) if t is not None else i < n // 2)
        cut_log(log, second, lambda t, i: (t > mid) if t is not None else i >= n // 2)
    mp = build(first, d / "map", prof)
    full = build(log, work / name / "map", prof)
    # the full log's keyframes, taken onto the first half's map frame by SE(2)
    fst, fP = planar(full / "trajectory.tum")
    hst, hP = planar(mp / "trajectory.tum")
    common, ia, ib = np.intersect1d(fst, hst, return_indices=True)
    if common.size < 10:
        raise RuntimeError(f"{name}: the halves share no stamps with the full log")
    al = umeyama(fP[ia, :2], hP[ib, :2])
    ref_st, ref_P = keyframe_reference(full)
    Rm = al.rotation
    ref_P = np.column_stack([al.apply(ref_P[:, :2]),
                             wrap_angle(ref_P[:, 2] + np.arctan2(Rm[1, 0], Rm[0, 0]))])
    sec = ref_st > (hst[-1] if hst.size else 0)
    # the places the first half went: where the map saw the robot's surroundings up close
    near, _ = cKDTree(hP[:, :2]).query(ref_P[sec, :2])
    revisited = ref_st[sec][near <= REVISIT_M]
    out = []
    for method in ("mcl", "grid"):
        run = d / method
        r = localize(second, method, mp / "map.yaml", run, prof)
        if "error" not in r:
            r.update(score(run, ref_st[sec], ref_P[sec], revisited))
        out.append({"log": name, "case": "second visit", "method": method, **r})
    return out


def kidnap(name: str, work: Path, which: str) -> dict[str, Any]:
    """30 s cut out of the log's middle; mcl's recovery time after the cut."""
    log, prof, a, _, d = _halfway(name, work, which, "kidnap")
    cut = d / "cut.clf"
    cut_log(log, cut, lambda t, i: t is None or not (a <= t < a + KIDNAP_CUT_S), kidnap=True)
    mp = build(log, work / name / "map", prof)
    ref_st, ref_P = keyframe_reference(mp)
    run = d / "mcl"
    r = localize(cut, "mcl", mp / "map.yaml", run, prof)
    if "error" in r:
        return {"log": name, "case": "kidnap", "method": "mcl", **r}
    est, ref, rs = at_keyframes(*planar(run / "trajectory.tum"), ref_st, ref_P)
    e = est - ref
    good = (np.hypot(e[:, 0], e[:, 1]) < OK_M) & (np.abs(wrap_angle(e[:, 2])) < OK_RAD)
    # the first keyframe after the cut (the lines' stamps are the scans')
    k_cut = int(np.searchsorted(rs, int((a + KIDNAP_CUT_S) * 1e9)))
    k_cut = k_cut if k_cut < len(rs) else None
    rec_s = None
    if k_cut is not None:
        later = np.nonzero(good[k_cut:])[0]
        for k in later:                       # back within the bar and staying (95 % of 10 s)
            j = k_cut + k
            win = (rs >= rs[j]) & (rs < rs[j] + 10**10)
            if good[win].mean() > 0.95:
                rec_s = float((rs[j] - rs[k_cut]) * 1e-9)
                break
    m = json.loads((run / "metrics.json").read_text())
    return {"log": name, "case": "kidnap", "method": "mcl", "wall_s": r["wall_s"],
            "recovered_after_s": rec_s, "recoveries": m.get("recoveries"),
            "localized": m.get("localized")}


def wrong_map(work: Path, which: str) -> list[dict[str, Any]]:
    """laserazosSM3 in mit-csail's maps: every method must say localized: false."""
    log = data_dir() / LOGS["laserazosSM3"]
    prof = profile("laserazosSM3", which)
    mit = build(data_dir() / LOGS["mit-csail"], work / "mit-csail" / "map",
                profile("mit-csail", which))
    lines = build(data_dir() / LOGS["mit-csail"], work / "mit-csail" / "lines",
                  profile("mit-csail", which), "--type", "lines", "--poses",
                  str(mit / "trajectory.tum"))
    out = []
    for method in ("mcl", "grid", "ekf"):
        run = work / "wrong_map" / method
        mp = lines / "map_lines.yaml" if method == "ekf" else mit / "map.yaml"
        extra = ("--initial-pose", "0,0,0") if method == "ekf" else ()
        r = localize(log, method, mp, run, prof, *extra)
        if "error" not in r:
            m = json.loads((run / "metrics.json").read_text())
            r.update(localized=m.get("localized"), localized_reason=m.get("localized_reason"),
                     recoveries=m.get("recoveries"))
        out.append({"log": "laserazosSM3", "case": "mit-csail's map", "method": method, **r})
    return out


def amcl_tracking(name: str, work: Path, which: str) -> dict[str, Any]:
    """AMCL (its Python binding, bench extra: beam model, 2000 particles; it cannot start
    globally) and loctool's MCL, both tracking from the reference's first pose in the
    log's build-map map with the log's profile; APE of each after 10 m."""
    sys.path.insert(0, str(Path(__file__).parent))
    from mcl import run_amcl  # the binding's driver (benchmarks/mcl.py)

    from loctool.formats import ReadOptions, load_dataset
    from loctool.formats.config import load_config
    from loctool.formats.gridmap import grid_from_map_file
    from loctool.pipeline.mcl import MclConfig
    from loctool.pipeline.odometry import integrate
    from loctool.pipeline.sensors import planar_mount, scan_motion
    from loctool.pipeline.stages import LocalizeStage
    log = data_dir() / LOGS[name]
    prof = profile(name, which)
    mp = build(log, work / name / "map", prof)
    ref_st, ref_P = keyframe_reference(mp)
    fst, fP = planar(mp / "trajectory.tum")
    cfg = load_config(LocalizeStage, [Path(p) for p in prof[1::2]], [])
    ds = load_dataset(log, ReadOptions(cfg.ingest, cfg.robot))
    motion = scan_motion(ds, cfg.robot, cfg.odometry.source)
    if not np.array_equal(motion.index, np.arange(len(motion.index))):
        # the driver walks the scan stream from its first scan: scans may only be left
        # out at the end
        return {"log": name, "case": "tracking", "method": "amcl",
                "error": "scans before the odometry starts: the AMCL driver needs them all"}
    mount = planar_mount(ds, cfg.robot, motion.scans)
    dr = integrate(motion.increments)
    odo = np.column_stack([np.interp(motion.stamps, dr.stamps, dr.poses[:, 0]),
                           np.interp(motion.stamps, dr.stamps, dr.poses[:, 1]),
                           np.interp(motion.stamps, dr.stamps, np.unwrap(dr.poses[:, 2]))])
    start = fP[np.searchsorted(fst, motion.stamps[0])]
    grid = grid_from_map_file(mp / "map.yaml", "grid", 0.05)
    t0 = time.perf_counter()
    poses, per_update = run_amcl(motion.scans, grid, motion.deltas,
                                 np.tile(start, (len(motion.stamps), 1)), odo,
                                 MclConfig(model="beam"), (mount[0], mount[1]))
    amcl_s = time.perf_counter() - t0
    run = work / name / "mcl_tracking"
    r = localize(log, "mcl", mp / "map.yaml", run, prof, "--initial-pose",
                 ",".join(f"{v:.6f}" for v in start))
    ours = score(run, ref_st, ref_P) if "error" not in r else {}
    return {"log": name, "case": "tracking", "method": "amcl",
            "amcl_ape_rmse_m": ape_stats(*at_keyframes(motion.stamps, poses, ref_st,
                                                       ref_P)[:2])["ape_rmse_m"],
            "amcl_s": amcl_s,
            "amcl_ms_per_update": per_update * 1e3, "mcl_ape_rmse_m": ours.get("ape_rmse_m"),
            "mcl_s": r.get("wall_s")}


def _f(v: Any, nd: int = 3) -> str:
    return "—" if v is None else f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def report(rows: list[dict[str, Any]]) -> None:
    for r in rows:
        if "error" in r:
            print(f"{r['log']:13s} {r['case']:15s} {r['method']:5s} {r['error']}")
            continue
        if r["case"] == "tracking":
            print(f"{r['log']:13s} tracking from the reference's first pose: AMCL APE "
                  f"{_f(r['amcl_ape_rmse_m'])} m ({_f(r['amcl_s'], 1)} s), loctool MCL APE "
                  f"{_f(r['mcl_ape_rmse_m'])} m ({_f(r['mcl_s'], 1)} s)")
            continue
        if r["case"] == "kidnap":
            print(f"{r['log']:13s} kidnap (30 s cut) mcl   recovered after "
                  f"{_f(r['recovered_after_s'], 1)} s (target ≤ {KIDNAP_WITHIN_S:.0f} s), "
                  f"{r['recoveries']} recoveries, localized {r['localized']}")
            continue
        if "ape_rmse_m" not in r:
            print(f"{r['log']:13s} {r['case']:15s} {r['method']:5s} localized "
                  f"{r['localized']} ({r['localized_reason']})")
            continue
        tgt = TARGET_APE[r["method"]]
        print(f"{r['log']:13s} {r['case']:15s} {r['method']:5s} APE {_f(r['ape_rmse_m'])} m "
              f"(≤ {tgt:.2f}; median {_f(r['ape_median_m'])}, rot {_f(r['ape_rot_rmse_deg'], 2)}°,"
              f" {_f(r['share_over_0.5m'], 3)} over 0.5 m), recoveries {r['recoveries']}, "
              f"converged after {_f(r['converged_after_m'], 1)} m, localized {r['localized']}, "
              f"{_f(r.get('wall_s'), 1)} s")
        if r.get("revisited_share") is not None:
            print(f"{'':13s} {'':15s} {'':5s} revisited places ({r['revisited_share']:.0%} of "
                  f"the keyframes): APE {_f(r['revisited_ape_rmse_m'])} m (median "
                  f"{_f(r['revisited_ape_median_m'])})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", nargs="*", default=list(LOGS), choices=list(LOGS))
    ap.add_argument("--methods", nargs="*", default=["mcl", "grid", "ekf"])
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--second-visit", action="store_true")
    ap.add_argument("--kidnap", default=None, choices=list(LOGS))
    ap.add_argument("--no-wrong-map", action="store_true")
    ap.add_argument("--amcl", action="store_true", help="AMCL beside (bench extra)")
    ap.add_argument("--profile", choices=("fitted", "default"), default="fitted")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="loctool-real-"))
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for name in a.logs:
        rows += run_log(name, work, a.methods, a.profile)
        report(rows[-len(a.methods):])
        if a.second_visit:
            rows += second_visit(name, work, a.profile)
            report(rows[-2:])
    if a.amcl:
        for name in a.logs:
            rows.append(amcl_tracking(name, work, a.profile))
            report(rows[-1:])
    if a.kidnap:
        rows.append(kidnap(a.kidnap, work, a.profile))
        report(rows[-1:])
    if not a.no_wrong_map:
        rows += wrong_map(work, a.profile)
        report(rows[-3:])
    own = [r for r in rows if r["case"] == "own map" and "error" not in r]
    for method in a.methods:
        mine = [r for r in own if r["method"] == method]
        conv = sum(1 for r in mine if r["converged_after_m"] is not None
                   and r["converged_after_m"] <= SCORE_AFTER_M)
        met = sum(1 for r in mine if r["ape_rmse_m"] is not None
                  and r["ape_rmse_m"] <= TARGET_APE[method] and r["recoveries"] == 0)
        print(f"{method}: {met}/{len(mine)} logs meet APE ≤ {TARGET_APE[method]:.2f} m with 0 "
              f"recoveries; converged within 10 m on {conv}/{len(mine)}; localized true on "
              f"{sum(1 for r in mine if r['localized'])}/{len(mine)}")
    print(f"total {time.perf_counter() - t0:.0f} s; work folder {work}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
