"""Trajectory evaluation: time association, alignment, APE and RPE, computed as evo
computes them (association of the shorter trajectory's stamps into the longer's, Umeyama
on positions, statistics rmse/mean/median/std/min/max/sse), so the figures can be
compared with evo's number for number.

Poses are 4 × 4 arrays (N, 4, 4); stamps are float seconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from .errors import DataError
from .geometry import se3_inv
from .metrics import consistency, nees, umeyama
from .results import Figure, StageResult, Table
from .schema import param, require

F64 = NDArray[np.float64]
AlignMode = Literal["none", "se2", "se3", "sim3", "origin"]


@dataclass(frozen=True)
class EvaluateConfig:
    """`loctool evaluate`."""

    max_diff: float = param(0.01, "stamps further apart than this are not associated",
                            unit="s", min=0.0)
    offset: float = param(0.0, "added to the estimate's stamps before associating", unit="s")
    align: AlignMode = param("none", "none, se2 (Umeyama on x, y: a yaw and a planar "
                             "shift), se3 / sim3 (Umeyama on positions, sim3 with scale), or "
                             "origin (the first poses made equal)")
    align_n: int = param(-1, "align on the first n poses only (-1: all)", min=-1)
    rpe_delta: float = param(1, "RPE between poses this far apart (frames or metres)",
                             min=0.0, min_exclusive=True)
    rpe_delta_unit: Literal["frames", "m"] = param(
        "frames", "frames, or metres of the estimate's path (evo's pairs)")
    rpe_all_pairs: bool = param(False, "RPE from every pose, not every delta-th")
    relations_order: Literal["expected_first", "expected_last"] = param(
        "expected_first", "relations metric error: expected⁻¹·(p₁⁻¹·p₂), or "
        "(p₁⁻¹·p₂)·expected⁻¹ as Cartographer's current source composes it")

    def __post_init__(self) -> None:
        require(self.rpe_delta_unit == "m" or float(self.rpe_delta).is_integer(),
                f"rpe_delta {self.rpe_delta:g} frames: a whole number of frames, at least 1 "
                "(or rpe_delta_unit: m)")


def associate_nearest(short: F64, long: F64, max_diff: float
                      ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For each stamp of ``short`` the nearest of ``long`` within ``max_diff`` (a stamp of
    ``long`` may serve several): evo's `matching_time_indices`, vectorised."""
    s, L = np.asarray(short, float), np.asarray(long, float)
    if s.size == 0 or L.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    inside = (s >= L[0] - max_diff) & (s <= L[-1] + max_diff)
    j = np.minimum(np.searchsorted(L, s, side="right"), L.size - 1)
    ub = L[j] - s
    lb = np.where(j > 0, s - L[np.maximum(j - 1, 0)], np.inf)
    pick_ub = (ub <= max_diff) & (ub < lb)
    pick_lb = ~pick_ub & (lb <= max_diff) & (lb <= ub)
    ok = inside & (pick_ub | pick_lb)
    best = np.where(pick_ub, j, j - 1)
    return np.nonzero(ok)[0].astype(np.int64), best[ok].astype(np.int64)


def association_hint(est: F64, ref: F64, max_diff: float) -> str:
    """Why few stamps matched: ranges that do not overlap, a clock offset, or units."""
    if est.size == 0 or ref.size == 0:
        return "one of the trajectories is empty"
    e0, e1, r0, r1 = est[0], est[-1], ref[0], ref[-1]
    de = np.median(np.diff(est)) if est.size > 1 else 0.0
    dr = np.median(np.diff(ref)) if ref.size > 1 else 0.0
    scale = max(de, 1e-12) / max(dr, 1e-12)          # the spacing of the stamps
    for name, f in (("ms", 1e3), ("µs", 1e6), ("ns", 1e9)):
        if 0.5 * f < scale < 2 * f:
            return f"the estimate's stamps look {f:g} times the reference's: stamps in {name}?"
        if 0.5 * f < 1 / scale < 2 * f:
            return f"the reference's stamps look {f:g} times the estimate's: stamps in {name}?"
    if e1 < r0 or r1 < e0:
        return (f"the time ranges do not overlap (estimate {e0:.3f}..{e1:.3f} s, reference "
                f"{r0:.3f}..{r1:.3f} s): a clock offset of about {r0 - e0:.3f} s? "
                "(--offset)")
    return (f"the stamps are {de:.4f} s and {dr:.4f} s apart, max difference {max_diff} s: "
            "raise --max-diff, or look for an offset between the clocks (--offset)")


