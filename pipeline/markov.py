"""Grid Markov localization: a belief over (x, y, θ) cells (the chapter's 15 cm × 15 cm × 1°).

Action update, p(l_t) = Σ p(l_t | l_{t−1}, o_t) p(l_{t−1}), as a convolution: for each θ slice
the odometry motion shifts the slice by the motion rotated into that heading and blurs it
by the motion noise (AMCL's α1–α4, as in `pipeline.mcl`), separably along x and y with
sampled Gaussian taps; the slice is then scattered onto the θ slices it turns into (θ is
periodic). Separable x and y blurs cannot draw the motion model's elongated, rotated
spread, so both take the larger of its along-track and cross-track deviations: the belief
is never narrower than the sample motion model's in any direction (wider across the
shorter axis), which errs on the side of keeping the true cell. Perception update,
p(l | s) ∝ p(s | l) p(l), in log space with the likelihood field: per θ slice every beam's
end point is a fixed cell offset, so the slice's log-likelihood is a sum of shifted
log-likelihood-field images — no loop over cells.

The chapter's complexity warning is met by pruning and coarse-to-fine updates: only a
window (the θ slices and the x-y box holding all cells above ``prune`` × the maximum) is
ever updated; while the window is large, a first pass with a few beams discards cells
whose coarse score is hopeless before the remaining beams are evaluated on the rest.
On a map whose full-resolution belief has more than ``pyramid_above_cells`` cells (a
60 × 90 m building at 15 cm and 1° is 86 M, seconds per dense update), `make_belief` gives
a `BeliefPyramid` instead: the same updates on a coarse level (4 × the cell in x, y and θ,
the likelihood field widened to the coarse cell) while the mass is spread, refined to full
resolution once the window covers at most ``pyramid_refine_cells`` fine cells, and back
to coarse when uniform belief is mixed in or the fine window outgrows 4 × that.
Convergence and recovery follow `pipeline.mapfit`: converged when the mass within 1 m and
0.5 rad of the estimate is ``convergence.converged_mass``, the belief is tight and the map
explains the scan at the estimate; a recovery (``recovery_share`` of uniform belief mixed
back in) starts only when the map stops explaining the scans. ``convergence.recovery:
augmented`` mirrors augmented MCL instead: when the fast average of the per-beam likelihood
falls below ``recovery_ratio`` of the slow one, a share of uniform belief is mixed back in.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage
from scipy.linalg.blas import saxpy as _saxpy

from .errors import DataError
from .filters import FilterResult, RecoveryMonitor, accumulate_updates
from .geometry import compose2, wrap_angle
from .gridmap import OccupancyGrid, field_floor, log_likelihood_field, resample_grid
from .mapfit import ConvergenceConfig, FitMonitor, MapFit, RivalCheck, concentrated
from .mcl import odometry_decomposition
from .progress import Progress, no_progress
from .schema import check_items, check_order, param, require, section

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


#: the largest (x, y, θ) belief: float32 cells plus work arrays of the same size stay near
#: 3 GB (a 90 × 60 m building at 15 cm and 1° is 86 M cells)
MAX_BELIEF_CELLS = 250_000_000


@dataclass(frozen=True)
class GridMarkovConfig:
    """`loctool localize --method grid`."""

    resolution: float = param(0.15, "cell size in x and y", unit="m", min=0.01)
    angular_resolution: float = param(1.0, "cell size in θ", unit="deg", min=0.1, max=45.0)
    beams: int = param(60, "beams used per scan", min=1, max=4096)
    sigma_hit: float = param(0.1, "likelihood-field std (about a cell)", unit="m",
                             min=0.0, min_exclusive=True)
    sigma_hit_global: float = param(0.2, "the likelihood field's std until the belief has "
                                    "converged (the true pose seldom lies at a cell's centre; "
                                    "a narrow field favours poses the map half explains "
                                    "everywhere)", unit="m", min=0.0, min_exclusive=True)
    z_hit: float = param(0.9, "weight of the hit component", min=0.0, max=1.0)
    z_rand: float = param(0.1, "weight of the uniform component", min=0.0, max=1.0)
    likelihood_power: float = param(0.3, "exponent on the scan likelihood (the product over "
                                    "beams overstates their independence)", min=0.0,
                                    min_exclusive=True, max=1.0)
    alpha: tuple[float, float, float, float] = param(
        (0.05, 0.01, 0.05, 0.01), "motion noise α1–α4 (as AMCL's; the θ blur's cost grows "
        "with α2)")
    min_blur: float = param(0.4, "least blur of the action update's taps", unit="cells",
                            min=0.1)
    update_min_d: float = param(0.2, "translation between updates", unit="m", min=0.0)
    update_min_a: float = param(0.15, "rotation between updates", unit="rad", min=0.0)
    prune: float = param(1e-5, "cells below this share of the most likely cell's "
                         "probability are dropped from the window", min=0.0, max=1.0)
    coarse_beams: int = param(12, "beams of the coarse pass (0: no coarse-to-fine)", min=0)
    coarse_min_cells: int = param(200_000, "the coarse pass runs while the window holds more "
                                  "cells than this", min=0)
    coarse_margin: float = param(12.0, "cells whose coarse log score is this far below the "
                                 "best are discarded", min=0.0, min_exclusive=True)
    pyramid_above_cells: int = param(10_000_000, "a map whose full-resolution belief has more "
                                     "(x, y, θ) cells than this is localized on a pyramid: "
                                     "a coarse belief while the mass is spread, full "
                                     "resolution once it fits a small window (0: always)",
                                     min=0)
    pyramid_factor: int = param(4, "the pyramid's coarse cell in x and y, in fine cells",
                                min=2, max=16)
    pyramid_angular_factor: int = param(4, "... and in θ, in fine bins (the largest divisor "
                                        "of the fine bins' count not above this)", min=1,
                                        max=30)
    pyramid_refine_cells: int = param(2_000_000, "the coarse belief goes to full resolution "
                                      "once its window covers at most this many fine cells; "
                                      "a fine window of more than 4 × this goes back to "
                                      "coarse", min=1, max=50_000_000)
    alpha_slow: float = param(0.01, "convergence.recovery: augmented: slow average's rate (0: "
                              "no recovery)", min=0.0,
                              max=1.0)
    alpha_fast: float = param(0.1, "recovery: fast average's rate", min=0.0, max=1.0)
    recovery_ratio: float = param(0.7, "uniform belief is mixed in, a share max(0, 1 − "
                                  "w_fast / (ratio · w_slow)), once the fast average falls "
                                  "below this ratio of the slow one", min=0.0,
                                  min_exclusive=True, max=1.0)
    initial_sigma: tuple[float, float, float] = param(
        (0.2, 0.2, 0.1), "std of the Gaussian prior around a given initial pose",
        unit="m, m, rad")
    converged_spread: float = param(0.3, "converged when the belief's position spread is "
                                    "below this", unit="m", min=0.0, min_exclusive=True)
    converged_heading: float = param(0.15, "... and its heading spread below this",
                                     unit="rad", min=0.0, min_exclusive=True)
    recovery_share: float = param(0.5, "a recovery on evidence mixes this share of uniform "
                                  "belief in", min=0.0, min_exclusive=True, max=1.0)
    convergence: ConvergenceConfig = section(ConvergenceConfig, "map fit, convergence and "
                                             "recovery (the same keys as mcl's)")

    def __post_init__(self) -> None:
        check_items(self, "alpha")
        check_items(self, "initial_sigma")
        check_order(self, "alpha_slow", "alpha_fast", strict=False)
        require(self.z_hit + self.z_rand > 0, "z_hit + z_rand must be > 0 (the likelihood "
                "of every scan would be 0)")


def _taps(s: float, sigma: float) -> tuple[NDArray[np.int64], F32]:
    """Integer offsets and weights of a Gaussian of mean ``s`` and std ``sigma`` (cells)
    sampled at the integers: a fractional shift and a blur in one kernel."""
    lo, hi = math.floor(s - 3.0 * sigma), math.ceil(s + 3.0 * sigma)
    o = np.arange(lo, hi + 1)
    w = np.exp(-0.5 * ((o - s) / sigma) ** 2)
    keep = w > 1e-3 * w.max()
    w = w[keep] / w[keep].sum()
    return o[keep], w.astype(np.float32)


def _kernel(offsets: NDArray[np.int64], weights: F32) -> F32:
    """A convolution kernel that moves mass by each offset with its weight (centred)."""
    M = int(np.abs(offsets).max())
    k = np.zeros(2 * M + 1, np.float32)
    k[M + offsets] = weights
    return k


def _add_shifted(dst: F32, src: F32, dy: int, dx: int, wgt: float) -> None:
    """dst[dy + i, dx + j] += wgt · src[i, j] where both exist (2D, or 3D over the last two)."""
    h, w = src.shape[-2:]
    H, W = dst.shape[-2:]
    y0, y1 = max(dy, 0), min(dy + h, H)
    x0, x1 = max(dx, 0), min(dx + w, W)
    if y0 >= y1 or x0 >= x1:
        return
    s = src[..., y0 - dy:y1 - dy, x0 - dx:x1 - dx]
    if wgt == 1.0:
        dst[..., y0:y1, x0:x1] += s
    else:
        dst[..., y0:y1, x0:x1] += np.float32(wgt) * s


class EmptyBelief(DataError):
    """No cell of the belief holds mass any more (the odometry carried it off the map)."""


@dataclass
class Window:
    """The part of the belief that holds mass: θ slices t0 … t0+n−1 (mod T), rows r0 …,
    columns c0 …; ``p`` (n, h, w)."""

    p: F32
    t0: int
    r0: int
    c0: int
    level: int = 0          # a BeliefPyramid's level: 0 full resolution, 1 coarse


class GridMarkov:
    """The belief and its two updates on one occupancy grid."""

    def __init__(self, grid: OccupancyGrid, cfg: GridMarkovConfig, range_max: float,
                 window_only: bool = False, build=None):
        """``window_only``: the fine level of a BeliefPyramid, which only ever holds a
        window, so the whole grid's belief may exceed MAX_BELIEF_CELLS (uniform() and
        mix_uniform() would then allocate it: the pyramid never calls them). ``build``: how
        its likelihood fields are made (`use_field`)."""
        if abs(grid.resolution - cfg.resolution) > 1e-9:
            raise DataError(f"grid resolution {grid.resolution} m differs from the belief's "
                            f"{cfg.resolution} m; rasterise the map at the belief's resolution")
        self.grid, self.cfg = grid, cfg
        self.H, self.W = grid.shape
        self.T = int(round(360.0 / cfg.angular_resolution))
        if not window_only and self.H * self.W * self.T > MAX_BELIEF_CELLS:
            raise DataError(f"a {self.W} × {self.H} × {self.T} belief is more than the "
                            f"{MAX_BELIEF_CELLS:.0e} cells grid Markov localization holds; "
                            "raise grid.resolution or grid.angular_resolution")
        self.res, self.res_t = grid.resolution, 2 * np.pi / self.T
        self.theta: F64 = -np.pi + (np.arange(self.T, dtype=np.float64) + 0.5) * self.res_t
        self.range_max = float(range_max)
        self.pad = int(math.ceil(range_max / self.res)) + 2
        self._fields: dict[float, tuple[F32, float, float]] = {}
        self._fixed_cache: dict = {}
        self.build = build
        self.use_field(cfg.sigma_hit)
        self._buffers: dict = {}
        self.free = grid.free
        if not self.free.any():
            raise DataError("the occupancy grid has no free cell to place the robot in")
        self.cells_updated = 0

    def use_field(self, sigma_hit: float) -> None:
        """Score scans in the likelihood field of hit std ``sigma_hit`` from now on (each
        field built once): the run switches between the tracking σ and the wider one of
        the unconverged filter. The field is the grid's own, or what ``build`` (given to
        the constructor) returns for that σ with its off-map value: the pyramid's coarse
        bound."""
        if sigma_hit not in self._fields:
            cfg, grid, build = self.cfg, self.grid, self.build
            if build is None:
                llf = log_likelihood_field(grid, sigma_hit, cfg.z_hit, cfg.z_rand,
                                           self.range_max)
                ll_out = field_floor(grid, sigma_hit, cfg.z_hit, cfg.z_rand, self.range_max)
            else:
                llf, ll_out = build(sigma_hit)
            pad = np.full((self.H + 2 * self.pad, self.W + 2 * self.pad), ll_out, np.float32)
            pad[self.pad:self.pad + self.H, self.pad:self.pad + self.W] = llf
            # the field's spread about 0: z_hit + z_rand / range_max > 1 puts cells above 0
            self._fields[sigma_hit] = (pad, ll_out, max(float(llf.max()), 0.0) - min(ll_out, 0.0))
        self.sigma_hit = sigma_hit
        self.llpad, self.ll_out, self.ll_span = self._fields[sigma_hit]

    def _work(self, name: str, shape: tuple[int, ...], dtype) -> NDArray:
        """A reused work array: a fresh 60 MB array costs more in page faults than the
        arithmetic done in it. A window returned by predict or perceive lives in one of
        these until the next call of the same method."""
        size = int(np.prod(shape))
        buf = self._buffers.get(name)
        if buf is None or buf.size < size or buf.dtype != np.dtype(dtype):
            buf = self._buffers[name] = np.empty(max(size, 1), dtype)
        return buf[:size].reshape(shape)

    # -- priors --------------------------------------------------------------------------
    def uniform(self) -> Window:
        p = np.broadcast_to(self.free.astype(np.float32), (self.T, self.H, self.W)).copy()
        p /= p.sum()
        return Window(p, 0, 0, 0)

    def gaussian(self, pose: F64, sigma: F64) -> Window:
        xs, ys = self.grid.centres()
        r = int(math.ceil(4 * max(sigma[0], sigma[1]) / self.res)) + 1
        rr, cc = self.grid.to_cell(pose[0], pose[1])
        r0, r1 = max(int(rr) - r, 0), min(int(rr) + r + 1, self.H)
        c0, c1 = max(int(cc) - r, 0), min(int(cc) + r + 1, self.W)
        nt = min(int(math.ceil(4 * sigma[2] / self.res_t)) * 2 + 1, self.T)
        tc = int(np.floor((wrap_angle(pose[2]) + np.pi) / self.res_t)) % self.T
        t0 = (tc - nt // 2) % self.T if nt < self.T else 0
        th = self.theta[(t0 + np.arange(nt)) % self.T]
        gx = np.exp(-0.5 * ((xs[c0:c1] - pose[0]) / sigma[0]) ** 2)
        gy = np.exp(-0.5 * ((ys[r0:r1] - pose[1]) / sigma[1]) ** 2)
        gt = np.exp(-0.5 * (wrap_angle(th - pose[2]) / sigma[2]) ** 2)
        p = (gt[:, None, None] * gy[None, :, None] * gx[None, None, :]).astype(np.float32)
        p *= self.free[r0:r1, c0:c1][None]
        if p.sum() <= 0:
            raise DataError(f"the initial pose {np.round(pose, 3).tolist()} is not in the "
                            "map's free space")
        p /= p.sum()
        return Window(p, t0, r0, c0)

    # -- action update -------------------------------------------------------------------
    def predict(self, win: Window, delta: F64) -> Window:
        """Shift, blur and turn the window's slices by the odometry motion ``delta``: per
        slice one x and one y convolution (taps of the slice's own shift), then one
        periodic convolution along θ over the whole window."""
        a1, a2, a3, a4 = self.cfg.alpha
        rot1, trans, rot2 = odometry_decomposition(delta)
        s_along = math.sqrt(a3 * trans ** 2 + a4 * (rot1 ** 2 + rot2 ** 2))
        s_lat = abs(trans) * math.sqrt(a1 * rot1 ** 2 + a2 * trans ** 2)
        s_xy = max(max(s_along, s_lat) / self.res, self.cfg.min_blur)
        s_t = max(math.sqrt(a1 * (rot1 ** 2 + rot2 ** 2) + 2 * a2 * trans ** 2) / self.res_t,
                  self.cfg.min_blur)
        n, h, w = win.p.shape
        th = self.theta[(win.t0 + np.arange(n)) % self.T]
        sx = trans * np.cos(th + rot1) / self.res
        sy = trans * np.sin(th + rot1) / self.res
        m = int(math.ceil(max(np.abs(sx).max(), np.abs(sy).max()) + 3 * s_xy)) + 1
        r0, c0 = max(win.r0 - m, 0), max(win.c0 - m, 0)
        r1, c1 = min(win.r0 + h + m, self.H), min(win.c0 + w + m, self.W)
        # θ: the whole bins of the turn by where each slice is put, the rest by taps that
        # scatter each shifted slice onto its neighbours (BLAS axpy: no temporaries)
        s_turn = (rot1 + rot2) / self.res_t
        t_int = int(round(s_turn))
        t_off, t_w = _taps(s_turn - t_int, s_t)
        lo, hi = int(t_off.min()), int(t_off.max())
        full = n + hi - lo >= self.T
        nn = self.T if full else n + hi - lo
        t0 = 0 if full else (win.t0 + t_int + lo) % self.T
        shape2 = (r1 - r0, c1 - c0)
        out = self._work("predict_out", (nn,) + shape2, np.float32)
        out.fill(0.0)
        flat = out.reshape(nn, -1)
        pad = np.zeros(shape2, np.float32)
        tmp = np.empty(shape2, np.float32)
        tmp2 = np.empty(shape2, np.float32)
        dy, dx = win.r0 - r0, win.c0 - c0
        for k in range(n):
            # whole cells of the shift by placement, the fraction and the noise by taps
            ix, iy = int(round(sx[k])), int(round(sy[k]))
            pad.fill(0.0)
            _add_shifted(pad, win.p[k], dy + iy, dx + ix, 1.0)   # clipped at the grid's edge
            ndimage.convolve1d(pad, _kernel(*_taps(sx[k] - ix, s_xy)), axis=1, output=tmp,
                               mode="constant")
            ndimage.convolve1d(tmp, _kernel(*_taps(sy[k] - iy, s_xy)), axis=0, output=tmp2,
                               mode="constant")
            v = tmp2.reshape(-1)
            base = (win.t0 + t_int + k) if full else (k - lo)
            for o, wt in zip(t_off, t_w):
                j = (base + int(o)) % self.T if full else base + int(o)
                _saxpy(v, flat[j], a=float(wt))
        return Window(out, t0, r0, c0)

    # -- perception update ---------------------------------------------------------------
    def _offsets(self, th: F64, ex: F64, ey: F64) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        ox = np.rint((c * ex - s * ey) / self.res).astype(np.int64)
        oy = np.rint((s * ex + c * ey) / self.res).astype(np.int64)
        return ox, oy

    def _fixed(self, nb: int) -> tuple[NDArray, float]:
        """The padded log-likelihood field in fixed point for sums of ``nb`` beams: int16 as
        fine as the sum allows (1/111 nat for 60 beams; 2.4× faster adds than float32)
        while that is 1/4 nat or finer, else int32 at 1/64 nat. Sums of nb beams then lie
        within 32000 of 0 and of each other, whatever the sign of the field."""
        scale = min(1024.0, 32000.0 / (nb * max(self.ll_span, 1e-6)))
        dt = np.int16 if scale >= 4.0 else np.int32
        if dt is np.int32:
            scale = 64.0
        key = (dt, scale, self.sigma_hit)
        if key not in self._fixed_cache:
            self._fixed_cache[key] = np.rint(self.llpad * scale).astype(dt)
        return self._fixed_cache[key], scale

    def _score(self, out, r0: int, c0: int, ox, oy, table, assign: bool = False) -> None:
        """out (h, w) += Σ_b table[row + oy_b, col + ox_b] (the padded field); with
        ``assign`` the first beam overwrites instead."""
        h, w = out.shape
        y0, x0 = self.pad + int(r0), self.pad + int(c0)
        for i, (dx, dy) in enumerate(zip(ox.tolist(), oy.tolist())):
            y, x = y0 + dy, x0 + dx
            if assign and i == 0:
                out[...] = table[y:y + h, x:x + w]
            else:
                out += table[y:y + h, x:x + w]
        if assign and not len(ox):
            out[...] = 0

    def perceive(self, win: Window, ex: F64, ey: F64) -> tuple[Window, float]:
        """Weigh the window by the scan whose beam end points are (ex, ey) in base_link.
        Returns the new window (not normalised) and the average per-beam likelihood
        Σ p(l) p(s|l)^(1/B)."""
        cfg = self.cfg
        n, h, w = win.p.shape
        nb = ex.size
        th = self.theta[(win.t0 + np.arange(n)) % self.T]
        ox, oy = self._offsets(th, ex, ey)
        table, scale = self._fixed(nb)
        # not zeroed: every cell with prior mass is written by its slice's first beam; the
        # rest keep stale sums, clipped below and multiplied by their zero prior
        acc = self._work("score", win.p.shape, table.dtype)
        prior = win.p
        coarse = cfg.coarse_beams and n * h * w > cfg.coarse_min_cells and nb > cfg.coarse_beams
        if coarse:
            sel = np.linspace(0, nb - 1, cfg.coarse_beams).round().astype(np.int64)
            rest = np.setdiff1d(np.arange(nb), sel)
            live = prior.reshape(n, -1).any(axis=1)
            for s in np.nonzero(live)[0]:
                self._score(acc[s], win.r0, win.c0, ox[s, sel], oy[s, sel], table, True)
            self.cells_updated += int(live.sum()) * h * w
            with np.errstate(divide="ignore"):
                post = np.log(prior) + (cfg.likelihood_power * nb / sel.size / scale) * acc
            keep = post > post.max() - cfg.coarse_margin * nb / sel.size
            prior = np.where(keep, prior, np.float32(0.0))
        else:
            rest = np.arange(nb)
        nz: NDArray[np.bool_] = np.asarray(prior > 0)
        rows_any: NDArray[np.bool_] = np.asarray(nz.any(axis=2))
        cols_any: NDArray[np.bool_] = np.asarray(nz.any(axis=1))
        for k in range(n):
            rows = np.nonzero(rows_any[k])[0]
            if rows.size == 0:
                continue
            cols = np.nonzero(cols_any[k])[0]
            a, b, c, d = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
            self._score(acc[k, a:b, c:d], win.r0 + a, win.c0 + c, ox[k, rest], oy[k, rest],
                        table, not coarse)
            self.cells_updated += int((b - a) * (d - c))
        # posterior ∝ prior · exp(β ll), in place; cells without prior stay 0
        if not nz.any():
            raise EmptyBelief("the scan ruled out every cell of the belief")
        top = int(np.max(acc, where=nz, initial=np.iinfo(acc.dtype).min))
        sub = (slice(None, None, 4), slice(None, None, 3), slice(None, None, 3)) \
            if acc.size > 10**6 else (slice(None),) * 3     # a monitor: a sample will do
        q = prior[sub]
        w_avg = float(np.sum(q * np.exp(acc[sub] * np.float32(1.0 / (scale * nb))))
                      / max(float(q.sum()), 1e-300))
        # the sums lie within 32000 of each other (_fixed), so acc − top cannot overflow;
        # cells without prior may score above the top: clip them (multiplied by 0 anyway)
        acc -= acc.dtype.type(top)
        np.minimum(acc, 0, out=acc)
        ll = self._work("posterior", acc.shape, np.float32)
        ll[...] = acc                          # a plain cast: faster than a mixed-type ufunc
        ll *= np.float32(cfg.likelihood_power / scale)
        np.exp(ll, out=ll)
        ll *= prior       # unnormalised: prune() and mix_uniform() normalise
        return Window(ll, win.t0, win.r0, win.c0), w_avg

    def prune(self, win: Window) -> Window:
        """Drop cells below ``prune`` × max and crop the window to what is left."""
        p = win.p
        keep = p >= self.cfg.prune * p.max()
        p = np.where(keep, p, 0.0).astype(np.float32)
        ts = np.nonzero(keep.any(axis=(1, 2)))[0]
        rows = np.nonzero(keep.any(axis=(0, 2)))[0]
        cols = np.nonzero(keep.any(axis=(0, 1)))[0]
        n = p.shape[0]
        # the shortest circular run of slices holding every kept one
        if n == self.T and ts.size:
            gaps = np.diff(np.concatenate([ts, [ts[0] + self.T]]))
            g = int(np.argmax(gaps))
            start = int(ts[(g + 1) % ts.size])
            length = self.T - int(gaps[g]) + 1
        else:
            start, length = int(ts[0]), int(ts[-1] - ts[0] + 1)
        idx = (start + np.arange(length)) % n
        sub = p[idx][:, rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        return Window(np.ascontiguousarray(sub / sub.sum()), (win.t0 + start) % self.T,
                      win.r0 + int(rows[0]), win.c0 + int(cols[0]))

    def mix_uniform(self, win: Window, share: float) -> Window:
        full = self.uniform()
        n, h, w = win.p.shape
        full.p *= np.float32(share)
        idx = (win.t0 + np.arange(n)) % self.T
        full.p[idx, win.r0:win.r0 + h, win.c0:win.c0 + w] += \
            np.float32((1 - share) / win.p.sum(dtype=np.float64)) * win.p
        full.p /= full.p.sum()
        return full

    def estimate(self, win: Window) -> tuple[F64, F64, F64]:
        """Pose (the mode refined by the mean of its 5 × 5 × 5 neighbourhood), a covariance
        from the marginals, and the spread (position m, heading rad)."""
        p = win.p
        n, h, w = p.shape
        xs, ys = self.grid.centres()
        xs, ys = xs[win.c0:win.c0 + w], ys[win.r0:win.r0 + h]
        th = self.theta[(win.t0 + np.arange(n)) % self.T]
        k, i, j = np.unravel_index(int(np.argmax(p)), p.shape)
        sl = (slice(max(k - 2, 0), k + 3), slice(max(i - 2, 0), i + 3),
              slice(max(j - 2, 0), j + 3))
        q = p[sl].astype(np.float64)
        q /= q.sum()
        mx = float((q.sum(axis=(0, 1)) * xs[sl[2]]).sum())
        my = float((q.sum(axis=(0, 2)) * ys[sl[1]]).sum())
        qt = q.sum(axis=(1, 2))
        mt = float(np.arctan2((qt * np.sin(th[sl[0]])).sum(), (qt * np.cos(th[sl[0]])).sum()))
        pxy = p.sum(axis=0, dtype=np.float64)
        pxy /= pxy.sum()
        px, py = pxy.sum(axis=0), pxy.sum(axis=1)
        ex, ey = px @ xs, py @ ys
        vx, vy = px @ (xs - ex) ** 2, py @ (ys - ey) ** 2
        cxy = float(((ys - ey)[:, None] * (xs - ex)[None, :] * pxy).sum())
        pt = p.sum(axis=(1, 2), dtype=np.float64)
        pt /= pt.sum()
        R = math.hypot(pt @ np.cos(th), pt @ np.sin(th))
        st = math.sqrt(max(-2.0 * math.log(max(R, 1e-12)), 0.0))
        q2 = self.res ** 2 / 12.0
        cov = np.array([[vx + q2, cxy, 0.0], [cxy, vy + q2, 0.0],
                        [0.0, 0.0, st ** 2 + self.res_t ** 2 / 12.0]])
        return np.array([mx, my, mt]), cov, np.array([math.sqrt(vx + vy), st])

    @property
    def field(self) -> F32:
        """The likelihood field on the grid (H, W): the padded table's inside."""
        pad = self._fields[self.cfg.sigma_hit][0]
        return pad[self.pad:self.pad + self.H, self.pad:self.pad + self.W]

    def mode_mass(self, win: Window, pose: F64, radius_m: float = 1.0,
                  radius_rad: float = 0.5) -> float:
        """The share of the window's mass in cells whose centre lies within ``radius_m``
        (x-y) and ``radius_rad`` (θ) of ``pose``."""
        n, h, w = win.p.shape
        xs, ys = self.grid.centres()
        xs, ys = xs[win.c0:win.c0 + w], ys[win.r0:win.r0 + h]
        th = self.theta[(win.t0 + np.arange(n)) % self.T]
        near_xy = np.hypot(xs[None, :] - pose[0], ys[:, None] - pose[1]) < radius_m
        near_t = np.abs(wrap_angle(th - pose[2])) < radius_rad
        total = float(win.p.sum(dtype=np.float64))
        if total <= 0:
            return 0.0
        inner = win.p[near_t][:, near_xy].sum(dtype=np.float64)
        return float(inner) / total

    def marginal_xy(self, win: Window) -> F64:
        """The window's x-y marginal over the whole grid (H, W)."""
        out = np.zeros((self.H, self.W))
        n, h, w = win.p.shape
        out[win.r0:win.r0 + h, win.c0:win.c0 + w] = win.p.sum(axis=0)
        return out


def _largest_divisor(n: int, at_most: int) -> int:
    """The largest divisor of ``n`` that is at most ``at_most`` (1 at least)."""
    return max(d for d in range(1, max(min(at_most, n), 1) + 1) if n % d == 0)


class BeliefPyramid:
    """Grid Markov localization on a map too big for one dense belief: the same updates on
    two levels of one grid. Level 1 has cells ``pyramid_factor`` f × the fine cell in x and
    y and g = ``pyramid_angular_factor`` fine bins in θ (a coarse cell is occupied if any
    of its fine cells is, as `gridmap.resample_grid` pools, and the likelihood field's σ is
    widened to the coarse cell, since a beam's end point from the coarse cell's centre may
    lie that far from the one of any pose inside it); it holds the belief while the mass is
    spread. Once the pruned coarse window covers at most ``pyramid_refine_cells`` fine cells,
    each coarse cell's mass is spread evenly over its free fine cells and the window goes
    on at full resolution (level 0); it comes back to level 1 when uniform belief is mixed
    in (a recovery) or the fine window outgrows 4 × that. A coarse cell's share of the
    uniform belief is its share of the free fine cells, so refining a uniform coarse belief
    gives the fine uniform belief.

    The interface is GridMarkov's (run_grid and gm_snapshot use either); each Window says
    its level. The per-beam likelihood handed to the recovery monitor is always the fine
    field's (at a coarse level, at the coarse cells' centres), so that the monitor does not
    see the wider coarse field's higher likelihoods drop as the belief is refined.
    """

    #: a fine window holding more than this × pyramid_refine_cells goes back to coarse
    COARSEN_RATIO = 4

    def __init__(self, grid: OccupancyGrid, cfg: GridMarkovConfig, range_max: float):
        self.fine = GridMarkov(grid, cfg, range_max, window_only=True)
        fine = self.fine
        self.grid, self.cfg = grid, cfg
        self.H, self.W, self.T = fine.H, fine.W, fine.T
        self.res, self.res_t, self.theta, self.free = fine.res, fine.res_t, fine.theta, fine.free
        self.f = f = int(cfg.pyramid_factor)
        self.g = g = _largest_divisor(self.T, int(cfg.pyramid_angular_factor))
        cgrid = resample_grid(grid, f * grid.resolution)
        ccfg = replace(cfg, resolution=cgrid.resolution,
                       angular_resolution=360.0 / (self.T // g))
        self.coarse = GridMarkov(cgrid, ccfg, range_max, build=self._bound)
        hc, wc = cgrid.shape
        pad = np.zeros((hc * f, wc * f), bool)
        pad[:self.H, :self.W] = self.free
        #: free fine cells in each coarse cell (hc, wc); the coarse belief's support
        self.nfree: NDArray[np.int64] = pad.reshape(hc, f, wc, f).sum(axis=(1, 3))
        self.coarse.free = self.nfree > 0
        self.refine_cells = int(cfg.pyramid_refine_cells)
        self.coarsen_cells = self.COARSEN_RATIO * self.refine_cells
        self._llmon: F32 | None = None

    # -- the two levels ------------------------------------------------------------------
    @property
    def cells_updated(self) -> int:
        """Cells updated at both levels since the caller last reset the count."""
        return self.fine.cells_updated + self.coarse.cells_updated

    @cells_updated.setter
    def cells_updated(self, value: int) -> None:
        self.fine.cells_updated, self.coarse.cells_updated = int(value), 0

    def _gm(self, win: Window) -> GridMarkov:
        return self.coarse if win.level else self.fine

    @staticmethod
    def _at(win: Window, level: int) -> Window:
        win.level = level
        return win

    def fine_cells(self, win: Window) -> int:
        """The fine cells a window covers (its size at full resolution)."""
        n = win.p.size
        return n * self.g * self.f * self.f if win.level else n

    def refine(self, win: Window) -> Window:
        """A coarse window at full resolution: each coarse cell's mass spread evenly over
        its free fine cells (θ bins and x-y cells alike), then pruned."""
        f, g = self.f, self.g
        n, h, w = win.p.shape
        nfree = self.nfree[win.r0:win.r0 + h, win.c0:win.c0 + w]
        share: F32 = win.p * (1.0 / (g * np.maximum(nfree, 1))).astype(np.float32)
        r0, c0 = win.r0 * f, win.c0 * f
        hh, ww = min(h * f, self.H - r0), min(w * f, self.W - c0)
        up = np.broadcast_to(share[:, None, :, None, :, None], (n, g, h, f, w, f))
        p: F32 = up.reshape(n * g, h * f, w * f)[:, :hh, :ww] * self.free[r0:r0 + hh,
                                                                          c0:c0 + ww]
        return self._at(self.fine.prune(Window(p, (win.t0 * g) % self.T, r0, c0)), 0)

    def coarsen(self, win: Window) -> Window:
        """A fine window summed into the coarse cells holding its cells (mass kept)."""
        f, g, Tc = self.f, self.g, self.coarse.T
        n, h, w = win.p.shape
        dt, dr, dc = win.t0 % g, win.r0 % f, win.c0 % f
        nc, hc, wc = -(-(dt + n) // g), -(-(dr + h) // f), -(-(dc + w) // f)
        buf = np.zeros((nc * g, hc * f, wc * f), np.float32)
        buf[dt:dt + n, dr:dr + h, dc:dc + w] = win.p
        p = buf.reshape(nc, g, hc, f, wc, f).sum(axis=(1, 3, 5), dtype=np.float32)
        if nc > Tc:                         # a whole circle not starting on a coarse bin
            p[:nc - Tc] += p[Tc:]
            p = np.ascontiguousarray(p[:Tc])
        return Window(p, win.t0 // g, win.r0 // f, win.c0 // f, level=1)

    # -- priors --------------------------------------------------------------------------
    def uniform(self) -> Window:
        """The uniform belief over the free fine cells, at the coarse level."""
        q = (self.nfree / (self.coarse.T * float(self.nfree.sum()))).astype(np.float32)
        return Window(np.broadcast_to(q, (self.coarse.T,) + q.shape).copy(), 0, 0, 0, level=1)

    def gaussian(self, pose: F64, sigma: F64) -> Window:
        """GridMarkov.gaussian at full resolution, or at the coarse level for a prior whose
        4σ box would be more than a fine window holds."""
        r = int(math.ceil(4 * max(sigma[0], sigma[1]) / self.res)) + 1
        nt = min(int(math.ceil(4 * sigma[2] / self.res_t)) * 2 + 1, self.T)
        if (2 * r + 1) ** 2 * nt <= self.coarsen_cells:
            return self._at(self.fine.gaussian(pose, sigma), 0)
        return self._at(self.coarse.gaussian(pose, sigma), 1)

    # -- updates -------------------------------------------------------------------------
    def predict(self, win: Window, delta: F64) -> Window:
        """GridMarkov.predict at the window's level."""
        return self._at(self._gm(win).predict(win, delta), win.level)

    def use_field(self, sigma_hit: float) -> None:
        """Both levels score in the field of ``sigma_hit`` from now on (`GridMarkov.
        use_field`; the coarse level in its bound of the fine one)."""
        self.fine.use_field(sigma_hit)
        self.coarse.use_field(sigma_hit)

    def _bound(self, sigma_hit: float) -> tuple[F32, float]:
        """The coarse field: at each coarse cell the most any end point in it could score
        in the fine field of ``sigma_hit`` from a pose anywhere in the robot's coarse cell
        (the fine field max-filtered over a coarse cell's width, then max-pooled into the
        coarse cells), so that the coarse belief never scores a pose below the fine one
        (the bound of Cartographer's branch-and-bound search); and the off-map value."""
        self.fine.use_field(sigma_hit)
        f, (H, W) = self.f, (self.H, self.W)
        pad, ll_out, _ = self.fine._fields[sigma_hit]
        p = self.fine.pad
        m = ndimage.maximum_filter(pad[p:p + H, p:p + W], size=f + 1, mode="constant",
                                   cval=ll_out)
        hc, wc = -(-H // f), -(-W // f)
        out = np.full((hc * f, wc * f), ll_out, np.float32)
        out[:H, :W] = m
        return out.reshape(hc, f, wc, f).max(axis=(1, 3)), ll_out

    def perceive(self, win: Window, ex: F64, ey: F64) -> tuple[Window, float]:
        """GridMarkov.perceive at the window's level; the average per-beam likelihood is
        the fine field's at either."""
        if not win.level:
            post, w_avg = self.fine.perceive(win, ex, ey)
            return self._at(post, 0), w_avg
        w_avg = self._fine_beam_likelihood(win, ex, ey)
        post, _ = self.coarse.perceive(win, ex, ey)
        return self._at(post, 1), w_avg

    def _fine_beam_likelihood(self, win: Window, ex: F64, ey: F64) -> float:
        """Σ p(l) p(s|l)^(1/B) / Σ p(l) over a coarse window with p(s|l) the fine field's
        at each coarse cell's centre (the fine cell f//2 in from its corner) and heading,
        on every s-th slice, row and column, s chosen for a sample of about 30000 cells
        (a monitor: a sample will do)."""
        fine, f = self.fine, self.f
        if self._llmon is None:
            # the fine tracking field (whatever σ the levels score in now) with f more cells
            # of pad: the last coarse row's centre may lie past the fine grid
            pad, out, _ = fine._fields[self.cfg.sigma_hit]
            self._llmon = np.pad(pad, f, constant_values=out)
        n, h, w = win.p.shape
        s = max(1, int(math.ceil((win.p.size / 30_000) ** (1 / 3))))
        q = win.p[::s, ::s, ::s]
        m, hq, wq = q.shape
        th = self.coarse.theta[(win.t0 + s * np.arange(m)) % self.coarse.T]
        ox, oy = fine._offsets(th, ex, ey)
        y0 = f + fine.pad + win.r0 * f + f // 2
        x0 = f + fine.pad + win.c0 * f + f // 2
        st = s * f
        acc = np.zeros(q.shape, np.float32)
        live = q.reshape(m, -1).any(axis=1)
        for k in np.nonzero(live)[0]:
            for dx, dy in zip(ox[k].tolist(), oy[k].tolist()):
                acc[k] += self._llmon[y0 + dy:y0 + dy + st * (hq - 1) + 1:st,
                                      x0 + dx:x0 + dx + st * (wq - 1) + 1:st]
        tot = float(q.sum(dtype=np.float64))
        if tot <= 0:
            return 0.0
        return float(np.sum(q * np.exp(acc * np.float32(1.0 / max(ex.size, 1))),
                            dtype=np.float64) / tot)

    def prune(self, win: Window) -> Window:
        """GridMarkov.prune at the window's level; then a coarse window small enough is
        refined, a fine window grown too big coarsened."""
        if win.level:
            out = self._at(self.coarse.prune(win), 1)
            return self.refine(out) if self.fine_cells(out) <= self.refine_cells else out
        out = self._at(self.fine.prune(win), 0)
        return self.coarsen(out) if out.p.size > self.coarsen_cells else out

    def mix_uniform(self, win: Window, share: float) -> Window:
        """share × the uniform belief + (1 − share) × the window, at the coarse level."""
        c = win if win.level else self.coarsen(win)
        full = self.uniform()
        full.p *= np.float32(share)
        n, h, w = c.p.shape
        idx = (c.t0 + np.arange(n)) % self.coarse.T
        full.p[idx, c.r0:c.r0 + h, c.c0:c.c0 + w] += \
            np.float32((1 - share) / c.p.sum(dtype=np.float64)) * c.p
        full.p /= full.p.sum()
        return full

    # -- read-outs -----------------------------------------------------------------------
    def estimate(self, win: Window) -> tuple[F64, F64, F64]:
        """GridMarkov.estimate at the window's level."""
        return self._gm(win).estimate(win)

    @property
    def field(self) -> F32:
        """The fine level's likelihood field (the map's own)."""
        return self.fine.field

    def mode_mass(self, win: Window, pose: F64, radius_m: float = 1.0,
                  radius_rad: float = 0.5) -> float:
        """GridMarkov.mode_mass at the window's level (at level 1, by the coarse cells'
        centres)."""
        return self._gm(win).mode_mass(win, pose, radius_m, radius_rad)

    def marginal_xy(self, win: Window) -> F64:
        """The x-y marginal over the fine grid (H, W); a coarse cell's mass spread evenly
        over its free fine cells."""
        if not win.level:
            return self.fine.marginal_xy(win)
        mc = self.coarse.marginal_xy(win) / np.maximum(self.nfree, 1)
        up = np.repeat(np.repeat(mc, self.f, axis=0), self.f, axis=1)
        return up[:self.H, :self.W] * self.free


#: what run_grid updates: one dense belief, or the two-level pyramid of a big map
Belief = GridMarkov | BeliefPyramid


def make_belief(grid: OccupancyGrid, cfg: GridMarkovConfig, range_max: float) -> Belief:
    """The belief for ``grid``: a GridMarkov while the full-resolution belief holds at most
    ``pyramid_above_cells`` cells, else a BeliefPyramid."""
    h, w = grid.shape
    if h * w * int(round(360.0 / cfg.angular_resolution)) <= cfg.pyramid_above_cells:
        return GridMarkov(grid, cfg, range_max)
    return BeliefPyramid(grid, cfg, range_max)


def run_grid(deltas: F64, ex: F64, ey: F64, range_max: float, grid: OccupancyGrid,
             cfg: GridMarkovConfig, initial: tuple[F64, F64] | None = None,
             snapshot_at: tuple[int, ...] = (), progress: Progress = no_progress
             ) -> FilterResult:
    """Grid Markov localization over S scans: ``deltas`` (S, 3), beam end points ``ex``,
    ``ey`` (S, B) in base_link (NaN: no end point). ``count`` is the cells updated per
    scan."""
    S = len(deltas)
    cc = cfg.convergence
    gm = make_belief(grid, cfg, range_max)
    fitter = MapFit(grid, cc.fit_tolerance, range_max, (0.0, 0.0), cfg.sigma_hit, cfg.z_hit,
                    cfg.z_rand, llf=gm.field)
    win = gm.uniform() if initial is None else gm.gaussian(np.asarray(initial[0], float),
                                                           np.asarray(initial[1], float))
    upd = accumulate_updates(deltas, cfg.update_min_d, cfg.update_min_a)
    res = FilterResult.blank(upd)
    acc = np.zeros(3)
    mon = RecoveryMonitor(cfg.alpha_slow, cfg.alpha_fast, cfg.recovery_ratio)
    evidence = FitMonitor(cc)
    rivals = RivalCheck(fitter, cc)
    odo = np.zeros(3)
    est, cov, sp = gm.estimate(win)             # every run updates at its first scan
    fit = fit_ll = float("nan")
    converged = False
    pending = sorted(snapshot_at)
    t0 = time.perf_counter()
    with progress("grid", S) as tick:
        for k in range(S):
            acc = compose2(acc, deltas[k])
            odo = compose2(odo, deltas[k])
            gm.cells_updated = 0
            if upd[k]:
                if k > 0:
                    win = gm.predict(win, acc)
                acc = np.zeros(3)
                ok = np.isfinite(ex[k]) & np.isfinite(ey[k])
                if ok.any():
                    gm.use_field(cfg.sigma_hit if converged else cfg.sigma_hit_global)
                    try:
                        win, w_avg = gm.perceive(win, ex[k][ok], ey[k][ok])
                    except EmptyBelief:
                        # the belief emptied (the odometry carried all of it off the map:
                        # the robot left what the map shows): start over, globally
                        gm.use_field(cfg.sigma_hit_global)
                        win, w_avg = gm.perceive(gm.uniform(), ex[k][ok], ey[k][ok])
                        res.recoveries.append(k)
                        converged = False
                    mon.update(w_avg)
                est, cov, sp = gm.estimate(win)
                mass = gm.mode_mass(win, est)
                fit, fit_ll = fitter.score_points(est, ex[k], ey[k])
                conc = concentrated(mass, sp, cc, cfg.converged_spread, cfg.converged_heading)
                lost = evidence.update(fitter.known_fit(est, ex[k], ey[k]), conc)
                rivals.push(odo, ex[k], ey[k])
                if lost and not rivals.better(est, evidence.need):
                    lost = False          # the fit fell, but no other pose explains the scans
                converged = (conc and fit >= cc.converged_fit and not evidence.dropped
                             and rivals.unique(est))
                res.mode_mass[k] = mass
                if pending and k >= pending[0]:
                    res.snapshots[k] = gm_snapshot(gm, win)
                    pending = [s for s in pending if s > k]
                share = mon.share() if cc.recovery == "augmented" else (
                    cfg.recovery_share if lost else 0.0)
                if share > 0:
                    win = gm.mix_uniform(win, share)
                    converged = False
                    if lost or not res.recoveries or k - res.recoveries[-1] > 20:
                        res.recoveries.append(k)
                else:
                    win = gm.prune(win)
            else:
                est = compose2(est, deltas[k])
            res.poses[k], res.covariances[k], res.spread[k] = est, cov, sp
            res.fit[k], res.fit_loglik[k] = (fit, fit_ll) if upd[k] else (np.nan, np.nan)
            res.count[k] = gm.cells_updated
            res.converged[k] = converged
            tick(1, cells=int(res.count[k]), spread_m=float(sp[0]),
                 fit=None if not np.isfinite(fit) else round(fit, 2))
    res.work_s = time.perf_counter() - t0
    return res


def gm_snapshot(gm: Belief, win: Window) -> tuple[F64, tuple[int, int]]:
    """The belief's x-y marginal over the whole grid (H, W), for a heat map."""
    return gm.marginal_xy(win), (gm.H, gm.W)
