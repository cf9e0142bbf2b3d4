"""Monte Carlo localization (particle filter) on an occupancy grid.

- Motion: the odometry sample motion model (Thrun, Burgard & Fox, table 5.6), AMCL's
  α1–α4: the relative motion between updates as δrot1, δtrans, δrot2, each perturbed with
  variance α1 δrot1² + α2 δtrans², α3 δtrans² + α4 (δrot1² + δrot2²), α1 δrot2² + α2 δtrans².
- Sensor: the likelihood field (default: log(z_hit exp(−d²/2σ²) + z_rand / z_max) looked up
  for every particle's beam end points at once: AMCL's unnormalised Gaussian, not Thrun's
  z_hit N(d; 0, σ), which has the factor 1/(σ√2π); see `gridmap.log_likelihood_field`) or
  the beam model (expected ranges cast by
  open3d's Embree ray casting against the occupied cells' faces, the four-part mixture of
  z_hit, z_short, z_max, z_rand).
  Beams' log-likelihoods are summed, then scaled by ``likelihood_power`` (< 1 tempers the
  beams' assumed independence).
- Resampling: low variance (systematic); the particle count by KLD-sampling (Fox 2003):
  n = (k−1)/(2ε) · (1 − 2/(9(k−1)) + sqrt(2/(9(k−1))) z)³ for k occupied histogram bins.
- Convergence and recovery (`pipeline.mapfit`): converged when the heaviest cluster of the
  weighted particles holds ``convergence.converged_mass`` of the weight, is tight, and the
  map explains the scan at its mean; until then the particle count stays at least
  ``particles_unconverged``. A recovery (a global start beside the current set) starts
  only when the map stops explaining the scans (``convergence.recovery: evidence``);
  ``augmented`` keeps augmented MCL: w_slow, w_fast follow the average per-beam
  likelihood and a share max(0, 1 − w_fast/w_slow) of the particles is drawn anew.
Everything is vectorised over particles and beams; only the loop over scans is Python.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.stats import norm

from .filters import FilterResult, RecoveryMonitor, accumulate_updates
from .geometry import compose2, wrap_angle
from .gridmap import FreeSpace, OccupancyGrid, field_floor, log_likelihood_field
from .mapfit import ConvergenceConfig, FitMonitor, MapFit, RivalCheck, concentrated
from .progress import Progress, no_progress
from .schema import check_items, check_order, param, require, section

F64 = NDArray[np.float64]


#: the most particles a filter may hold: 20 × the default maximum (AMCL's default is 5000);
#: 1e30 would otherwise pass validation and fail with a MemoryError
MAX_PARTICLES = 2_000_000
#: ... and particles × beams at most (8 × the defaults' 6e6): the sensor models' work arrays
#: hold one value per particle and beam (the beam model's rays 24 bytes each)
MAX_PARTICLE_BEAMS = 50_000_000


@dataclass(frozen=True)
class MclConfig:
    """`loctool localize --method mcl` (particle counts at most MAX_PARTICLES = 2e6 and
    particles × beams at most MAX_PARTICLE_BEAMS = 5e7; particles_min <= particles_max)."""

    model: Literal["likelihood_field", "beam"] = param(
        "likelihood_field", "sensor model: likelihood field (fast, default) or beam model")
    beams: int = param(60, "beams used per scan (evenly spaced, AMCL's max_beams)", min=1,
                       max=4096)
    particles_min: int = param(500, "KLD-sampling's lower bound on the particle count",
                               min=10, max=MAX_PARTICLES)
    particles_max: int = param(100000, "KLD-sampling's upper bound (also the count of a "
                               "global start)", min=10, max=MAX_PARTICLES)
    particles_fixed: int = param(0, "a fixed particle count instead of KLD-sampling; 0: KLD",
                                 min=0, max=MAX_PARTICLES)
    kld_err: float = param(0.05, "KLD-sampling's error bound epsilon", min=0.0,
                           min_exclusive=True)
    kld_z: float = param(0.99, "KLD-sampling's quantile (1 − delta)", min=0.5, max=0.9999)
    kld_bin: tuple[float, float, float] = param((0.5, 0.5, 0.1745), "KLD histogram bin size "
                                                "(x, y, theta)", unit="m, m, rad")
    alpha: tuple[float, float, float, float] = param(
        (0.1, 0.1, 0.1, 0.1), "motion noise α1–α4 (rot from rot, rot from trans, trans from "
        "trans, trans from rot)")
    slip_share: float = param(0.0, "this share of the particles moves with slip_scale "
                              "times the translation noise (an odometry's heavy tail: wheels "
                              "that spin while the robot stands)",
                              min=0.0, max=1.0)
    slip_scale: float = param(4.0, "... the noise's factor for them", min=1.0)
    sigma_hit: float = param(0.08, "likelihood field / beam model hit std", unit="m", min=0.0,
                             min_exclusive=True)
    sigma_hit_global: float = param(0.2, "likelihood field: the hit std until the filter "
                                    "has converged (a global start's particles seldom sit on "
                                    "the true pose's narrow peak, and would lose to poses the "
                                    "map half explains everywhere)", unit="m", min=0.0,
                                    min_exclusive=True)
    z_hit: float = param(0.9, "weight of the hit component", min=0.0, max=1.0)
    z_rand: float = param(0.1, "weight of the uniform component", min=0.0, max=1.0)
    z_short: float = param(0.05, "beam model: weight of unexpected short readings", min=0.0,
                           max=1.0)
    z_max: float = param(0.05, "beam model: weight of max-range readings", min=0.0, max=1.0)
    lambda_short: float = param(0.1, "beam model: rate of the short-reading exponential",
                                unit="1/m", min=0.0, min_exclusive=True)
    likelihood_power: float = param(0.2, "exponent on the scan likelihood (the product over "
                                    "beams overstates their independence)", min=0.0,
                                    min_exclusive=True, max=1.0)
    min_ess: float = param(0.1, "adaptive tempering: the likelihood's exponent is lowered "
                           "below likelihood_power where needed to keep the effective sample "
                           "size at this share of the particles (0: off)", min=0.0, max=1.0)
    update_min_d: float = param(0.1, "translation between filter updates", unit="m",
                                min=0.0)
    update_min_a: float = param(0.1, "rotation between filter updates", unit="rad", min=0.0)
    alpha_slow: float = param(0.01, "augmented MCL (convergence.recovery: augmented): slow "
                              "average's rate (0: no recovery)",
                              min=0.0, max=1.0)
    alpha_fast: float = param(0.1, "augmented MCL: fast average's rate", min=0.0, max=1.0)
    recovery_ratio: float = param(0.7, "augmented MCL's dead band: particles are injected, a "
                                  "share max(0, 1 − w_fast / (ratio · w_slow)), only once the "
                                  "fast average has fallen below this ratio of the slow one",
                                  min=0.0, min_exclusive=True, max=1.0)
    reset_share: float = param(0.3, "an injection share this large restarts global "
                               "localization (all particles drawn anew)", min=0.0, max=1.0)
    initial_sigma: tuple[float, float, float] = param(
        (0.2, 0.2, 0.1), "spread around a given initial pose", unit="m, m, rad")
    map_resolution: float = param(0.05, "a world file or line map is rasterised at this cell "
                                  "size (a map_server map keeps its own)", unit="m",
                                  min=0.005)
    converged_spread: float = param(0.3, "converged when the heaviest cluster's position "
                                    "spread (sqrt of its covariance's trace) is below this",
                                    unit="m", min=0.0, min_exclusive=True)
    converged_heading: float = param(0.15, "... and its heading spread below this",
                                     unit="rad", min=0.0, min_exclusive=True)
    global_candidates: int = param(
        1_000_000, "a global start (and a recovery) draws its particles from this many "
        "uniform candidates weighed by the scan at hand (sensor resetting; 0: uniform)",
        min=0, max=20_000_000)
    global_beams: int = param(12, "... scored on this many of the scan's beams", min=1,
                              max=4096)
    cluster_bin: tuple[float, float, float] = param(
        (2.0, 2.0, 1.5708), "until converged, particles are resampled within clusters of "
        "this cell size, each keeping its mass", unit="m, m, rad")
    cluster_min_particles: int = param(50, "... every cluster not refuted keeps at least this "
                                       "many particles (0: plain resampling)", min=0,
                                       max=100000)
    cluster_drop: float = param(1e-4, "... a cluster lighter than this share of the heaviest "
                                "one is dropped", min=0.0, max=1.0)
    particles_unconverged: int = param(
        20000, "until the filter has converged the particle count stays at least this "
        "(capped by particles_max): no commitment to a mode before the map fits it", min=0,
        max=MAX_PARTICLES)
    convergence: ConvergenceConfig = section(ConvergenceConfig, "map fit, convergence and "
                                             "recovery (the same keys as grid's)")

    def __post_init__(self) -> None:
        check_order(self, "particles_min", "particles_max", strict=False)
        most = max(self.particles_max, self.particles_fixed)
        require(most * self.beams <= MAX_PARTICLE_BEAMS,
                f"{most} particles × {self.beams} beams is more than the {MAX_PARTICLE_BEAMS:.0e} "
                "the sensor model's work arrays are sized for; use fewer particles or beams")
        require(self.particles_fixed == 0 or self.particles_fixed >= 10,
                f"particles_fixed must be 0 (KLD-sampling) or at least 10, got "
                f"{self.particles_fixed}")
        check_items(self, "kld_bin", positive=True)
        check_items(self, "cluster_bin", positive=True)
        check_items(self, "alpha")
        check_items(self, "initial_sigma")
        check_order(self, "alpha_slow", "alpha_fast", strict=False)
        require(self.z_hit + self.z_rand + self.z_short + self.z_max > 0,
                "z_hit + z_rand + z_short + z_max must be > 0 (the likelihood of every scan "
                "would be 0)")


class SensorModel:
    """Scan log-likelihoods for many poses at once, on one grid."""

    def __init__(self, grid: OccupancyGrid, cfg: MclConfig, range_max: float,
                 mount_xy: tuple[float, float] = (0.0, 0.0)):
        self.grid, self.cfg, self.range_max = grid, cfg, float(range_max)
        self.mount = (float(mount_xy[0]), float(mount_xy[1]))
        self.llf = log_likelihood_field(grid, cfg.sigma_hit, cfg.z_hit, cfg.z_rand,
                                        range_max).ravel()
        self.ll_out = field_floor(grid, cfg.sigma_hit, cfg.z_hit, cfg.z_rand, range_max)
        self.h, self.w = grid.shape
        self.inv_res = 1.0 / grid.resolution
        if cfg.model == "beam":
            self.scene = self._build_scene()

    def loglik(self, poses: F64, ang: F64, rng: F64) -> tuple[F64, int]:
        """Σ_b log p(z_b | pose) for poses (N, 3); beams ``ang``, ``rng`` (B,) in base_link.
        Returns (N,) and the number of beams used."""
        if self.mount != (0.0, 0.0):   # the sensor's origin: pose ⊕ (mx, my)
            c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
            mx, my = self.mount
            poses = np.column_stack([poses[:, 0] + c * mx - s * my,
                                     poses[:, 1] + s * mx + c * my, poses[:, 2]])
        if self.cfg.model == "beam":
            return self._beam(poses, ang, rng)
        ok = np.isfinite(rng)
        a, r = ang[ok], rng[ok]
        if a.size == 0:
            return np.zeros(len(poses)), 0
        ex = (r * np.cos(a)).astype(np.float32)
        ey = (r * np.sin(a)).astype(np.float32)
        c = np.cos(poses[:, 2]).astype(np.float32)[:, None]
        s = np.sin(poses[:, 2]).astype(np.float32)[:, None]
        gx = ((poses[:, 0] - self.grid.origin[0]) * self.inv_res).astype(np.float32)[:, None]
        gy = ((poses[:, 1] - self.grid.origin[1]) * self.inv_res).astype(np.float32)[:, None]
        col = np.floor(gx + (c * ex - s * ey) * self.inv_res).astype(np.int32)
        row = np.floor(gy + (s * ex + c * ey) * self.inv_res).astype(np.int32)
        return self._lookup(row, col).sum(axis=1, dtype=np.float64), int(a.size)

    def _lookup(self, row, col):
        inside = (row >= 0) & (row < self.h) & (col >= 0) & (col < self.w)
        flat = np.where(inside, row * self.w + col, 0)
        return np.where(inside, self.llf[flat], self.ll_out)

    def _build_scene(self):
        """The occupied cells' sides towards non-occupied ones as vertical quads in an
        open3d (Embree) ray-casting scene: each beam's expected range is one ray cast."""
        import open3d as o3d  # lazily: it needs libusb and takes a second to import

        occ = self.grid.occupied
        res, (x0, y0, _) = self.grid.resolution, self.grid.origin
        pad = np.pad(occ, 1, constant_values=False)
        quads = []
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = pad[1 + dr:1 + dr + occ.shape[0], 1 + dc:1 + dc + occ.shape[1]]
            r, c = np.nonzero(occ & ~nb)
            # the face through the cell's centre (where the surface is, on average, and
            # where the likelihood field measures from), spanning the whole cell
            if dc:
                x = x0 + (c + 0.5) * res
                a = np.column_stack([x, y0 + r * res])
                b = np.column_stack([x, y0 + (r + 1) * res])
            else:
                y = y0 + (r + 0.5) * res
                a = np.column_stack([x0 + c * res, y])
                b = np.column_stack([x0 + (c + 1) * res, y])
            quads.append(np.hstack([a, b]))
        q = np.concatenate(quads).astype(np.float32)
        n = len(q)
        V = np.empty((4 * n, 3), np.float32)
        V[0::4, :2], V[1::4, :2], V[2::4, :2], V[3::4, :2] = q[:, :2], q[:, 2:], q[:, 2:], q[:, :2]
        V[0::4, 2] = V[1::4, 2] = -1.0
        V[2::4, 2] = V[3::4, 2] = 1.0
        base = 4 * np.arange(n, dtype=np.uint32)[:, None]
        T = np.concatenate([base + np.array([0, 1, 2], np.uint32),
                            base + np.array([0, 2, 3], np.uint32)])
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(T))  # type: ignore[call-overload]
        return scene, o3d

    def expected_ranges(self, poses: F64, ang: F64) -> NDArray[np.float32]:
        """Ranges (N, B) along each beam to the first occupied cell's face (open3d's
        Embree ray casting), ``range_max`` where nothing is hit."""
        N, B = len(poses), ang.size
        a = (poses[:, 2:3] + ang[None, :]).ravel()
        return self.cast(np.repeat(poses[:, 0], B), np.repeat(poses[:, 1], B), a).reshape(N, B)

    def cast(self, x: F64, y: F64, a: F64) -> NDArray[np.float32]:
        """Ranges of rays (M,) from (x, y) at world angles ``a`` to the first occupied
        cell's face, ``range_max`` where nothing is hit."""
        scene, o3d = self.scene
        rays = np.zeros((a.size, 6), np.float32)
        rays[:, 0], rays[:, 1] = x, y
        rays[:, 3], rays[:, 4] = np.cos(a), np.sin(a)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return np.minimum(t, np.float32(self.range_max))

    def _beam(self, poses: F64, ang: F64, rng: F64) -> tuple[F64, int]:
        cfg = self.cfg
        ok = ~np.isnan(rng)
        a, z = ang[ok], np.where(np.isinf(rng[ok]), self.range_max, rng[ok])
        if a.size == 0:
            return np.zeros(len(poses)), 0
        zs = self.expected_ranges(poses, a)
        zz = z.astype(np.float32)[None, :]
        p = cfg.z_hit * np.exp(-0.5 * ((zz - zs) / cfg.sigma_hit) ** 2) / (
            cfg.sigma_hit * np.sqrt(2 * np.pi))
        p = p + np.where(zz < zs, cfg.z_short * cfg.lambda_short
                         * np.exp(-cfg.lambda_short * zz), 0.0)
        p = p + np.where(zz >= self.range_max - 1e-6, cfg.z_max, 0.0)
        p = p + cfg.z_rand / self.range_max
        return np.log(p).sum(axis=1, dtype=np.float64), int(a.size)


