"""Metric definitions shared by every stage (the evaluation issue extends this module).

- ``ate_rmse_m``: RMSE of the position error after time association, no alignment.
- ``ate_aligned_rmse_m``: the same after an SE(2)/SE(3) Umeyama alignment.
- NEES/NIS consistency as Bar-Shalom judges it: the mean over N independent runs of the
  normalised error at each time, inside [chi2_{nN}(0.025)/N, chi2_{nN}(0.975)/N].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from .geometry import wrap_angle

F64 = NDArray[np.float64]


def associate(est_ns: NDArray[np.int64], ref_ns: NDArray[np.int64], max_diff_ns: int,
              offset_ns: int = 0) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Index pairs (i_est, i_ref) of nearest stamps within ``max_diff_ns`` (searchsorted).

    Each reference stamp is used at most once (the nearest estimate wins).
    """
    est = np.asarray(est_ns, np.int64) + offset_ns
    ref = np.asarray(ref_ns, np.int64)
    if est.size == 0 or ref.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    j = np.searchsorted(ref, est)
    lo = np.clip(j - 1, 0, ref.size - 1)
    hi = np.clip(j, 0, ref.size - 1)
    pick = np.where(np.abs(ref[lo] - est) <= np.abs(ref[hi] - est), lo, hi)
    d = np.abs(ref[pick] - est)
    ok = d <= max_diff_ns
    i_est = np.nonzero(ok)[0]
    i_ref = pick[ok]
    # one estimate per reference stamp: keep the closest
    order = np.lexsort((d[ok], i_ref))
    first = np.ones(order.size, bool)
    first[1:] = i_ref[order][1:] != i_ref[order][:-1]
    keep = np.sort(order[first])
    return i_est[keep], i_ref[keep]


@dataclass(frozen=True)
class Alignment:
    """x_ref ≈ s R x_est + t."""

    rotation: F64
    translation: F64
    scale: float = 1.0

    def apply(self, points: F64) -> F64:
        """Points (N, d) mapped into the reference frame."""
        return self.scale * points @ self.rotation.T + self.translation


