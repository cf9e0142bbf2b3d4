"""Sparse SE(2) and SE(3) pose-graph optimisation, errors defined as GTSAM defines them.

A between edge (i, j, Z, Ω) has the residual r = Logmap(Z⁻¹ · (X_i⁻¹ · X_j)) on Pose2 /
Pose3 (tangent order x, y, θ for Pose2 and ω, v — rotation first — for Pose3, as GTSAM's)
and the error ½ rᵀ Ω r; the graph's error is the sum, what GTSAM's
``NonlinearFactorGraph.error`` returns. Levenberg–Marquardt over the right-perturbation
X ← X · Exp(δ) with the Jacobians of the Logmap to first order (J_r⁻¹(r) ≈ I + ½ ad(r)),
normal equations assembled with scipy.sparse and factorised by SuperLU with a fill-reducing
ordering; the first pose is held fixed (its variables are left out). Robust kernels (Huber,
Cauchy) reweight each edge's information by its Mahalanobis distance.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu, spsolve
from scipy.spatial.transform import Rotation

from .errors import DataError
from .progress import Progress, no_progress
from .schema import param

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class OptimizeConfig:
    """`loctool optimize` and the back end of `build-map`."""

    max_iterations: int = param(100, "Levenberg–Marquardt iterations at most", min=1)
    lambda_initial: float = param(1e-5, "initial damping (GTSAM's default)", min=0.0)
    lambda_factor: float = param(10.0, "damping multiplier on a rejected step", min=1.0,
                                 min_exclusive=True)    # 1 would never raise it
    relative_tolerance: float = param(1e-5, "stop when the error falls by less than this "
                                      "share", min=0.0)
    absolute_tolerance: float = param(1e-5, "... or by less than this", min=0.0)
    robust: Literal["none", "huber", "cauchy"] = param("none", "robust kernel on every edge")
    robust_width: float = param(3.0, "the kernel's width in Mahalanobis units", min=0.0,
                                min_exclusive=True)
    initialization: Literal["file", "rotations"] = param(
        "rotations", "2D graphs: solve the rotations first (chordal relaxation) and the "
        "translations for them, then optimise (escapes the local minimum GTSAM stops in on "
        "MIT); or start from the file's poses")


class PoseGraph:
    """Poses and between edges, 2D or 3D. 2D: ``poses`` (N, 3) x, y, θ and measurements
    ``z`` (E, 3). 3D: rotations ``R`` (N, 3, 3), translations ``t`` (N, 3) and measurements
    ``zR`` (E, 3, 3), ``zt`` (E, 3). Edges ``i`` → ``j`` (E,) index the poses; ``info``
    (E, d, d) is each edge's information in GTSAM's tangent order. The fields of the other
    dimension do not exist: reading or setting them raises, so a 2D caller can never be
    handed a 3D graph's missing poses as None."""

    def __init__(self, dim: int, ids: NDArray[np.int64], poses: F64 | None = None,
                 R: F64 | None = None, t: F64 | None = None,
                 i: NDArray[np.int64] | None = None, j: NDArray[np.int64] | None = None,
                 z: F64 | None = None, zR: F64 | None = None, zt: F64 | None = None,
                 info: F64 | None = None) -> None:
        if dim not in (2, 3):
            raise ValueError(f"a pose graph is 2D or 3D, not {dim}D")
        self.dim = dim
        self.ids = np.asarray(ids, np.int64)
        self.i = np.zeros(0, np.int64) if i is None else np.asarray(i, np.int64)
        self.j = np.zeros(0, np.int64) if j is None else np.asarray(j, np.int64)
        d = 3 if dim == 2 else 6
        self.info: F64 = np.zeros((0, d, d)) if info is None else np.asarray(info, float)
        self._fields: dict[str, F64] = {}
        for name, value in (("poses", poses), ("z", z), ("R", R), ("t", t), ("zR", zR),
                            ("zt", zt)):
            if value is not None:
                self._set(name, value)

    def _check(self, name: str) -> None:
        if (name in _FIELDS_2D) != (self.dim == 2):
            have = ", ".join(_FIELDS_2D if self.dim == 2 else _FIELDS_3D)
            raise AttributeError(f"a {self.dim}D pose graph has no `{name}` (it has {have})")

    def _get(self, name: str) -> F64:
        self._check(name)
        if name not in self._fields:
            raise AttributeError(f"the pose graph's `{name}` is not set yet")
        return self._fields[name]

    def _set(self, name: str, value: F64) -> None:
        self._check(name)
        self._fields[name] = np.asarray(value, float)

    @property
    def poses(self) -> F64:
        """2D: the poses (N, 3) x, y, θ."""
        return self._get("poses")

    @poses.setter
    def poses(self, value: F64) -> None:
        self._set("poses", value)

    @property
    def z(self) -> F64:
        """2D: the edges' measured relative poses (E, 3)."""
        return self._get("z")

    @z.setter
    def z(self, value: F64) -> None:
        self._set("z", value)

    @property
    def R(self) -> F64:
        """3D: the poses' rotations (N, 3, 3)."""
        return self._get("R")

    @R.setter
    def R(self, value: F64) -> None:
        self._set("R", value)

    @property
    def t(self) -> F64:
        """3D: the poses' translations (N, 3)."""
        return self._get("t")

    @t.setter
    def t(self, value: F64) -> None:
        self._set("t", value)

    @property
    def zR(self) -> F64:
        """3D: the edges' measured relative rotations (E, 3, 3)."""
        return self._get("zR")

    @zR.setter
    def zR(self, value: F64) -> None:
        self._set("zR", value)

    @property
    def zt(self) -> F64:
        """3D: the edges' measured relative translations (E, 3)."""
        return self._get("zt")

    @zt.setter
    def zt(self, value: F64) -> None:
        self._set("zt", value)

    @property
    def n(self) -> int:
        """The number of poses."""
        return len(self.ids)

    def copy(self) -> PoseGraph:
        """A graph with copies of the poses (the edges are shared: nothing changes them)."""
        c = PoseGraph(self.dim, self.ids.copy(), i=self.i, j=self.j, info=self.info)
        c._fields = {k: (v.copy() if k in ("poses", "R", "t") else v)
                     for k, v in self._fields.items()}
        return c