def tempered_weights(w: F64, ll: F64, power: float, min_ess: float) -> F64:
    """w · p(z|x)^β normalised, β = ``power`` or the largest β below it for which the
    effective sample size 1/Σw² stays ≥ ``min_ess`` · N (adaptive tempering, found by
    bisection)."""
    lw0 = np.log(np.maximum(w, 1e-300))
    d = ll - ll.max()

    def weights(beta: float) -> F64:
        lw = lw0 + beta * d
        e = np.exp(lw - lw.max())
        return e / e.sum()

    out = weights(power)
    target = min_ess * len(w)
    if min_ess <= 0 or 1.0 / np.sum(out ** 2) >= target:
        return out
    lo, hi = 0.0, power
    for _ in range(25):
        mid = 0.5 * (lo + hi)
        if 1.0 / np.sum(weights(mid) ** 2) >= target:
            lo = mid
        else:
            hi = mid
    return weights(lo)


def kld_count(k: NDArray[np.int64] | int, err: float, z_quantile: float) -> NDArray[np.float64]:
    """Fox's KLD bound on the number of samples for ``k`` occupied bins."""
    k = np.maximum(np.asarray(k, float), 2.0)
    zq = norm.ppf(z_quantile)
    a = 2.0 / (9.0 * (k - 1.0))
    return (k - 1.0) / (2.0 * err) * (1.0 - a + np.sqrt(a) * zq) ** 3