@dataclass
class Pair:
    """Associated poses: est[k] and ref[k] at stamps[k] (the reference's)."""

    stamps: F64
    est: F64
    ref: F64
    est_index: NDArray[np.int64] | None = None   # which estimate pose each pair holds


def associate(est_stamps: F64, est: F64, ref_stamps: F64, ref: F64, max_diff: float = 0.01,
              offset: float = 0.0, min_share: float = 0.5) -> Pair:
    """evo's association (offset added to the estimate's stamps). Raises DataError naming
    the likely cause when nothing matches; warns through the returned pair's size."""
    e_st = np.asarray(est_stamps, float) + offset
    r_st = np.asarray(ref_stamps, float)
    if len(e_st) <= len(r_st):          # evo: the shorter one's stamps, ties the estimate's
        i_e, i_r = associate_nearest(e_st, r_st, max_diff)
    else:
        i_r, i_e = associate_nearest(r_st, e_st, max_diff)
    if i_e.size < 3:
        raise DataError(f"only {i_e.size} stamps matched within {max_diff} s: "
                        + association_hint(e_st, r_st, max_diff))
    return Pair(r_st[i_r], est[i_e], ref[i_r], i_e)


def align(est: F64, ref: F64, mode: AlignMode, n: int = -1) -> tuple[F64, float]:
    """The estimate aligned onto the reference (evo's `align` / `align_origin`): Umeyama
    on positions (the first n poses when n > 0), Sim(3) with scale; or the first pose's
    frame. Returns the aligned poses and the scale."""
    if mode == "none":
        return est.copy(), 1.0
    if mode == "origin":
        T = ref[0] @ se3_inv(est[0])
        return T @ est, 1.0
    k = len(est) if n <= 0 else min(n, len(est))
    out = est.copy()
    if mode == "se2":                    # planar robots: yaw and x, y only
        a = umeyama(est[:k, :2, 3], ref[:k, :2, 3])
        R = np.eye(3)
        R[:2, :2] = a.rotation
        out[:, :3, :3] = R @ est[:, :3, :3]
        out[:, :2, 3] = a.apply(est[:, :2, 3])
        return out, 1.0
    a = umeyama(est[:k, :3, 3], ref[:k, :3, 3], with_scale=(mode == "sim3"))
    out[:, :3, :3] = a.rotation @ est[:, :3, :3]
    out[:, :3, 3] = a.apply(est[:, :3, 3])
    return out, float(a.scale)


def statistics(e: F64) -> dict[str, float]:
    """evo's statistics of an error vector."""
    e = np.asarray(e, float)
    return {"rmse": float(np.sqrt(np.mean(e ** 2))), "mean": float(np.mean(e)),
            "median": float(np.median(e)), "std": float(np.std(e)), "min": float(np.min(e)),
            "max": float(np.max(e)), "sse": float(np.sum(e ** 2))}


def rotation_angle(R: F64) -> F64:
    """The angle (rad) of each rotation matrix, through scipy's rotation vector (as evo:
    the nearest rotation of a matrix that files have rounded)."""
    return np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=-1)


def ape(est: F64, ref: F64) -> tuple[F64, F64]:
    """Per pose: translation error (m) and rotation error (rad) of ref⁻¹ · est."""
    E = se3_inv(ref) @ est
    return np.linalg.norm(E[:, :3, 3], axis=1), rotation_angle(E[:, :3, :3])


def rpe_pairs(n: int, delta: int, all_pairs: bool = False) -> tuple[NDArray, NDArray]:
    """evo's frame pairs: (i, i + delta) for every i, or consecutive ids 0, Δ, 2Δ, …"""
    if all_pairs:
        i = np.arange(0, n - delta)
        return i, i + delta
    ids = np.arange(0, n, delta)
    return ids[:-1], ids[1:]