def umeyama(est: F64, ref: F64, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (Umeyama 1991) taking ``est`` (N, d) onto ``ref`` (N, d).

    Eq. numbers are Umeyama's: means (34, 35), covariance (38), SVD, R (40), s (42), t (41).
    """
    est = np.asarray(est, float)
    ref = np.asarray(ref, float)
    n, d = est.shape
    mu_e, mu_r = est.mean(axis=0), ref.mean(axis=0)                 # (34), (35)
    de, dr = est - mu_e, ref - mu_r
    var_e = (de ** 2).sum() / n                                     # (36)
    cov = dr.T @ de / n                                             # (38)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:                    # (39)
        S[-1, -1] = -1
    R = U @ S @ Vt                                                  # (40)
    s = float(np.trace(np.diag(D) @ S) / var_e) if with_scale else 1.0   # (42)
    t = mu_r - s * R @ mu_e                                         # (41)
    return Alignment(R, t, s)


def rmse(err: F64) -> float:
    """Root mean square of the norms of (N, d) errors."""
    e = np.asarray(err, float)
    return float(np.sqrt(np.mean(np.sum(e * e, axis=-1)))) if e.size else float("nan")


def nees(err: F64, cov: F64) -> F64:
    """eᵀ P⁻¹ e for (N, n) errors and (N, n, n) covariances (solve, never inv)."""
    e = np.asarray(err, float)
    return np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0])


def chi2_interval(dim: int, runs: int = 1, level: float = 0.95) -> tuple[float, float]:
    """Two-sided interval of the run-averaged NEES: [chi2_{nN}(a/2)/N, chi2_{nN}(1-a/2)/N]."""
    a = 1.0 - level
    return (float(chi2.ppf(a / 2, dim * runs) / runs), float(chi2.ppf(1 - a / 2, dim * runs)
                                                               / runs))


def consistency(nees_runs: F64, dim: int, level: float = 0.95) -> dict[str, float]:
    """Bar-Shalom's test on (N_runs, T) NEES values: share of times inside the interval."""
    v = np.atleast_2d(np.asarray(nees_runs, float))
    runs = v.shape[0]
    lo, hi = chi2_interval(dim, runs, level)
    avg = v.mean(axis=0)
    inside = (avg >= lo) & (avg <= hi)
    return {"nees_mean": float(avg.mean()), "nees_share_inside": float(inside.mean()),
            "nees_bound_low": lo, "nees_bound_high": hi, "runs": runs}


def planar_errors(est_ns: NDArray[np.int64], est_poses: F64, ref_ns: NDArray[np.int64],
                  ref_xy: F64, ref_yaw: F64, max_diff_ns: int = 50_000_000
                  ) -> tuple[NDArray[np.int64], F64]:
    """(estimate indices, (M, 3) errors x, y, θ wrapped) after time association."""
    i_e, i_r = associate(est_ns, ref_ns, max_diff_ns)
    d = est_poses[i_e] - np.column_stack([ref_xy[i_r], ref_yaw[i_r]])
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    return i_e, d


def localization_metrics(err: F64, cov: F64) -> dict[str, Any]:
    """ate_rmse_m (no alignment), and the NEES of (x, y, θ) with the share inside its 95%
    χ²(3) interval, over the poses whose covariance is known (none when the method keeps no
    covariances: ``cov`` then has no rows)."""
    out: dict[str, Any] = {"ate_rmse_m": rmse(err[:, :2]), "matched_poses": int(err.shape[0])}
    if len(cov) != len(err):
        return out
    ok = np.isfinite(cov).all(axis=(1, 2))
    if ok.any():
        v = nees(err[ok], cov[ok])
        lo, hi = chi2_interval(3, 1)
        out.update(nees_mean=float(v.mean()),
                   nees_share_inside_95=float(((v >= lo) & (v <= hi)).mean()))
    return out


def nis_share_inside(nis: F64, dof: NDArray[np.int64], level: float = 0.95) -> float | None:
    """Share of updates whose NIS lies inside the two-sided interval of its χ²(dof)."""
    upd = dof > 0
    if not upd.any():
        return None
    a = (1 - level) / 2
    lo, hi = chi2.ppf(a, dof[upd]), chi2.ppf(1 - a, dof[upd])
    return float(((nis[upd] >= lo) & (nis[upd] <= hi)).mean())


def pose_errors(poses: F64, truth: F64) -> F64:
    """(S, 3) estimate − truth: x, y and the wrapped heading."""
    return np.column_stack([poses[:, :2] - truth[:, :2], wrap_angle(poses[:, 2] - truth[:, 2])])


def filter_metrics(method: str, res: Any, stamps: NDArray[np.int64], dist: F64,
                   err: F64 | None, unit: str) -> dict[str, Any]:
    """metrics.json of a grid or MCL run (a FilterResult): convergence in time and
    distance, recoveries, work per update, rates; with errors against the truth, the first
    scan from which the estimate stays within 20 cm and 5°, and the ATE after convergence."""
    t = (stamps - stamps[0]) * 1e-9
    conv = np.nonzero(res.converged)[0]
    k0 = int(conv[0]) if conv.size else None
    upd = res.updated
    m: dict[str, Any] = {
        "method": method, "scans": int(stamps.size), "updates": int(upd.sum()),
        "converged_at_s": float(t[k0]) if k0 is not None else None,
        "converged_after_m": float(dist[k0]) if k0 is not None else None,
        "converged_share": float(res.converged.mean()),
        "recoveries": len(res.recoveries),
        "recovery_stamps_ns": [int(stamps[k]) for k in res.recoveries],
        f"{unit}_per_update_mean": float(res.count[upd].mean()) if upd.any() else 0.0,
        f"{unit}_per_update_max": int(res.count[upd].max()) if upd.any() else 0,
        "steps_per_second": float(stamps.size / res.work_s) if res.work_s > 0 else None,
        "updates_per_second": float(upd.sum() / res.work_s) if res.work_s > 0 else None,
        "converged_at_end": bool(res.converged[-1]) if stamps.size else False,
    }
    if err is not None:
        ok = (np.hypot(err[:, 0], err[:, 1]) < 0.2) & (np.abs(err[:, 2]) < np.radians(5))
        # within 20 cm and 5° of the truth from this scan on, at least for the next 10 s
        k1 = next((k for k in np.nonzero(ok)[0]
                   if ok[k:np.searchsorted(t, t[k] + 10.0)].mean() > 0.95), None)
        m["within_20cm_5deg_at_s"] = float(t[k1]) if k1 is not None else None
        m["within_20cm_5deg_after_m"] = float(dist[k1]) if k1 is not None else None
        if k0 is not None:
            m.update(localization_metrics(err[k0:], res.covariances[k0:]))
        far = np.hypot(err[:, 0], err[:, 1]) > 0.5
        m["error_share_over_0.5m"] = float(far.mean())
        # the filter says converged while it is more than 0.5 m off: the worst failure
        m["false_convergence_share"] = float((far & res.converged).mean())
    return m


#: global localization's bar: within this far of the truth ...
GLOBAL_OK_M, GLOBAL_OK_RAD = 0.2, float(np.radians(5.0))
#: ... within this much travel from an unknown start, and staying there for this share
GLOBAL_WITHIN_M, GLOBAL_STAY_SHARE = 10.0, 0.95
#: a kidnapping is recovered when the estimate is back within the bar this soon
KIDNAP_WITHIN_S = 15.0
#: false convergence: converged while further off than this
FALSE_CONVERGENCE_M = 0.5


def global_run_scores(t_s: F64, dist_m: F64, err: F64, converged: NDArray[np.bool_],
                      recoveries: list[int], kidnap_s: float | None = None
                      ) -> dict[str, Any]:
    """How one run from an unknown start did (the world-family benchmark's figures), from
    the per-scan times (s), distances travelled (m), errors x, y, θ against the truth, the
    converged flags, the scans where a recovery started and the time of a kidnapping.

    - ``success``: the estimate is within 20 cm and 5° by 10 m of travel and, from the first
      such scan to the end (or to the kidnapping), at ≥ 95% of the scans;
      ``success_after_m`` the distance travelled at that scan.
    - ``false_convergence_steps`` / ``steps``: scans flagged converged while more than
      0.5 m off, leaving out the 15 s after a kidnapping (the filter cannot know yet).
    - ``spurious_recoveries``: recoveries before the kidnapping, or in a run without one.
    - ``kidnap_recovered_s``: seconds from the kidnapping to the first scan from which the
      estimate stays within the bar at ≥ 95% of the scans to the end; ``kidnap_recovered``
      whether that is within 15 s.
    """
    ok = (np.hypot(err[:, 0], err[:, 1]) < GLOBAL_OK_M) & (np.abs(err[:, 2]) < GLOBAL_OK_RAD)
    far = np.hypot(err[:, 0], err[:, 1]) > FALSE_CONVERGENCE_M
    end = len(t_s) if kidnap_s is None else int(np.searchsorted(t_s, kidnap_s))
    first = _first_staying(ok[:end])
    success = first is not None and dist_m[first] - dist_m[0] <= GLOBAL_WITHIN_M
    blind = np.zeros(len(t_s), bool)
    if kidnap_s is not None:
        blind = (t_s >= kidnap_s) & (t_s < kidnap_s + KIDNAP_WITHIN_S)
    out: dict[str, Any] = {
        "success": bool(success),
        "success_after_m": float(dist_m[first] - dist_m[0]) if first is not None else None,
        "steps": int((~blind).sum()),
        "false_convergence_steps": int((far & converged & ~blind).sum()),
        "spurious_recoveries": int(sum(1 for k in recoveries if k < end)),
    }
    if kidnap_s is not None:
        back = _first_staying(ok[end:])
        rec_s = float(t_s[end + back] - kidnap_s) if back is not None else None
        out.update(kidnap_recovered_s=rec_s,
                   kidnap_recovered=rec_s is not None and rec_s <= KIDNAP_WITHIN_S)
    return out


def _first_staying(ok: NDArray[np.bool_]) -> int | None:
    """The first index from which ≥ GLOBAL_STAY_SHARE of the flags to the end are set."""
    if not ok.size:
        return None
    # share of set flags from each index to the end
    tail = np.cumsum(ok[::-1])[::-1] / np.arange(ok.size, 0, -1)
    good = np.nonzero(ok & (tail >= GLOBAL_STAY_SHARE))[0]
    return int(good[0]) if good.size else None