def low_variance(weights: F64, n: int, rng: np.random.Generator) -> NDArray[np.int64]:
    """Systematic resampling: n indices, one uniform draw (Thrun et al., table 4.4)."""
    c = np.cumsum(weights)
    c /= c[-1]
    u = (rng.random() + np.arange(n)) / n
    return np.minimum(np.searchsorted(c, u, side="right"), len(weights) - 1)


def odometry_decomposition(delta: F64) -> tuple[float, float, float]:
    """A relative motion (dx, dy, dθ) as δrot1, δtrans, δrot2 (backwards: δtrans < 0)."""
    dx, dy, dth = delta
    trans = float(np.hypot(dx, dy))
    rot1 = float(np.arctan2(dy, dx)) if trans > 1e-6 else 0.0
    if abs(wrap_angle(rot1)) > np.pi / 2 and trans > 1e-6:   # driving backwards
        rot1 = float(wrap_angle(rot1 - np.pi))
        trans = -trans
    return rot1, trans, float(wrap_angle(dth - rot1))


def sample_motion(p: F64, delta: F64, alpha: tuple[float, float, float, float],
                  rng: np.random.Generator, slip: tuple[float, float] = (0.0, 1.0)) -> F64:
    """The odometry sample motion model for every particle at once; ``slip`` (share,
    scale): that share of the particles, drawn at random, with the translation noise's
    standard deviation that many times larger (the heavy tail of a real odometry's error:
    wheels that spin while the robot stands, a push)."""
    rot1, trans, rot2 = odometry_decomposition(delta)
    a1, a2, a3, a4 = alpha
    n = len(p)
    s1 = np.sqrt(a1 * rot1 ** 2 + a2 * trans ** 2)
    st = np.sqrt(a3 * trans ** 2 + a4 * (rot1 ** 2 + rot2 ** 2))
    s2 = np.sqrt(a1 * rot2 ** 2 + a2 * trans ** 2)
    share, scale = slip
    k = np.where(rng.random(n) < share, scale, 1.0) if share > 0 else 1.0
    r1 = rot1 + s1 * rng.standard_normal(n)
    tr = trans + k * st * rng.standard_normal(n)
    r2 = rot2 + s2 * rng.standard_normal(n)
    out = np.empty_like(p)
    h = p[:, 2] + r1
    out[:, 0] = p[:, 0] + tr * np.cos(h)
    out[:, 1] = p[:, 1] + tr * np.sin(h)
    out[:, 2] = wrap_angle(h + r2)
    return out