def rpe_pairs_by_path(est: F64, delta: float, all_pairs: bool = False,
                      rel_tol: float = 0.1) -> tuple[NDArray, NDArray]:
    """evo's pairs by path distance on the estimate: consecutive poses each at least delta
    metres of path after the previous; or (all pairs) from every pose the one whose path
    distance is nearest delta, within rel_tol · delta."""
    step = np.r_[0.0, np.linalg.norm(np.diff(est[:, :3, 3], axis=0), axis=1)]
    if all_pairs:
        d = np.cumsum(step)
        i_out: list[int] = []
        j_out: list[int] = []
        for i in range(len(d) - 1):
            rest = d[i + 1:] - d[i]
            k = int(np.argmin(np.abs(rest - delta)))
            if abs(rest[k] - delta) <= rel_tol * delta:
                i_out.append(i)
                j_out.append(k + i + 1)
        return np.array(i_out, np.int64), np.array(j_out, np.int64)
    ids, run = [0], 0.0
    for k in range(1, len(step)):          # a running sum reset at each pick, as evo's
        run += step[k]
        if run >= delta:
            ids.append(k)
            run = 0.0
    ids_a = np.array(ids, np.int64)
    return ids_a[:-1], ids_a[1:]


def rpe(est: F64, ref: F64, delta: float = 1, all_pairs: bool = False, unit: str = "frames"
        ) -> tuple[F64, F64, NDArray]:
    """Per pair: translation (m) and rotation (rad) of (ref_i⁻¹ ref_j)⁻¹ (est_i⁻¹ est_j)."""
    if unit == "m":
        i, j = rpe_pairs_by_path(est, float(delta), all_pairs)
    else:
        if delta < 1 or int(delta) != delta:
            raise DataError(f"RPE delta {delta} frames: a whole number of frames, at least 1")
        i, j = rpe_pairs(len(est), int(delta), all_pairs)
    if i.size == 0:
        raise DataError(f"no RPE pair is {delta} {unit} apart among the {len(est)} "
                        "associated poses; choose a smaller --delta")
    inv = se3_inv
    E = inv(inv(ref[i]) @ ref[j]) @ (inv(est[i]) @ est[j])
    return np.linalg.norm(E[:, :3, 3], axis=1), rotation_angle(E[:, :3, :3]), i


def interpolate_se3(stamps: F64, poses: F64, t: F64) -> F64:
    """Poses at times t: positions linear, rotations slerped; clamped to the first and last
    pose outside the trajectory (as Cartographer's relations lookup)."""
    st = np.asarray(stamps, float)
    tc = np.clip(np.asarray(t, float), st[0], st[-1])
    out = np.tile(np.eye(4), (len(tc), 1, 1))
    for k in range(3):
        out[:, k, 3] = np.interp(tc, st, poses[:, k, 3])
    out[:, :3, :3] = Slerp(st, Rotation.from_matrix(poses[:, :3, :3]))(tc).as_matrix()
    return out


def relations_metric(stamps: F64, poses: F64, relations: F64,
                     order: str = "expected_first") -> dict[str, Any]:
    """Kümmerle et al.'s relations metric: for each relation (t1, t2, expected) the error
    expected⁻¹ · (pose₁⁻¹ · pose₂) (order "expected_last": (pose₁⁻¹ · pose₂) · expected⁻¹,
    the composition in Cartographer's current source; the angle is the same); mean ± std
    (n − 1, as Cartographer prints them) of its translation norm and angle."""
    if len(relations) < 2:
        raise DataError("the relations metric needs at least two relations")
    p1 = interpolate_se3(stamps, poses, relations[:, 0])
    p2 = interpolate_se3(stamps, poses, relations[:, 1])
    E = np.tile(np.eye(4), (len(relations), 1, 1))
    E[:, :3, 3] = relations[:, 2:5]
    E[:, :3, :3] = Rotation.from_euler("ZYX", relations[:, [7, 6, 5]]).as_matrix()
    rel = se3_inv(p1) @ p2
    err = se3_inv(E) @ rel if order == "expected_first" else rel @ se3_inv(E)
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    r = np.degrees(rotation_angle(err[:, :3, :3]))
    outside = int(np.sum((relations[:, :2] < stamps[0]) | (relations[:, :2] > stamps[-1])))

    def ms(v: F64) -> dict[str, float]:
        return {"mean": float(np.mean(v)), "std": float(np.std(v, ddof=1))}
    return {"relations": int(len(relations)), "stamps_outside_trajectory": outside,
            "order": order, "translation_m": ms(t), "translation_squared_m2": ms(t ** 2),
            "rotation_deg": ms(r), "rotation_squared_deg2": ms(r ** 2)}


KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


def kitti_drift(est: F64, ref: F64, lengths: Sequence[float] = KITTI_LENGTHS, step: int = 10
                ) -> dict[str, Any] | None:
    """The KITTI odometry benchmark's drift (its devkit's evaluation): from every step-th
    frame, over each segment length of the reference's path, the error of the relative
    pose ((ref_i⁻¹ ref_j)⁻¹ (est_i⁻¹ est_j)) divided by the length; means of translation
    (%) and rotation (deg/m) over all segments. None when the path is shorter than the
    shortest length."""
    d = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))]
    t_err: list[F64] = []
    r_err: list[F64] = []
    per: dict[str, Any] = {}
    for L in lengths:
        i = np.arange(0, len(ref), step)
        j = np.searchsorted(d, d[i] + L, side="right")   # first frame beyond L (devkit)
        ok = j < len(ref)
        i, j = i[ok], j[ok]
        if i.size == 0:
            continue
        E = se3_inv(se3_inv(ref[i]) @ ref[j]) @ (se3_inv(est[i]) @ est[j])
        c = np.clip(0.5 * (np.trace(E[:, :3, :3], axis1=1, axis2=2) - 1.0), -1.0, 1.0)
        te = np.linalg.norm(E[:, :3, 3], axis=1) / L
        re = np.arccos(c) / L
        t_err.append(te)
        r_err.append(re)
        per[f"{L:g}"] = {"translation_pct": float(100 * te.mean()),
                         "rotation_deg_per_m": float(np.degrees(re.mean())),
                         "segments": int(i.size)}
    if not t_err:
        return None
    te, re = np.concatenate(t_err), np.concatenate(r_err)
    return {"translation_pct": float(100 * te.mean()),
            "rotation_deg_per_m": float(np.degrees(re.mean())), "segments": int(te.size),
            "per_length": per}


def _matrix_yaw(T: F64) -> F64:
    """The heading of (N, 4, 4) poses from their rotation's first column."""
    return np.arctan2(T[:, 1, 0], T[:, 0, 0])


def planar_nees(est: F64, ref: F64, cov: F64, level: float = 0.95) -> dict[str, Any]:
    """NEES of planar estimates against their (x, y, θ) covariances: eᵀ P⁻¹ e with e the
    estimate minus the reference (θ wrapped), mean and share inside the χ²₃ interval."""
    e = np.column_stack([est[:, 0, 3] - ref[:, 0, 3], est[:, 1, 3] - ref[:, 1, 3],
                         np.angle(np.exp(1j * (_matrix_yaw(est) - _matrix_yaw(ref))))])
    # a singular covariance (a start known exactly) has no NEES: such poses are left out
    scale = np.maximum(np.abs(cov).max(axis=(1, 2)), 1e-300)
    ok = np.linalg.eigvalsh(cov).min(axis=1) > 1e-12 * scale
    if not ok.any():
        return {"poses": 0, "singular_covariances": int(ok.size)}
    out = consistency(nees(e[ok], cov[ok])[None], 3, level)
    return {**out, "poses": int(ok.sum()), "singular_covariances": int((~ok).sum())}


# ----------------------------------------------------------------------------------------
# the `loctool evaluate` stage as one call

@dataclass(frozen=True)
class PoseTrack:
    """A trajectory to evaluate: stamps (s) and poses (N, 4, 4), the ``path`` it was read
    from and ``origin``, how (a file format, or a log's topic or tf edge)."""

    path: str
    name: str
    stamps: F64
    poses: F64
    origin: str

    def describe(self) -> dict[str, Any]:
        """What metrics.json says of it: path, format and pose count."""
        return {"path": self.path, "format": self.origin, "poses": len(self.poses)}