_FIELDS_2D = ("poses", "z")
_FIELDS_3D = ("R", "t", "zR", "zt")


# -- SE(2) ---------------------------------------------------------------------------------

def _wrap(a: F64) -> F64:
    return (a + np.pi) % (2 * np.pi) - np.pi


def se2_between(a: F64, b: F64) -> F64:
    """a⁻¹ · b for (…, 3) poses."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(b[..., 2] - a[..., 2])], -1)


def se2_compose(a: F64, b: F64) -> F64:
    """a · b for (…, 3) poses."""
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([a[..., 0] + c * b[..., 0] - s * b[..., 1],
                     a[..., 1] + s * b[..., 0] + c * b[..., 1], _wrap(a[..., 2] + b[..., 2])],
                    -1)


def se2_log(p: F64) -> F64:
    """GTSAM's Pose2::Logmap, vectorised, in the half-angle form that stays exact near 0:
    v = [[a, b], [−b, a]] t with a = (θ/2) cot(θ/2), b = θ/2."""
    w = p[..., 2]
    h = 0.5 * w
    small = np.abs(w) < 1e-4
    a = np.where(small, 1.0 - w * w / 12.0, h / np.tan(np.where(small, 1.0, h)))
    x, y = p[..., 0], p[..., 1]
    return np.stack([a * x + h * y, -h * x + a * y, w], -1)


def se2_exp(v: F64) -> F64:
    """GTSAM's Pose2::Expmap, vectorised: t = [[sinc θ, −k], [k, sinc θ]] v with
    k = (1 − cos θ)/θ = sin(θ/2) sinc(θ/2), both computed without cancellation."""
    w = v[..., 2]
    sc = np.sinc(w / np.pi)
    k = np.sin(0.5 * w) * np.sinc(0.5 * w / np.pi)
    x, y = v[..., 0], v[..., 1]
    return np.stack([sc * x - k * y, k * x + sc * y, _wrap(w)], -1)


def _se2_adjoint(p: F64) -> F64:
    """Ad of (…, 3) poses: [[R, (y, −x)ᵀ], [0, 1]]."""
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    A = np.zeros(p.shape[:-1] + (3, 3))
    A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = c, -s, p[..., 1]
    A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = s, c, -p[..., 0]
    A[..., 2, 2] = 1.0
    return A


def _se2_ad(v: F64) -> F64:
    a = np.zeros(v.shape[:-1] + (3, 3))
    a[..., 0, 1], a[..., 0, 2] = -v[..., 2], v[..., 1]
    a[..., 1, 0], a[..., 1, 2] = v[..., 2], -v[..., 0]
    return a


def _residuals_2d(g: PoseGraph, poses: F64) -> F64:
    rel = se2_between(poses[g.i], poses[g.j])
    return se2_log(se2_between(g.z, rel))


def _jacobians_2d(g: PoseGraph, poses: F64, r: F64) -> tuple[F64, F64]:
    rel = se2_between(poses[g.i], poses[g.j])
    Jinv = np.eye(3) + 0.5 * _se2_ad(r)
    Jj = Jinv
    Ji = -Jinv @ _se2_adjoint(se2_between(rel, np.zeros_like(rel)))   # Ad of rel⁻¹
    return Ji, Jj


# -- SE(3) ---------------------------------------------------------------------------------

def _skew(w: F64) -> F64:
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -w[..., 2], w[..., 1]
    S[..., 1, 0], S[..., 1, 2] = w[..., 2], -w[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -w[..., 1], w[..., 0]
    return S


def so3_log(R: F64) -> F64:
    """Rotation vectors of (…, 3, 3) rotations (GTSAM's Rot3::Logmap, incl. near π)."""
    shp = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(shp + (3,))


def so3_exp(w: F64) -> F64:
    """Rotations (…, 3, 3) of rotation vectors (…, 3): GTSAM's Rot3::Expmap."""
    shp = w.shape[:-1]
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(shp + (3, 3))


def se3_log(R: F64, t: F64) -> F64:
    """GTSAM's Pose3::Logmap: (ω, u) with u = t − ½θ W t + (1 − θ/(2 tan(θ/2))) W W t."""
    w = so3_log(R)
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-10
    ths = np.where(small, 1.0, th)
    W = _skew(w / ths[..., None])
    Wt = np.einsum("...ij,...j->...i", W, t)
    WWt = np.einsum("...ij,...j->...i", W, Wt)
    k = np.where(small, 0.0, 1.0 - ths / (2.0 * np.tan(0.5 * ths)))
    u = t - 0.5 * th[..., None] * Wt + k[..., None] * WWt
    u = np.where(small[..., None], t, u)
    return np.concatenate([w, u], -1)


def se3_exp(xi: F64) -> tuple[F64, F64]:
    """GTSAM's Pose3::Expmap: R = Exp(ω), t = V v."""
    w, v = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    th = np.linalg.norm(w, axis=-1)
    small = th < 1e-10
    ths = np.where(small, 1.0, th)
    W = _skew(w)
    a = np.where(small, 0.5, (1 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0, (ths - np.sin(ths)) / ths ** 3)
    V = np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)
    return R, np.einsum("...ij,...j->...i", V, v)


def _se3_adjoint(R: F64, t: F64) -> F64:
    A = np.zeros(R.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = _skew(t) @ R
    return A


def _se3_ad(xi: F64) -> F64:
    a = np.zeros(xi.shape[:-1] + (6, 6))
    W, V = _skew(xi[..., :3]), _skew(xi[..., 3:])
    a[..., :3, :3] = W
    a[..., 3:, 3:] = W
    a[..., 3:, :3] = V
    return a


def _rel_3d(g: PoseGraph, R: F64, t: F64) -> tuple[F64, F64]:
    Ri, Rj, ti, tj = R[g.i], R[g.j], t[g.i], t[g.j]
    RiT = np.swapaxes(Ri, -1, -2)
    return RiT @ Rj, np.einsum("...ij,...j->...i", RiT, tj - ti)


def _residuals_3d(g: PoseGraph, R: F64, t: F64) -> tuple[F64, F64, F64]:
    Rr, tr = _rel_3d(g, R, t)
    zRT = np.swapaxes(g.zR, -1, -2)
    Re = zRT @ Rr
    te = np.einsum("...ij,...j->...i", zRT, tr - g.zt)
    return se3_log(Re, te), Rr, tr


# -- the optimiser -------------------------------------------------------------------------

def graph_error(g: PoseGraph, kernel: str = "none", width: float = 3.0) -> float:
    """0.5 Σ rᵀ Ω r (GTSAM's error; with a robust kernel, the kernel's loss)."""
    r = _residuals_2d(g, g.poses) if g.dim == 2 else _residuals_3d(g, g.R, g.t)[0]
    m = np.einsum("ei,eij,ej->e", r, g.info, r)
    return float(np.sum(_loss(m, kernel, width)))


def _loss(m: F64, kernel: str, k: float) -> F64:
    """ρ(m) for squared Mahalanobis distances m, so that the error is Σ ρ (½ m unrobust)."""
    if kernel == "huber":
        d = np.sqrt(m)
        return np.where(d <= k, 0.5 * m, k * d - 0.5 * k * k)
    if kernel == "cauchy":
        return 0.5 * k * k * np.log1p(m / (k * k))
    return 0.5 * m


def _weights(m: F64, kernel: str, k: float) -> F64:
    if kernel == "huber":
        d = np.sqrt(m)
        return np.where(d <= k, 1.0, k / np.maximum(d, 1e-12))
    if kernel == "cauchy":
        return 1.0 / (1.0 + m / (k * k))
    return np.ones_like(m)


@dataclass
class OptimizeResult:
    """The optimised graph, its errors (GTSAM's definition) and how the iterations went."""

    graph: PoseGraph
    initial_error: float            # at the given poses
    start_error: float              # where the iterations started (after initialisation)
    final_error: float
    iterations: int
    time_s: float
    converged: bool
    history: list[float]
    not_psd_edges: int = 0          # information matrices projected onto the PSD cone


class _Pattern:
    """The normal equations' sparsity, found once: where each edge block's entries land in
    the CSC data array, and where the diagonal is (first pose left out)."""

    def __init__(self, g: PoseGraph, d: int) -> None:
        n = g.n - 1
        self.N, self.d = n * d, d
        row_parts, col_parts = [], []
        for a, b in ((g.i, g.i), (g.i, g.j), (g.j, g.i), (g.j, g.j)):
            rr = (a[:, None, None] - 1) * d + np.arange(d)[None, :, None]
            cc = (b[:, None, None] - 1) * d + np.arange(d)[None, None, :]
            rr, cc = np.broadcast_arrays(rr, cc)
            row_parts.append(rr.ravel())
            col_parts.append(cc.ravel())
        rows, cols = np.concatenate(row_parts), np.concatenate(col_parts)
        self.keep = (rows >= 0) & (cols >= 0)
        r, c = rows[self.keep], cols[self.keep]
        diag = np.arange(self.N)
        r, c = np.concatenate([r, diag]), np.concatenate([c, diag])
        # CSC positions: sort by (col, row), unique entries
        key = c.astype(np.int64) * self.N + r
        uniq, pos = np.unique(key, return_inverse=True)
        self.pos = pos[:-self.N]
        self.diag_pos = pos[-self.N:]
        self.nnz = uniq.size
        self.indices = (uniq % self.N).astype(np.int32)
        self.indptr = np.searchsorted(uniq // self.N, np.arange(self.N + 1)).astype(np.int32)
        self.b_idx = np.concatenate([(g.i[:, None] * d + np.arange(d)).ravel(),
                                     (g.j[:, None] * d + np.arange(d)).ravel()]) - d

    def matrix(self, vals: F64, lam: float) -> sparse.csc_matrix:
        """The normal equations' matrix of the edge blocks ``vals``, damped by ``lam``."""
        # bincount with weights sums in float64 (numpy's stubs say int)
        data = np.bincount(self.pos, weights=vals[self.keep], minlength=self.nnz).astype(
            np.float64, copy=False)
        data[self.diag_pos] += lam
        return sparse.csc_matrix((data, self.indices, self.indptr), shape=(self.N, self.N))

    def vector(self, bi: F64, bj: F64) -> F64:
        """The right-hand side of the edges' blocks ``bi`` (at i) and ``bj`` (at j)."""
        v = np.concatenate([bi.ravel(), bj.ravel()])
        ok = self.b_idx >= 0
        return np.bincount(self.b_idx[ok], weights=v[ok], minlength=self.N).astype(
            np.float64, copy=False)


def optimize(g: PoseGraph, cfg: OptimizeConfig = OptimizeConfig(),
             progress: Progress = no_progress) -> OptimizeResult:
    """Levenberg–Marquardt on the graph (first pose fixed); returns a new graph. The
    ``progress`` bar ("back end") ticks once per iteration with the error reached."""
    if g.n < 2 or len(g.i) == 0:
        raise DataError("the pose graph needs at least two poses and one edge")
    check_connected(g)
    t_start = time.perf_counter()
    g, e_given, n_fixed = _starting_graph(g, cfg)
    d = 3 if g.dim == 2 else 6
    pat = _Pattern(g, d)
    lam = cfg.lambda_initial
    err = graph_error(g, cfg.robust, cfg.robust_width)
    e0 = err
    history = [err]
    it = 0
    converged = False
    with progress("back end", None) as tick:
        while it < cfg.max_iterations:
            it += 1
            vals, b = _normal_equations(g, pat, cfg)
            trial, new_err, lam = _damped_step(g, pat, vals, b, lam, err, cfg)
            if trial is None:
                converged = True
                break
            g, prev = trial, err
            err = new_err
            history.append(err)
            tick(1, error=err)
            lam = max(lam / cfg.lambda_factor, 1e-12)
            if prev - err < cfg.absolute_tolerance or (prev - err) < cfg.relative_tolerance * prev:
                converged = True
                break
    return OptimizeResult(g, e_given, e0, err, it, time.perf_counter() - t_start, converged,
                          history, n_fixed)


def _starting_graph(g: PoseGraph, cfg: OptimizeConfig) -> tuple[PoseGraph, float, int]:
    """A copy of the graph to iterate on: its information matrices made PSD, its poses
    the rotation initialisation's when that starts lower; the given error and how many
    information matrices needed fixing."""
    g = g.copy()
    e_given = graph_error(g, cfg.robust, cfg.robust_width)
    g.info, n_fixed = nearest_psd(g.info)
    if cfg.initialization == "rotations":
        init = g.copy()
        (initialize_rotations_2d if g.dim == 2 else initialize_rotations_3d)(init)
        if graph_error(init, cfg.robust, cfg.robust_width) < e_given:
            g = init                      # else the given poses are the better start
    return g, e_given, n_fixed


def _normal_equations(g: PoseGraph, pat: _Pattern, cfg: OptimizeConfig) -> tuple[F64, F64]:
    """The Gauss–Newton blocks (the pattern's values) and right-hand side at the graph's
    poses, each edge's information reweighted by the robust kernel."""
    if g.dim == 2:
        r = _residuals_2d(g, g.poses)
        Ji, Jj = _jacobians_2d(g, g.poses, r)
    else:
        r, Rr, tr = _residuals_3d(g, g.R, g.t)
        Jinv = np.eye(6) + 0.5 * _se3_ad(r)
        RrT = np.swapaxes(Rr, -1, -2)
        Ji = -Jinv @ _se3_adjoint(RrT, -np.einsum("...ij,...j->...i", RrT, tr))
        Jj = Jinv
    m = np.einsum("ei,eij,ej->e", r, g.info, r)
    W = g.info * _weights(m, cfg.robust, cfg.robust_width)[:, None, None]
    JiW = np.swapaxes(Ji, -1, -2) @ W
    JjW = np.swapaxes(Jj, -1, -2) @ W
    Hii, Hij, Hjj = JiW @ Ji, JiW @ Jj, JjW @ Jj
    bi = -np.einsum("eij,ej->ei", JiW, r)
    bj = -np.einsum("eij,ej->ei", JjW, r)
    vals = np.concatenate([Hii, Hij, np.swapaxes(Hij, -1, -2), Hjj]).ravel()
    return vals, pat.vector(bi, bj)


def _spd_factor(M: sparse.csc_matrix) -> Any:
    """SuperLU of a symmetric positive-definite matrix as a Cholesky solver would take it:
    a fill-reducing order of its pattern, pivots on the diagonal, the symmetric mode."""
    return splu(M, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


def _damped_step(g: PoseGraph, pat: _Pattern, vals: F64, b: F64, lam: float, err: float,
                 cfg: OptimizeConfig) -> tuple[PoseGraph | None, float, float]:
    """One Levenberg–Marquardt step: the damping raised until the step lowers the error.
    Returns the new graph (None: no damping up to 1e10 helps), its error and the damping."""
    d = 3 if g.dim == 2 else 6
    while True:
        try:
            lu = _spd_factor(pat.matrix(vals, lam))
            dx = lu.solve(b)
        except RuntimeError:
            dx = None
        if dx is not None and np.all(np.isfinite(dx)):
            trial = _retract(g, dx, d)
            new_err = graph_error(trial, cfg.robust, cfg.robust_width)
            if new_err < err:
                return trial, new_err, lam
        lam = max(lam * cfg.lambda_factor, 1e-12)     # from 0 (Gauss–Newton) too
        if lam > 1e10:
            return None, err, lam


def check_connected(g: PoseGraph) -> None:
    """Raise a DataError when the edges leave the graph in several parts: only the first
    pose is fixed, so every other part floats freely and the normal equations are
    singular (scipy would warn and return nan)."""
    adj = sparse.coo_matrix((np.ones(len(g.i)), (g.i, g.j)), shape=(g.n, g.n))
    parts, labels = connected_components(adj, directed=False)
    if parts > 1:
        other = int(g.ids[np.argmax(labels != labels[0])])
        raise DataError(f"the pose graph falls into {parts} disconnected parts: no chain of "
                        f"edges links vertex {other} to vertex {int(g.ids[0])} (the fixed "
                        "first pose); add an edge between the parts or optimise each part "
                        "as a file of its own")


def nearest_psd(info: F64) -> tuple[F64, int]:
    """Information matrices with their negative eigenvalues set to 0 (some published
    graphs, cubicle among them, carry indefinite ones: the optimiser would chase the
    error below zero), and how many needed it."""
    ev, V = np.linalg.eigh(info)
    bad = ev.min(axis=1) < -1e-9 * np.abs(ev).max(axis=1)
    if not bad.any():
        return info, 0
    out = info.copy()
    out[bad] = (V[bad] * np.maximum(ev[bad], 0.0)[:, None, :]) @ np.swapaxes(V[bad], -1, -2)
    return out, int(bad.sum())


def _retract(g: PoseGraph, dx: F64, d: int) -> PoseGraph:
    out = g.copy()
    delta = np.vstack([np.zeros((1, d)), dx.reshape(-1, d)])
    if g.dim == 2:
        out.poses = se2_compose(g.poses, se2_exp(delta))
    else:
        dR, dt = se3_exp(delta)
        out.t = g.t + np.einsum("nij,nj->ni", g.R, dt)
        out.R = g.R @ dR
    return out


def initialize_rotations_2d(g: PoseGraph) -> None:
    """Chordal relaxation of the 2D rotations (linear least squares on cos/sin with the
    edges' rotation information), then the translations that best fit those rotations;
    the first pose stays where it is."""
    n = g.n
    w = np.sqrt(np.maximum(g.info[:, 2, 2], 1e-12))
    # R_j = R_i · R_z  ->  [c_j, s_j] = Rot(z) [c_i, s_i]
    cz, sz = np.cos(g.z[:, 2]), np.sin(g.z[:, 2])
    E = len(g.i)
    rows, cols, vals = [], [], []
    for a, b, val in ((0, 0, -cz), (0, 1, sz), (1, 0, -sz), (1, 1, -cz)):
        rows.append(2 * np.arange(E) + a)
        cols.append(2 * g.i + b)
        vals.append(val * w)
    rows += [2 * np.arange(E), 2 * np.arange(E) + 1]
    cols += [2 * g.j, 2 * g.j + 1]
    vals += [w, w]
    A = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(2 * E, 2 * n)).tocsc()
    th0 = g.poses[0, 2]
    fixed = np.array([np.cos(th0), np.sin(th0)])
    rhs = -A[:, :2] @ fixed
    A1 = A[:, 2:]
    cs = spsolve((A1.T @ A1).tocsc(), A1.T @ rhs)
    cs = np.concatenate([fixed, cs]).reshape(n, 2)
    theta = np.arctan2(cs[:, 1], cs[:, 0])
    # translations: t_j − t_i = R_i z_t, weighted by the translation information's diagonal
    wt = np.sqrt(np.maximum(0.5 * (g.info[:, 0, 0] + g.info[:, 1, 1]), 1e-12))
    ci, si = np.cos(theta[g.i]), np.sin(theta[g.i])
    dxy = np.column_stack([ci * g.z[:, 0] - si * g.z[:, 1], si * g.z[:, 0] + ci * g.z[:, 1]])
    B = sparse.csr_matrix((np.concatenate([-wt, wt]), (np.concatenate([np.arange(E)] * 2),
                           np.concatenate([g.i, g.j]))), shape=(E, n)).tocsc()
    B1 = B[:, 1:]
    M = (B1.T @ B1).tocsc()
    xy = np.zeros((n, 2))
    xy[0] = g.poses[0, :2]
    for c in range(2):
        rhs = dxy[:, c] * wt - B[:, :1] @ xy[:1, c]
        xy[1:, c] = spsolve(M, B1.T @ rhs)
    g.poses = np.column_stack([xy, theta])


def initialize_rotations_3d(g: PoseGraph) -> None:
    """Chordal relaxation in 3D: the rotations' entries from the linear least squares
    R_j = R_i Z_ij (each row of R decouples into the same sparse system), projected onto
    SO(3) by SVD; then the translations t_j − t_i = R_i z_t; the first pose stays."""
    n, E = g.n, len(g.i)
    w = np.sqrt(np.maximum(np.trace(g.info[:, :3, :3], axis1=1, axis2=2) / 3.0, 1e-12))
    # equations per edge and column c: u_j[c] − Σ_k Z[k, c] u_i[k] = 0, u = a row of R
    e_idx = np.arange(E)
    rows, cols, vals = [], [], []
    for c in range(3):
        rows.append(3 * e_idx + c)
        cols.append(3 * g.j + c)
        vals.append(w)
        for k in range(3):
            rows.append(3 * e_idx + c)
            cols.append(3 * g.i + k)
            vals.append(-w * g.zR[:, k, c])
    A = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(3 * E, 3 * n)).tocsc()
    A0, A1 = A[:, :3], A[:, 3:]
    M = (A1.T @ A1).tocsc()
    lu = _spd_factor(M)
    R = np.empty((n, 3, 3))
    R[0] = g.R[0]
    for m in range(3):
        rhs = -(A0 @ g.R[0][m])
        R[1:, m, :] = lu.solve(A1.T @ rhs).reshape(n - 1, 3)
    U, _, Vt = np.linalg.svd(R[1:])
    D = np.ones((n - 1, 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    R[1:] = (U * D[:, None, :]) @ Vt
    g.R, g.t = R, _translations_3d(g, R)


def _translations_3d(g: PoseGraph, R: F64) -> F64:
    """The translations that best fit the rotations R: t_j − t_i = R_i z_t in least
    squares, weighted by the translation information's trace; the first stays."""
    n, E = g.n, len(g.i)
    e_idx = np.arange(E)
    wt = np.sqrt(np.maximum(np.trace(g.info[:, 3:, 3:], axis1=1, axis2=2) / 3.0, 1e-12))
    d = np.einsum("eij,ej->ei", R[g.i], g.zt) * wt[:, None]
    B = sparse.csr_matrix((np.concatenate([-wt, wt]), (np.concatenate([e_idx] * 2),
                           np.concatenate([g.i, g.j]))), shape=(E, n)).tocsc()
    B0, B1 = B[:, :1], B[:, 1:]
    lu = _spd_factor((B1.T @ B1).tocsc())
    t = np.empty((n, 3))
    t[0] = g.t[0]
    for c in range(3):
        t[1:, c] = lu.solve(B1.T @ (d[:, c] - B0 @ t[:1, c]))
    return t


def relative_covariances(g: PoseGraph, a: NDArray[np.int64], b: NDArray[np.int64],
                         robust: str = "none", width: float = 3.0,
                         chunk_columns: int = 600) -> F64:
    """Marginal covariance of each relative pose bₖ⁻¹·aₖ of a 2D graph, in aₖ's frame (the
    right perturbation the optimiser retracts with): how uncertain a pose is as seen from
    another, from the normal equations at the graph's poses (first pose fixed, robust
    weights applied). One sparse factorisation; H⁻¹ is formed a block of columns at a time
    and only the blocks the pairs need are kept."""
    if g.dim != 2:
        raise ValueError("relative_covariances: 2D graphs only")
    check_connected(g)      # a floating part makes H singular: say which vertex, not SuperLU
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    diag, cross = _marginal_blocks(g, a, b, robust, width, chunk_columns)
    # ξ_rel = ξ_a − Ad(rel⁻¹) ξ_b
    Ad = _se2_adjoint(se2_between(g.poses[a], g.poses[b]))
    AdT = np.swapaxes(Ad, -1, -2)
    cross_ab = np.swapaxes(cross, -1, -2)
    S = diag[a] - cross_ab @ AdT - Ad @ cross + Ad @ diag[b] @ AdT
    return 0.5 * (S + np.swapaxes(S, -1, -2))


def _marginal_blocks(g: PoseGraph, a: NDArray[np.int64], b: NDArray[np.int64], robust: str,
                     width: float, chunk_columns: int) -> tuple[F64, F64]:
    """The 3 × 3 blocks of H⁻¹ the pairs need: every pose's own (N, 3, 3) and Σ_{bₖ aₖ}
    (K, 3, 3) (zero for the fixed first pose)."""
    d = 3
    pat = _Pattern(g, d)
    r = _residuals_2d(g, g.poses)
    Ji, Jj = _jacobians_2d(g, g.poses, r)
    m = np.einsum("ei,eij,ej->e", r, g.info, r)
    W = g.info * _weights(m, robust, width)[:, None, None]
    JiW, JjW = np.swapaxes(Ji, -1, -2) @ W, np.swapaxes(Jj, -1, -2) @ W
    Hij = JiW @ Jj
    vals = np.concatenate([JiW @ Ji, Hij, np.swapaxes(Hij, -1, -2), JjW @ Jj]).ravel()
    lu = _spd_factor(pat.matrix(vals, 0.0))
    n = g.n
    diag = np.zeros((n, d, d))
    cross = np.zeros((len(a), d, d))                 # Σ_{b a}
    per = max(1, chunk_columns // d)
    for n0 in range(1, n, per):
        n1 = min(n, n0 + per)
        cols = np.arange((n0 - 1) * d, (n1 - 1) * d)
        E = np.zeros((pat.N, cols.size))
        E[cols, np.arange(cols.size)] = 1.0
        X = lu.solve(E)
        nodes = np.arange(n0, n1)
        rows = (nodes[:, None] - 1) * d + np.arange(d)
        cc = (nodes[:, None] - n0) * d + np.arange(d)
        diag[nodes] = X[rows[:, :, None], cc[:, None, :]]
        sel = np.nonzero((a >= n0) & (a < n1) & (b > 0))[0]
        if sel.size:
            rb = (b[sel, None] - 1) * d + np.arange(d)
            ca = (a[sel, None] - n0) * d + np.arange(d)
            cross[sel] = X[rb[:, :, None], ca[:, None, :]]
    return diag, cross