def _bin_key(b: NDArray[np.int64]) -> NDArray[np.int64]:
    """One integer per row of bin indices (n, k), distinct for distinct rows and in their
    lexicographic order: each column shifted to start at 0, packed by the spans of the
    columns after it (a fixed multiplier lets rows collide once a column spans more)."""
    # np.unique(b, axis=0) finds the same rows 10× slower (2.8 against 0.24 ms for 5,000
    # draws; KLD-sampling draws up to particles_max each resampling)
    b = b - b.min(axis=0)
    key = b[:, 0].copy()
    for c in range(1, b.shape[1]):
        key = key * (int(b[:, c].max()) + 1) + b[:, c]
    return key


def weighted_estimate(p: F64, w: F64) -> tuple[F64, F64, F64]:
    """Mean of the heaviest cluster (particles within 1 m and 0.5 rad of the heaviest
    0.5 m × 0.5 m × 30° bin's mean), its covariance, and the overall spread."""
    return weighted_mode(p, w)[:3]


def weighted_mode(p: F64, w: F64) -> tuple[F64, F64, F64, float]:
    """:func:`weighted_estimate` and the share of the weight its cluster holds."""
    w = w / w.sum()
    key = _bin_key(np.floor(np.column_stack([p[:, 0] / 0.5, p[:, 1] / 0.5,
                                             (p[:, 2] + np.pi) / 0.5236])).astype(np.int64))
    _, inv = np.unique(key, return_inverse=True)
    best = np.argmax(np.bincount(inv, weights=w))
    m = inv == best
    seed = _mean(p[m], w[m])
    d = np.hypot(p[:, 0] - seed[0], p[:, 1] - seed[1])
    m = (d < 1.0) & (np.abs(wrap_angle(p[:, 2] - seed[2])) < 0.5)
    mean = _mean(p[m], w[m])
    cov = _cov(p[m], w[m], mean)
    allm = _mean(p, w)
    allc = _cov(p, w, allm)
    spread = np.array([np.sqrt(allc[0, 0] + allc[1, 1]), np.sqrt(allc[2, 2])])
    return mean, cov, spread, float(w[m].sum())