def evaluate(est: PoseTrack, ref: PoseTrack | None, cfg: EvaluateConfig,
             relations: F64 | None = None, covariances: F64 | None = None) -> StageResult:
    """`loctool evaluate`: the relations metric of ``est`` (with ``relations``, rows t1 t2
    x y z roll pitch yaw) and/or, against ``ref``, evo's association, alignment, APE and
    RPE, the KITTI drift and (with (N, 3, 3) ``covariances`` of est's poses) the NEES;
    errors.csv per associated pose and the evaluation figure."""
    metrics: dict[str, Any] = {}
    warnings: list[str] = []
    line = ""
    if relations is not None:
        rel = relations_metric(est.stamps, est.poses, relations, cfg.relations_order)
        metrics["relations"] = rel
        line = (f"relations: {rel['translation_m']['mean']:.5f} +/- "
                f"{rel['translation_m']['std']:.5f} m, {rel['rotation_deg']['mean']:.5f} "
                f"+/- {rel['rotation_deg']['std']:.5f} deg ({rel['relations']})")
        if rel["stamps_outside_trajectory"]:
            warnings.append(f"{rel['stamps_outside_trajectory']} relation stamps lie outside "
                            f"{est.path}'s time range (the nearest end pose is used)")
    metrics["estimate"] = est.describe()
    if ref is None:
        return StageResult(metrics, line, warnings=warnings)
    res = _against_reference(est, ref, cfg, covariances)
    res.metrics = {**metrics, **res.metrics}
    res.summary = f"{line}; {res.summary}" if line else res.summary
    res.warnings[:0] = warnings
    return res


def _against_reference(est: PoseTrack, ref: PoseTrack, cfg: EvaluateConfig,
                       covariances: F64 | None) -> StageResult:
    """APE, RPE, drift and NEES of ``est`` against ``ref`` (see :func:`evaluate`)."""
    pair = associate(est.stamps, est.poses, ref.stamps, ref.poses, cfg.max_diff, cfg.offset)
    warnings = []
    n_short = min(len(est.poses), len(ref.poses))
    if len(pair.est) < 0.5 * n_short:
        warnings.append(f"only {len(pair.est)} of {n_short} poses associated within "
                        f"{cfg.max_diff} s")
    aligned, scale = align(pair.est, pair.ref, cfg.align, cfg.align_n)
    t_err, r_err = ape(aligned, pair.ref)
    rt, rr, ri = rpe(aligned, pair.ref, cfg.rpe_delta, cfg.rpe_all_pairs, cfg.rpe_delta_unit)
    m: dict[str, Any] = {
        "reference": ref.describe(), "associated": int(len(pair.est)), "align": cfg.align,
        "scale": scale, "ape_translation_m": statistics(t_err),
        "ape_rotation_deg": statistics(np.degrees(r_err)),
        "rpe_delta": cfg.rpe_delta, "rpe_delta_unit": cfg.rpe_delta_unit,
        "rpe_translation_m": statistics(rt), "rpe_rotation_deg": statistics(np.degrees(rr))}
    m["ate_rmse_m"] = m["ape_translation_m"]["rmse"]
    if covariances is not None and pair.est_index is not None:
        m["consistency"] = planar_nees(aligned, pair.ref, covariances[pair.est_index])
    drift = kitti_drift(aligned, pair.ref)
    if drift is not None:
        m["kitti_drift"] = drift
    figure = Figure("evaluation", {
        "est_xyz": aligned[:, :3, 3], "ref_xyz": pair.ref[:, :3, 3], "t": pair.stamps,
        "err": t_err, "title": f"{est.name} vs {ref.name}"})
    summary = (f"{len(pair.est)} poses associated; APE RMSE {m['ate_rmse_m']:.6g} m, RPE RMSE "
               f"{m['rpe_translation_m']['rmse']:.6g} m / {cfg.rpe_delta:g} "
               f"{cfg.rpe_delta_unit}")
    return StageResult(m, summary, tables={"errors.csv": _errors_table(pair, t_err, r_err,
                                                                       rt, rr, ri)},
                       figures={"evaluate.png": figure}, warnings=warnings)


def _errors_table(pair: Pair, t_err: F64, r_err: F64, rt: F64, rr: F64, ri: NDArray
                  ) -> Table:
    """errors.csv: each associated pose's stamp (s), APE, and the RPE of the pair it starts
    (nan where it starts none)."""
    rpe_t = np.full(len(t_err), np.nan)
    rpe_r = np.full(len(t_err), np.nan)
    rpe_t[ri], rpe_r[ri] = rt, np.degrees(rr)
    columns = {"stamp_s": pair.stamps, "ape_translation_m": t_err,
               "ape_rotation_deg": np.degrees(r_err), "rpe_translation_m": rpe_t,
               "rpe_rotation_deg": rpe_r}
    return Table(columns, {name: "%.9f" if name == "stamp_s" else "%.9g" for name in columns})