def _mean(p: F64, w: F64) -> F64:
    w = w / w.sum()
    return np.array([w @ p[:, 0], w @ p[:, 1],
                     np.arctan2(w @ np.sin(p[:, 2]), w @ np.cos(p[:, 2]))])


def _cov(p: F64, w: F64, mean: F64) -> F64:
    w = w / w.sum()
    d = p - mean
    d[:, 2] = wrap_angle(d[:, 2])
    return (d * w[:, None]).T @ d


def run_mcl(deltas: F64, ang: F64, rng_: F64, range_max: float, grid: OccupancyGrid,
            cfg: MclConfig, rng: np.random.Generator, initial: tuple[F64, F64] | None = None,
            mount_xy: tuple[float, float] = (0.0, 0.0), snapshot_at: tuple[int, ...] = (),
            progress: Progress = no_progress) -> FilterResult:
    """MCL over S scans: ``deltas`` (S, 3) odometry between scans (row 0 zero), ``ang``,
    ``rng_`` (S, B) the selected beams (angles in base_link, from the sensor at
    ``mount_xy``). ``initial`` (pose, sigmas) or None: global localization."""
    S = len(deltas)
    cc = cfg.convergence
    sensor = SensorModel(grid, cfg, range_max, mount_xy)
    wide = (SensorModel(grid, replace(cfg, sigma_hit=cfg.sigma_hit_global), range_max, mount_xy)
            if cfg.model == "likelihood_field" and cfg.sigma_hit_global != cfg.sigma_hit
            else sensor)
    fitter = MapFit(grid, cc.fit_tolerance, range_max, mount_xy, cfg.sigma_hit, cfg.z_hit,
                    cfg.z_rand, llf=sensor.llf.reshape(grid.shape))
    free = FreeSpace(grid)
    if initial is None:
        p = informed_sample(free, wide, cfg.particles_fixed or cfg.particles_max, ang[0],
                            rng_[0], cfg, rng)
    else:
        n0 = cfg.particles_fixed or max(cfg.particles_min, min(cfg.particles_max, 2000))
        mu, sig = np.asarray(initial[0], float), np.asarray(initial[1], float)
        p = mu + rng.standard_normal((n0, 3)) * sig
        p[:, 2] = wrap_angle(p[:, 2])
    w = np.full(len(p), 1.0 / len(p))
    fresh = np.zeros(len(p), bool)
    upd = accumulate_updates(deltas, cfg.update_min_d, cfg.update_min_a)
    res = FilterResult.blank(upd)
    poses, spread, covs, count, conv = (res.poses, res.spread, res.covariances, res.count,
                                        res.converged)
    acc = np.zeros(3)
    mon = RecoveryMonitor(cfg.alpha_slow, cfg.alpha_fast, cfg.recovery_ratio)
    evidence = FitMonitor(cc)
    rivals = RivalCheck(fitter, cc, seed=int(rng.integers(2**31)))
    odo = np.zeros(3)
    est, cov, sp, mass = weighted_mode(p, w)    # every run updates at its first scan
    fit = fit_ll = float("nan")
    converged = False
    pending = sorted(snapshot_at)
    t0 = time.perf_counter()
    with progress("mcl", S) as tick:
        for k in range(S):
            acc = compose2(acc, deltas[k])
            odo = compose2(odo, deltas[k])
            if upd[k]:
                p = sample_motion(p, acc, cfg.alpha, rng, (cfg.slip_share, cfg.slip_scale))
                acc = np.zeros(3)
                ll, nb = (sensor if converged else wide).loglik(p, ang[k], rng_[k])
                if nb:
                    # the average per-beam likelihood, weighted by the prior weights
                    # over the particles carried on from the last update: the freshly injected
                    # ones would hold the average down and keep the injection going
                    q = np.where(fresh, 0.0, w)
                    if q.sum() > 0:
                        mon.update(float(np.exp(ll / nb) @ q) / float(q.sum()))
                    w = tempered_weights(w, ll, cfg.likelihood_power, cfg.min_ess)
                est, cov, sp, mass = weighted_mode(p, w)
                ex, ey = fitter.end_points(ang[k], rng_[k])
                fit, fit_ll = fitter.score_points(est, ex, ey)
                mode_sp = np.sqrt([cov[0, 0] + cov[1, 1], cov[2, 2]])
                conc = concentrated(mass, mode_sp, cc, cfg.converged_spread,
                                    cfg.converged_heading)
                lost = evidence.update(fitter.known_fit(est, ex, ey), conc)
                rivals.push(odo, ex, ey)
                if lost and not rivals.better(est, evidence.need):
                    lost = False          # the fit fell, but no other pose explains the scans
                converged = (conc and fit >= cc.converged_fit and not evidence.dropped
                             and rivals.unique(est))
                if pending and k >= pending[0]:
                    res.snapshots[k] = (p.copy(), w.copy())
                    pending = [s for s in pending if s > k]
                # resample: count by KLD (no fewer than particles_unconverged before the
                # filter has converged), share injected by augmented MCL
                n = _kld_size(p, w, cfg, rng) if not cfg.particles_fixed else cfg.particles_fixed
                if not converged and not cfg.particles_fixed:
                    n = max(n, min(cfg.particles_unconverged, cfg.particles_max))
                n_new = 0
                if cc.recovery == "augmented":
                    p_inject = mon.share()
                    # augmented MCL's share of random particles, drawn at the density of a
                    # global start (a share of a tracking set's few hundred would rarely land
                    # near the truth)
                    n_new = int(round(p_inject * cfg.particles_max))
                    if p_inject >= cfg.reset_share:      # plainly lost: start over, globally
                        n, n_new = 0, cfg.particles_max
                        mon.slow = mon.fast = 0.0
                elif lost:
                    # the map stopped explaining the scans: a global start beside the
                    # current hypothesis (kept, should the drop have been passing)
                    n_new = cfg.particles_max
                    converged = False
                clustered = bool(n and cfg.cluster_min_particles and not converged)
                if n == 0:
                    p, w = p[:0], w[:0]
                elif clustered:
                    # until converged, every hypothesis the evidence has not refuted keeps
                    # particles: resampled within its cluster, carrying its mass
                    idx, w = cluster_resample(p, w, n, cfg, rng)
                    p = p[idx]
                else:
                    p = p[low_variance(w, n, rng)]
                    w = np.full(n, 1.0 / n)
                n = len(p)
                fresh = np.zeros(n + n_new, bool)
                fresh[n:] = True
                if n_new:
                    p = np.concatenate([p, informed_sample(free, wide, n_new, ang[k],
                                                           rng_[k], cfg, rng)])
                    w = np.concatenate([w * n / (n + n_new), np.full(n_new, 1.0 / (n + n_new))])
                    if lost or not res.recoveries or k - res.recoveries[-1] > 20:
                        res.recoveries.append(k)
                w = w / w.sum() if clustered else np.full(len(p), 1.0 / len(p))
                res.mode_mass[k] = mass
            else:
                est = compose2(est, deltas[k])
                res.mode_mass[k] = np.nan
            poses[k], covs[k], spread[k] = est, cov, sp
            res.fit[k], res.fit_loglik[k] = (fit, fit_ll) if upd[k] else (np.nan, np.nan)
            count[k] = len(p)
            conv[k] = converged
            tick(1, particles=len(p), spread_m=float(sp[0]),
                 fit=None if not np.isfinite(fit) else round(fit, 2))
    res.work_s = time.perf_counter() - t0
    return res


def informed_sample(free: FreeSpace, sensor: SensorModel, n: int, ang: F64, rng_: F64,
                    cfg: MclConfig, rng: np.random.Generator) -> F64:
    """``n`` poses for a global start drawn where the scan at hand fits (sensor resetting,
    Lenser & Veloso 2000; the proposal of Thrun et al.'s Mixture MCL): ``global_candidates``
    uniform poses over the free space are weighed by ``global_beams`` of the scan's beams,
    tempered so that the weights' effective sample size is at least ``n``, and ``n`` of them
    drawn (low variance) and jittered within a cell. Without candidates or beams: uniform."""
    m = cfg.global_candidates
    ok = np.flatnonzero(np.isfinite(rng_))
    if m <= n or ok.size == 0:
        return free.sample(n, rng)
    sel = ok[np.linspace(0, ok.size - 1, min(cfg.global_beams, ok.size)).round().astype(int)]
    cand = free.sample(m, rng)
    ll = np.concatenate([sensor.loglik(cand[i:i + 250_000], ang[sel], rng_[sel])[0]
                         for i in range(0, m, 250_000)])
    w = tempered_weights(np.full(m, 1.0 / m), ll, cfg.likelihood_power, min(1.0, 2.0 * n / m))
    out = cand[low_variance(w, n, rng)]
    # repeated candidates spread anew over their own (free) cell and a little in heading
    res, (ox, oy, _) = free.grid.resolution, free.grid.origin
    cell = np.floor((out[:, :2] - [ox, oy]) / res)
    out[:, :2] = [ox, oy] + (cell + rng.random((n, 2))) * res
    out[:, 2] = wrap_angle(out[:, 2] + rng.normal(0.0, 0.01, n))
    return out


def cluster_resample(p: F64, w: F64, n: int, cfg: MclConfig, rng: np.random.Generator
                     ) -> tuple[NDArray[np.int64], F64]:
    """Resampling that keeps every live hypothesis (clustered particle filtering, Milstein
    et al. 2002): particles grouped by ``cluster_bin`` cells; a cluster whose mass is below
    ``cluster_drop`` × the heaviest one's is dropped (the evidence refuted it); each other
    cluster c of mass W_c draws max(cluster_min_particles, round(n · W_c)) particles
    systematically from its own, each weighted W_c / count. Returns the indices and the
    new weights (summing to 1): the clusters' masses are those before resampling."""
    w = w / w.sum()
    key = _bin_key(np.floor(p / np.asarray(cfg.cluster_bin)).astype(np.int64))
    _, inv = np.unique(key, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    cl = inv[order]
    W = np.bincount(cl, weights=w[order])
    live = W >= cfg.cluster_drop * W.max()
    floor = min(cfg.cluster_min_particles, max(1, cfg.particles_max // (2 * int(live.sum()))))
    counts = np.where(live, np.maximum(np.round(n * W / W[live].sum()), floor), 0).astype(
        np.int64)
    cw = np.cumsum(w[order])
    before = np.concatenate([[0.0], cw[:-1]])
    start = np.searchsorted(cl, np.arange(len(W)))           # each cluster's first particle
    end = np.append(start[1:], len(cl))
    c = np.repeat(np.arange(len(W)), counts)
    j = np.arange(c.size) - np.repeat(np.cumsum(counts) - counts, counts)
    u = (rng.random(len(W))[c] + j) / counts[c]
    pos = before[start[c]] + u * W[c]
    i = np.clip(np.searchsorted(cw, pos, side="right"), start[c], end[c] - 1)
    Wl = W / W[live].sum()
    return order[i], Wl[c] / counts[c]


def _kld_size(p: F64, w: F64, cfg: MclConfig, rng: np.random.Generator) -> int:
    """KLD-sampling's particle count: draw from the weighted set in random order, count the
    histogram bins the first n draws occupy, stop at the first n ≥ bound(k(n))."""
    for m in (min(cfg.particles_max, 8 * max(len(p), cfg.particles_min)), cfg.particles_max):
        n = _kld_prefix(p, w, cfg, rng, m)
        if n < m or m == cfg.particles_max:
            return int(min(max(n, cfg.particles_min), cfg.particles_max))
    return cfg.particles_max


def _kld_prefix(p: F64, w: F64, cfg: MclConfig, rng: np.random.Generator, nmax: int) -> int:
    """The KLD stopping point within ``nmax`` draws (``nmax`` if not reached)."""
    draw = rng.choice(len(p), size=nmax, p=w)
    q = p[draw]
    b = np.floor(q / np.asarray(cfg.kld_bin)).astype(np.int64)
    _, first = np.unique(_bin_key(b), return_index=True)
    is_first = np.zeros(nmax, bool)
    is_first[first] = True
    k_n = np.cumsum(is_first)
    n = np.arange(1, nmax + 1)
    ok = n >= kld_count(k_n, cfg.kld_err, cfg.kld_z)
    return int(np.argmax(ok)) + 1 if ok.any() else nmax
