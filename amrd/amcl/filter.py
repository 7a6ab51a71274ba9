"""Adaptive Monte Carlo localization (seed §2.3 Fig. 2.10; Thrun, Burgard, Fox ch. 8; Fox 2003).

``ParticleFilter`` owns the particle set and runs the compiled kernels: odometry motion model,
likelihood-field weighting, KLD-sampling systematic resampling with random-particle injection,
and the cluster estimate. ``Amcl`` is the localizer on top: it gates filter updates on the
odometry motion (update_min_d / update_min_a), tracks the recovery averages w_slow / w_fast,
applies the resample interval and selective resampling, and turns the estimate into the
``map -> odom`` correction.

Pure numerics: arrays in, arrays and dataclasses out; no bus, no clock, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time

import numpy as np

from ..config.amcl import AmclConfig
from ..geometry import compose, inverse, wrap_angle
from ..maps.grid import OCCUPIED_PCT, OccupancyGrid
from . import kernels as K
from .field import LikelihoodField, log_pz

Pose2 = tuple[float, float, float]

# Below this translation the direction of travel is not taken from the step itself (ROS and
# Nav2 amcl's 1 cm): a held robot's scan-matcher odometry jitters by millimetres in any direction,
# and at 1 mm that direction became rot1 (up to +-pi/2 off the heading), whose noise (alpha1,
# 0.45 rad a radian) spread the heading 0.7 rad an update; with every scan updating a robot that
# is not localized, the heading std of a robot held at a hospital corridor crossing grew to 2 rad.
_MIN_TRANS_FOR_HEADING_M = 0.01


class AmclError(ValueError):
    """Bad input to the localizer (malformed pose, covariance, scan, map)."""


def odometry_increment(p0: Pose2, p1: Pose2) -> tuple[float, float, float]:
    """(rot1, trans, rot2) of the odometry motion model between two odometry poses. A step
    shorter than ``_MIN_TRANS_FOR_HEADING_M`` goes along the heading, forward or backward by the
    sign of its component along it (a differential drive moves no other way; rot1 0 or pi)."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    trans = math.hypot(dx, dy)
    if trans >= _MIN_TRANS_FOR_HEADING_M:
        rot1 = wrap_angle(math.atan2(dy, dx) - p0[2])
    else:
        rot1 = 0.0 if dx * math.cos(p0[2]) + dy * math.sin(p0[2]) >= 0.0 else math.pi
    rot2 = wrap_angle(p1[2] - p0[2] - rot1)
    return rot1, trans, rot2


def motion_noise(rot1: float, trans: float, rot2: float,
                 alphas: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Standard deviations of (rot1, trans, rot2) from alpha1..alpha4 (variance form, PR table 5.6).

    A rotation of nearly pi (driving backwards) is as small a turn as a rotation near 0, so the
    noise uses the smaller of the two (ROS amcl does the same). Neither counts as more turn than
    the whole step's heading change: a differential drive turns by that and no more (an arc is
    rot1 = rot2 = half of it), and a rot1 beyond it is the odometry's sideways error (a scan
    matcher's centimetre jitter beside people, slip), not a turn whose alpha1 noise (0.45 rad a
    radian) would spread the heading by up to 0.7 rad an update at a standstill.
    """
    a1, a2, a3, a4 = alphas
    turn = abs(wrap_angle(rot1 + rot2))
    r1 = min(abs(rot1), abs(wrap_angle(rot1 - math.pi)), turn)
    r2 = min(abs(rot2), abs(wrap_angle(rot2 - math.pi)), turn)
    t2, r1s, r2s = trans * trans, r1 * r1, r2 * r2
    sd_rot1 = math.sqrt(a1 * r1s + a2 * t2)
    sd_trans = math.sqrt(a3 * t2 + a4 * (r1s + r2s))
    sd_rot2 = math.sqrt(a1 * r2s + a2 * t2)
    return sd_rot1, sd_trans, sd_rot2


def odom_step_covariance(p0: Pose2, cov0: np.ndarray, p1: Pose2, cov1: np.ndarray) -> np.ndarray | None:
    """The translation covariance (2x2, m^2, in the frame of ``p0``) of the odometry's step from
    ``p0`` to ``p1``, from the two poses' accumulated covariances (3x3, the odometry's frame):
    ``cov1`` is ``cov0`` carried along the step (the compounding's Jacobian) plus the step's own,
    so the step's is their difference. None when it is not finite; a negative part (the
    odometry restarted its accumulation) counts as none."""
    c0 = np.asarray(cov0, dtype=np.float64).reshape(3, 3)
    c1 = np.asarray(cov1, dtype=np.float64).reshape(3, 3)
    jac = np.array([[1.0, 0.0, p0[1] - p1[1]], [0.0, 1.0, p1[0] - p0[0]], [0.0, 0.0, 1.0]])
    q = (c1 - jac @ c0 @ jac.T)[:2, :2]
    if not np.all(np.isfinite(q)):
        return None
    ct, st = math.cos(p0[2]), math.sin(p0[2])
    rot = np.array([[ct, -st], [st, ct]])
    return rot.T @ (0.5 * (q + q.T)) @ rot


def excess_noise_factor(step_cov: np.ndarray, rot1: float, trans: float,
                        sd: tuple[float, float, float]) -> tuple[float, float, float]:
    """The lower Cholesky factor (l00, l10, l11) of what the odometry's own translation
    covariance of a step (2x2, the robot's frame at the step's start) has beyond the motion
    model's (``sd`` from ``motion_noise``: ``sd_trans`` along the travel at ``rot1``,
    ``trans * sd_rot1`` across it), direction by direction (the positive part of the
    difference's eigenvalues); zeros where the model already covers it. The model's alphas
    are the odometry's generic noise; where the odometry says it knows less (a scan matcher held
    along a corridor its scan did not constrain, a wheel's persisting scale error), its own
    figure counts."""
    q = np.asarray(step_cov, dtype=np.float64)
    if q.shape != (2, 2) or not np.all(np.isfinite(q)):
        return 0.0, 0.0, 0.0
    ca, sa = math.cos(rot1), math.sin(rot1)
    u = np.array([[ca, -sa], [sa, ca]])
    model = u @ np.diag([sd[1] ** 2, (trans * sd[0]) ** 2]) @ u.T
    w, v = np.linalg.eigh(0.5 * (q + q.T) - model)
    if w[-1] <= 0.0:
        return 0.0, 0.0, 0.0
    p = (v * np.maximum(w, 0.0)) @ v.T
    # the positive part is often of rank one (one unconstrained direction), which
    # np.linalg.cholesky refuses: the 2x2 factor written out takes a singular one too
    l00 = math.sqrt(max(p[0, 0], 0.0))
    if l00 <= 0.0:
        return 0.0, 0.0, math.sqrt(max(p[1, 1], 0.0))
    l10 = p[0, 1] / l00
    return l00, l10, math.sqrt(max(p[1, 1] - l10 * l10, 0.0))


def _candidate_beams(ranges, bearings, point_poses, c: AmclConfig):
    """At most 2 x ``laser_max_beams`` valid beams, evenly spread (with their point poses): the
    short-reading test casts a ray per beam, so it looks at the candidates ``beam_endpoints``
    will choose from, not at the whole scan (720-1600 rays of up to 25 m)."""
    r = np.asarray(ranges, dtype=np.float64).ravel()
    b = np.asarray(bearings, dtype=np.float64).ravel()
    if r.shape != b.shape or (point_poses is not None and np.shape(point_poses) != (r.size, 3)):
        return ranges, bearings, point_poses  # beam_endpoints names the problem
    ok = np.isfinite(r) & np.isfinite(b) & (r >= c.laser_min_range_m) & (r < c.laser_max_range_m)
    idx = np.flatnonzero(ok)
    if idx.size > 2 * c.laser_max_beams:
        idx = idx[np.round(np.linspace(0, idx.size - 1, 2 * c.laser_max_beams)).astype(np.int64)]
    return r[idx], b[idx], (None if point_poses is None else np.asarray(point_poses)[idx])


def _major_std_m(cov: np.ndarray) -> float:
    """The position standard deviation along the covariance's major axis (m)."""
    c = np.asarray(cov, dtype=np.float64)[:2, :2]
    return math.sqrt(max(0.0, float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1])))


def _map_caster(grid: OccupancyGrid):
    """A ray caster on the map's occupied cells (ROS occupied_thresh), or None for a rotated map."""
    from ..sim.raycast import RayCaster  # the one grid ray caster (pure numerics)

    if grid.origin[2] != 0.0:
        return None
    return RayCaster(grid, occupied_threshold=OCCUPIED_PCT)


def beam_endpoints(ranges: np.ndarray, bearings: np.ndarray, *, range_min: float, range_max: float,
                   max_beams: int, mount: Pose2, point_poses: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Endpoints in base_link of at most ``max_beams`` valid beams, evenly spread over the scan.

    Beams that are not finite or outside [range_min, range_max) are dropped first, so the chosen
    beams are all usable (ROS amcl picks every k-th beam and then skips the invalid ones).
    ``point_poses`` (N, 3), optional: where base_link was when each point was measured, relative
    to base_link at the scan stamp (de-skewing: a 10 Hz revolution while turning at 1 rad/s
    smears the scan by 0.1 rad, metres at the far wall).
    """
    r = np.asarray(ranges, dtype=np.float64).ravel()
    b = np.asarray(bearings, dtype=np.float64).ravel()
    if r.shape != b.shape:
        raise AmclError(f"scan: {r.size} ranges but {b.size} bearings")
    if point_poses is not None and np.shape(point_poses) != (r.size, 3):
        raise AmclError(f"scan: point_poses must be ({r.size}, 3), got {np.shape(point_poses)}")
    ok = np.isfinite(r) & np.isfinite(b) & (r >= range_min) & (r < range_max)
    idx = np.flatnonzero(ok)
    if idx.size > max_beams:
        idx = idx[np.round(np.linspace(0, idx.size - 1, max_beams)).astype(np.int64)]
    rr, bb = r[idx], b[idx]
    mx, my, mt = mount
    px, py = mx + rr * np.cos(bb + mt), my + rr * np.sin(bb + mt)
    if point_poses is not None:
        pp = np.asarray(point_poses, dtype=np.float64)[idx]
        if not np.all(np.isfinite(pp)):
            raise AmclError("scan: point_poses must be finite")
        c, s = np.cos(pp[:, 2]), np.sin(pp[:, 2])
        px, py = pp[:, 0] + c * px - s * py, pp[:, 1] + s * px + c * py
    return np.ascontiguousarray(px), np.ascontiguousarray(py)


#: the weighing kernel's beam scales when every beam has laser_sigma_hit_m (its per-cell table)
_NO_SCALE = np.empty(0)


def _table_size(n: int) -> int:
    return 1 << max(4, int(math.ceil(math.log2(2 * max(n, 1)))))


def _validate_cov(cov) -> np.ndarray:
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (3, 3):
        raise AmclError(f"covariance must be 3x3, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise AmclError("covariance must be finite")
    if not np.allclose(c, c.T, atol=1e-9):
        raise AmclError("covariance must be symmetric")
    if np.min(np.linalg.eigvalsh(c)) < -1e-12:
        raise AmclError("covariance must be positive semi-definite")
    return c


class ParticleFilter:
    """The particle set and the kernels that act on it."""

    def __init__(self, field: LikelihoodField, config: AmclConfig, *, seed: int | None = None) -> None:
        """``config``: the ``amcl`` section, whose validators are the one check of its values."""
        self.field = field
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.n = 0
        self.capacity = 0
        self.poses = np.zeros((0, 3))
        self.weights = np.zeros(0)
        self._alloc(config.max_particles)
        # the histogram tables only ever hold <= max_particles entries (clusters, KLD draws)
        self._buf = np.empty((config.max_particles, 3))
        self._rough_noise = np.zeros((config.max_particles, 3), dtype=np.float32)
        self._keys = np.full(_table_size(config.max_particles), -1, dtype=np.int64)
        self._vals = np.zeros(self._keys.shape[0], dtype=np.int64)
        self._bins = np.zeros((config.max_particles, 3), dtype=np.int64)
        self._label = np.zeros(config.max_particles, dtype=np.int64)
        self._inv_bxy = 1.0 / config.kld_bin_xy_m
        self._n_th = max(1, int(math.ceil(2.0 * math.pi / config.kld_bin_theta_rad)))
        self._inv_bth = self._n_th / (2.0 * math.pi)
        self._kld_z = statistics.NormalDist().inv_cdf(config.kld_z)

    def _alloc(self, cap: int) -> None:
        """(Re)size the per-particle arrays, keeping the current particles. A dense global spread
        grows them (about 100 bytes a particle); the first resampling shrinks them back."""
        poses, weights = self.poses[: self.n], self.weights[: self.n]
        self.capacity = cap
        self.poses = np.zeros((cap, 3))
        self.weights = np.zeros(cap)
        self.poses[: self.n] = poses
        self.weights[: self.n] = weights
        self._scratch = np.empty((cap, 2))
        self._noise = np.empty((cap, 3), dtype=np.float32)
        self._noise_xy = np.empty((cap, 2), dtype=np.float32)
        self._rough_sd = np.zeros((cap, 3))

    @property
    def dense(self) -> bool:
        """A global spread larger than max_particles, not yet resampled: too many particles to
        cluster (and no cluster to speak of); the next update resamples it first."""
        return self.n > self.config.max_particles

    def global_particle_count(self) -> int:
        c = self.config
        area = self.field.n_free * self.field.grid.resolution ** 2
        return int(min(max(round(c.global_localization_particles_per_m2 * area), c.max_particles),
                       c.global_localization_max_particles))

    # --- initialisation ---------------------------------------------------------------------
    def set_gaussian(self, mean: Pose2, cov: np.ndarray, n: int | None = None) -> None:
        """Draw n particles (default max_particles) from N(mean, cov)."""
        n = self.config.max_particles if n is None else int(n)
        c = _validate_cov(cov)
        # eigen-decomposition instead of Cholesky: accepts a singular (e.g. exact heading) cov
        vals, vecs = np.linalg.eigh(c)
        draw = self.rng.standard_normal((n, 3)) * np.sqrt(np.clip(vals, 0.0, None))
        p = draw @ vecs.T + np.asarray(mean, dtype=np.float64)
        p[:, 2] = np.mod(p[:, 2] + np.pi, 2 * np.pi) - np.pi
        self._set(p)

    def set_uniform(self, n: int | None = None) -> None:
        """Spread n particles over the free space (default: global_localization_particles_per_m2
        of free area, within [max_particles, global_localization_max_particles])."""
        f = self.field
        if f.n_free == 0:
            raise AmclError("the map has no free cell to spread particles over")
        n = self.global_particle_count() if n is None else int(n)
        self._set(f.random_free_poses(self.rng, n))

    def _set(self, p: np.ndarray) -> None:
        n = p.shape[0]
        limit = max(self.config.max_particles, self.config.global_localization_max_particles)
        if not 1 <= n <= limit:
            raise AmclError(f"particle count {n} outside [1, {limit}]")
        self.n = 0
        if n > self.capacity or (n <= self.config.max_particles < self.capacity):
            self._alloc(max(n, self.config.max_particles))
        self.poses[:n] = p
        self.weights[:n] = 1.0 / n
        self.n = n

    # --- the three steps --------------------------------------------------------------------
    def predict(self, rot1: float, trans: float, rot2: float, odom_step_cov: np.ndarray | None = None) -> None:
        """Move every particle by the increment with the motion model's noise; ``odom_step_cov``
        (2x2, m^2, the robot's frame at the step's start): the odometry's own covariance of the
        step's translation, of which what exceeds the model's along any direction is added (a
        scan matcher's odometry along a corridor its scan did not constrain)."""
        c = self.config
        sd = motion_noise(rot1, trans, rot2, (c.odom_alpha1, c.odom_alpha2, c.odom_alpha3, c.odom_alpha4))
        noise = self._noise[: self.n]
        if any(sd):
            self.rng.standard_normal(out=noise, dtype=np.float32)  # float32: half the generator cost
        else:
            noise[:] = 0.0
        l00 = l10 = l11 = 0.0
        if odom_step_cov is not None:
            l00, l10, l11 = excess_noise_factor(odom_step_cov, rot1, trans, sd)
            if l00 or l10 or l11:
                self.rng.standard_normal(out=self._noise_xy[: self.n], dtype=np.float32)
        K.sample_motion(self.poses, self.n, rot1, trans, rot2, sd[0], sd[1], sd[2], self._noise, l00, l10, l11,
                        self._noise_xy)

    def diffuse(self, sd_xy: float, sd_theta: float) -> None:
        """Spread every particle by independent Gaussian noise (x, y: ``sd_xy``; heading:
        ``sd_theta``): the motion is unknown within those bounds (an odometry jump)."""
        n = self.n
        p = self.poses[:n]
        p[:, :2] += self.rng.normal(0.0, sd_xy, (n, 2))
        p[:, 2] = np.mod(p[:, 2] + self.rng.normal(0.0, sd_theta, n) + np.pi, 2 * np.pi) - np.pi

    def beams_to_keep(self, ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
        """Nav2's beam skipping: a boolean mask of the beams at least ``laser_beam_skip_threshold``
        of the particles agree on (endpoint within ``laser_beam_skip_distance_m`` of a mapped
        obstacle); all beams when more than ``laser_beam_skip_error_threshold`` would go."""
        c = self.config
        f = self.field
        nb = int(ex.shape[0])
        stride = max(1, -(-self.n // c.laser_beam_skip_max_particles))
        counts = np.empty(nb, dtype=np.int64)
        agree = float(log_pz(c.laser_beam_skip_distance_m, f.config))
        m = K.beam_agreement(self.poses, self.n, stride, ex, ey, nb, f.log_pz, f.origin_x, f.origin_y,
                             f.cos_yaw, f.sin_yaw, f.inv_res, agree, counts)
        keep = counts >= c.laser_beam_skip_threshold * m
        if nb and (nb - int(keep.sum())) > c.laser_beam_skip_error_threshold * nb:
            keep[:] = True
        return keep

    def _weigh(self, poses: np.ndarray, weights: np.ndarray, n: int, ex: np.ndarray, ey: np.ndarray,
               min_n_eff: float, scratch: np.ndarray, scale: np.ndarray | None) -> tuple[float, float, float]:
        """The weighing kernel on the field's tables; ``scale``: the beams' own hit sigmas
        (``LikelihoodField.beam_scales``), None or empty: every beam by laser_sigma_hit_m."""
        f = self.field
        if scale is None or scale.shape[0] == 0:
            scale = _NO_SCALE
        elif scale.shape != ex.shape:
            raise AmclError(f"beam scales: {scale.shape[0]} for {ex.shape[0]} beams")
        lt, sq, beta = K.weigh_particles(
            poses, weights, n, ex, ey, ex.shape[0], f.log_pz, f.free, f.origin_x, f.origin_y, f.cos_yaw,
            f.sin_yaw, f.inv_res, f.log_pz_outside, self.config.nonfree_log_penalty, min_n_eff, scratch,
            f.distance, f.max_dist, f.log_pz_u, scale)
        return float(lt), float(sq), float(beta)

    def weigh(self, ex: np.ndarray, ey: np.ndarray, scale: np.ndarray | None = None) -> tuple[float, float, float]:
        """Measurement update with beam endpoints in base_link (``scale``: see ``_weigh``).

        Returns (log sum w p(z|x), N_eff, tempering exponent beta)."""
        # of at most max_particles: a dense global spread keeps its best few hundred hypotheses
        min_n_eff = self.config.tempering_min_n_eff_fraction * min(self.n, self.config.max_particles)
        log_total, sq, beta = self._weigh(self.poses, self.weights, self.n, ex, ey, min_n_eff, self._scratch, scale)
        return log_total, 1.0 / sq, beta

    def pose_log_likelihood(self, pose, ex: np.ndarray, ey: np.ndarray, scale: np.ndarray | None = None) -> float:
        """log p(z | pose) of the beam endpoints from one pose (the laser model of ``weigh``,
        standing in a wall included), leaving the particle set alone."""
        one = np.array([[float(pose[0]), float(pose[1]), float(pose[2])]])
        return self._weigh(one, np.ones(1), 1, ex, ey, 0.0, np.empty((1, 2)), scale)[0]

    def best_fit_near(self, x: float, y: float, radius_m: float) -> float:
        """The highest log p(z | particle) of the last ``weigh`` among the particles within
        ``radius_m`` of (x, y), -inf when there is none: how well the cloud there explains the
        scan, its motion noise allowed for (a pose moved by a lagging odometry alone may not)."""
        n = self.n
        p = self.poses[:n]
        # a particle that had no weight was not weighed (its log-likelihood slot holds 0)
        near = ((p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2 <= radius_m * radius_m) & (self._scratch[:n, 1] > -np.inf)
        return float(np.max(self._scratch[:n, 0][near])) if near.any() else -math.inf

    def best_fit_near_on(self, x: float, y: float, radius_m: float, ex: np.ndarray, ey: np.ndarray,
                         scale: np.ndarray | None = None) -> float:
        """The highest log p(z | particle) on the beam endpoints ``ex, ey`` (base_link) among the
        particles with weight within ``radius_m`` of (x, y), -inf when there is none; the
        particle set and its weights stay as they are."""
        n = self.n
        p = self.poses[:n]
        near = ((p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2 <= radius_m * radius_m) & (self.weights[:n] > 0.0)
        m = int(near.sum())
        if m == 0:
            return -math.inf
        scratch = np.empty((m, 2))
        self._weigh(np.ascontiguousarray(p[near]), np.ones(m), m, ex, ey, 0.0, scratch, scale)
        return float(np.max(scratch[:, 0]))

    def resample(self, p_random: float) -> int:
        """KLD resampling; call ``estimate()`` first (it computes the roughening spreads)."""
        c = self.config
        f = self.field
        n_max = c.max_particles
        if p_random > 0.0 and f.n_free > 0:
            rand_u = self.rng.random(n_max)
            rand_cell = self.rng.integers(0, f.n_free, n_max)
            rand_jit = self.rng.random((n_max, 3))
        else:
            p_random = 0.0
            rand_u = np.empty(0)
            rand_cell = np.empty(0, dtype=np.int64)
            rand_jit = np.empty((0, 3))
        rough = c.roughening_k > 0.0
        rough_noise = self._rough_noise
        if rough:
            self.rng.standard_normal(out=rough_noise, dtype=np.float32)
        if rough and self.dense:
            # one uniform spread: Gordon's jitter from the whole set (estimate() skips dense sets)
            p = self.poses[: self.n]
            r = min(1.0, float(np.hypot(np.mean(np.cos(p[:, 2])), np.mean(np.sin(p[:, 2])))))
            sd_t = min(math.pi, math.sqrt(-2.0 * math.log(r))) if r > 1e-12 else math.pi
            f_k = c.roughening_k * math.sqrt(12.0) * self.n ** (-1.0 / 3.0)
            self._rough_sd[: self.n] = f_k * np.array([np.std(p[:, 0]), np.std(p[:, 1]), sd_t])
        u1, u2 = self.rng.random(2)
        self._keys.fill(-1)
        m = K.kld_resample(
            self.poses, self.weights, self.n, c.min_particles, n_max, u1, u2, p_random,
            rand_u, rand_cell, rand_jit, f.free_idx, f.grid.width, f.grid.resolution,
            f.origin_x, f.origin_y, f.cos_yaw, f.sin_yaw, rough, self._rough_sd, rough_noise,
            self._inv_bxy, self._inv_bth, self._n_th, c.kld_err, self._kld_z,
            self._keys, self._buf, self.poses)
        self.n = int(m)
        self.weights[: self.n] = 1.0 / self.n
        if self.capacity > n_max:
            self._alloc(n_max)  # release the dense spread's memory
        return self.n

    def estimate(self) -> tuple[np.ndarray, np.ndarray, int, float]:
        """(mean, covariance 3x3, number of clusters, weight of the chosen cluster).

        Also computes the per-particle roughening spreads the next ``resample`` uses."""
        if self.dense:
            raise AmclError("a dense global spread has no estimate before its first resampling")
        mean = np.zeros(3)
        cov = np.zeros((3, 3))
        self._keys.fill(-1)
        ncl, w = K.cluster_estimate(self.poses, self.weights, self.n, self._inv_bxy, self._inv_bth,
                                    self._n_th, self._keys, self._vals, self._bins, self._label, mean, cov,
                                    self.config.roughening_k, self._rough_sd)
        return mean, cov, int(ncl), float(w)

    def cluster_at(self, x: float, y: float, radius_m: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(mean, covariance, weight) of the cluster of the particle nearest (x, y), from the
        labels of the last ``estimate()``; None when no particle is within ``radius_m``."""
        n = self.n
        if n == 0 or self.dense:
            return None
        p = self.poses[:n]
        d2 = (p[:, 0] - x) ** 2 + (p[:, 1] - y) ** 2
        i = int(np.argmin(d2))
        if d2[i] > radius_m * radius_m:
            return None
        mean = np.zeros(3)
        cov = np.zeros((3, 3))
        total = K.cluster_mean_cov(self.poses, self.weights, n, self._label, self._label[i], mean, cov)
        if not total > 0.0:
            return None
        return mean, cov, float(total)

    def particles(self) -> tuple[np.ndarray, np.ndarray]:
        return self.poses[: self.n], self.weights[: self.n]


@dataclasses.dataclass
class UpdateResult:
    pose: Pose2  # base_link in map
    covariance: np.ndarray  # 3x3 over (x, y, theta)
    map_odom: Pose2  # T_map_odom with compose(map_odom, odom_pose) == pose
    odom_pose: Pose2  # the odometry pose the scan was associated with
    particles: int
    n_eff: float
    beams: int
    resampled: bool
    clusters: int
    w_slow: float
    w_fast: float
    p_random: float
    beta: float  # likelihood tempering exponent of this update (1: none)
    duration_s: float
    localized: bool
    beams_skipped: int = 0  # beams left out by beam skipping (laser_beam_skip)
    readings_short: int = 0  # readings left out as much shorter than the map predicts
    odom_jump: bool = False  # the odometry increment was faster than the robot can move (odom_jump_check)
    # the heaviest cluster lay farther than global_jump_distance_m from the tracked pose: "held"
    # (the tracked cluster stayed the estimate), "taken" (the estimate jumped), "dismissed" (a far
    # majority against a tracked pose that still fits: the cloud was placed back at the tracked pose),
    # "relocalized" (the tracked pose itself was lost, kidnapped_min_loss_per_beam: a global spread)
    jump: str = ""
    jump_m: float = 0.0  # how far the heaviest cluster lay from the tracked pose (m)
    jump_weight: float = 0.0  # the heaviest cluster's share of the weight
    # log p(z | far cluster's mean) - log p(z | tracked pose), per beam: how much worse the tracked
    # pose explains this scan than the far cluster does (nats a beam; 0 when no jump was in question)
    tracked_loss: float = 0.0


class Amcl:
    """The localizer: gating, recovery averages, resampling policy, the map -> odom correction."""

    def __init__(self, config: AmclConfig, laser_mount: Pose2 = (0.0, 0.0, 0.0), *, seed: int | None = None,
                 max_speed: tuple[float, float] | None = None) -> None:
        """``max_speed``: the robot's top (linear m/s, angular rad/s) speeds, for the odometry jump
        check (``odom_jump_check``; None: no check)."""
        self.config = config
        self.mount = (float(laser_mount[0]), float(laser_mount[1]), float(laser_mount[2]))
        self.max_speed = max_speed
        self.last_stamp: float | None = None
        self.odom_jumps = 0
        self.jumps_held = 0
        self.jumps_taken = 0
        self.jumps_dismissed = 0  # far majorities against a tracked pose that still fit (global_jump_min_loss_per_beam)
        self.relocalizations = 0  # global relocalizations of a lost tracked pose (kidnapped_min_loss_per_beam)
        self._seed_seq = np.random.SeedSequence(seed)
        self.field: LikelihoodField | None = None
        self.pf: ParticleFilter | None = None
        self.last_odom: Pose2 | None = None
        self._last_odom_cov: np.ndarray | None = None  # the odometry's accumulated covariance at last_odom
        self.force_update = True
        self.w_slow = 0.0
        self.w_fast = 0.0
        self.updates = 0
        self.map_odom: Pose2 = (0.0, 0.0, 0.0)
        self.last_result: UpdateResult | None = None
        self._estimated = False
        self.field_build_s = 0.0
        self._caster = None  # ray caster on the map, for the short-reading rejection
        self._prior_cov = np.eye(3)  # the covariance of the last given initial pose
        self._converging = False  # from a given initial pose until first localized
        # a far cluster that holds the weight (global_jump_*): where it is relative to the tracked
        # pose, and for how many updates in a row it has
        self._contender: Pose2 | None = None
        self._contender_updates = 0
        self._tracked_cov = np.eye(3)  # the last estimate's covariance from no contention
        # localized once since the last initial pose or global localization: from then on the
        # estimate is a tracked pose the jump rule holds on to, however wide the cloud grows
        # along a corridor
        self._tracking = False
        self._lost_updates = 0  # updates in a row the tracked pose failed (kidnapped_min_loss_per_beam)

    # --- map and initialisation ------------------------------------------------------------
    def build_field(self, grid: OccupancyGrid) -> LikelihoodField:
        """The likelihood field of a map for this configuration (pure, may run in a thread)."""
        return LikelihoodField(grid, self.config)

    def set_map(self, grid: OccupancyGrid, field: LikelihoodField | None = None) -> None:
        """Use a new map: rebuild the likelihood field (unless given, built by ``build_field``);
        the first map also places the particles (initial pose or global localization)."""
        if field is None:
            t0 = time.perf_counter()
            field = self.build_field(grid)
            self.field_build_s = time.perf_counter() - t0
        elif field.grid is not grid:
            raise AmclError("the likelihood field was built for another map")
        self.field = field
        if self.pf is None:
            self.pf = ParticleFilter(field, self.config, seed=self._seed_seq.spawn(1)[0].generate_state(1)[0])
            if self.config.global_localization_at_start:
                self.global_localization()
            else:
                ip = self.config.initial_pose
                self.set_initial_pose((ip.x_m, ip.y_m, ip.theta_rad),
                                      np.diag([ip.sigma_xy_m ** 2, ip.sigma_xy_m ** 2, ip.sigma_theta_rad ** 2]))
        else:
            self.pf.field = field
            self.force_update = True

    def reject_short_readings(self, odom_pose: Pose2, ranges: np.ndarray, bearings: np.ndarray) -> tuple[np.ndarray, int]:
        """The ranges with the readings much shorter than the map predicts set to NaN (dropped by
        ``beam_endpoints``), and their count. The prediction: for each beam the shortest of the
        rays cast in the map from the poses the estimate holds likely (``_short_readings``): a
        reading is short only when none of them explains it as the map. A map the caster cannot
        take (rotated origin) or too many short readings: unchanged."""
        short = self._short_mask(odom_pose, ranges, bearings)
        n = 0 if short is None else int(short.sum())
        if short is None or n == 0 or n > self.config.laser_short_reading_max_fraction * short.size:
            return ranges, 0
        return np.where(short, np.nan, np.asarray(ranges, dtype=np.float64).ravel()), n

    def _short_mask(self, odom_pose: Pose2, ranges: np.ndarray, bearings: np.ndarray) -> np.ndarray | None:
        """Which readings are much shorter than the map predicts (``_short_readings``); None when
        the map's caster cannot take the map (rotated origin) or the scan is malformed or empty."""
        r = np.asarray(ranges, dtype=np.float64).ravel()
        b = np.asarray(bearings, dtype=np.float64).ravel()
        assert self.field is not None  # set_map() came first
        if self._caster is None or self._caster.grid is not self.field.grid:
            self._caster = _map_caster(self.field.grid)
        if self._caster is None or r.shape != b.shape or r.size == 0:
            return None
        return self._short_readings(odom_pose, b, r)

    def _unobstructed_fit(self, tracked: Pose2, short_mask: np.ndarray, cand) -> float | None:
        """The log-likelihood per beam of the best particle within ``global_jump_distance_m`` of
        the tracked pose on the readings ``cand`` (ranges, bearings, point poses) that are not
        short of the map's prediction from it (``short_mask``). A person, a cart, a crowd round
        the robot only ever shortens a reading; a reading that reaches the mapped wall, or passes
        where the tracked pose puts one, no one in the way can have made, so only those can
        refute the tracked pose. None when fewer than ``kidnapped_min_beams`` of them are left (a
        robot walled in by people: no evidence either way)."""
        c = self.config
        pf = self.pf
        assert pf is not None
        r, b, pp = cand
        kx, ky = beam_endpoints(np.where(short_mask, np.nan, np.asarray(r, dtype=np.float64)), b,
                                range_min=c.laser_min_range_m, range_max=c.laser_max_range_m,
                                max_beams=c.laser_max_beams, mount=self.mount, point_poses=pp)
        if kx.shape[0] < c.kidnapped_min_beams:
            return None
        return pf.best_fit_near_on(tracked[0], tracked[1], c.global_jump_distance_m, kx, ky,
                                   pf.field.beam_scales(tracked, kx, ky)) / int(kx.shape[0])

    def _fits(self, fit_per_beam: float) -> bool:
        """A tracked pose's fit (nats a beam) within ``kidnapped_min_loss_per_beam`` of the
        filter's long-term one (ln w_slow)."""
        return fit_per_beam >= math.log(self.w_slow) - self.config.kidnapped_min_loss_per_beam

    def _rejection_cov(self) -> np.ndarray:
        """The covariance the short-reading rejection goes by: the latest estimate's, before the
        first one the given initial pose's."""
        return self.last_result.covariance if self.last_result is not None else self._prior_cov

    def _short(self, ranges: np.ndarray, expected: np.ndarray) -> np.ndarray:
        """Which readings are much shorter than the expected ranges (inf: nothing within range).
        Where the map puts nothing within the laser's range, any return comes from something it
        does not hold (a person in an open hall), so it is measured against the range itself."""
        c = self.config
        expected = np.minimum(expected, c.laser_max_range_m)
        return ranges < expected - c.laser_short_reading_margin_m - 0.01 * c.laser_short_reading_margin_pct * expected

    def _short_readings(self, odom_pose: Pose2, bearings: np.ndarray, ranges: np.ndarray) -> np.ndarray:
        """Which readings are short (``_short``) of the shortest range the map gives, per bearing,
        from the laser at any of the poses the
        estimate holds likely: the last estimate moved to ``odom_pose`` by the odometry, and
        that pose plus and minus ``laser_short_reading_sigmas`` standard deviations along each
        principal axis of the last estimate's covariance (before the first estimate: the
        predicted pose alone). Poses from the estimate, not particles drawn from the cloud: the
        recovery's random particles would make every reading explainable. The six other poses
        are cast only for the readings that are short from the estimate itself (a shorter
        prediction can only make fewer readings short): people are a few beams of a scan, and
        casting every beam from seven poses cost 4 ms an update on the hospital floor."""
        c = self.config
        assert self._caster is not None
        mean = compose(self.map_odom, odom_pose)
        expected = self._caster.scan(compose(mean, self.mount), bearings, c.laser_max_range_m)
        short = self._short(ranges, expected)
        if self.last_result is None or c.laser_short_reading_sigmas <= 0.0:
            return short
        cand = np.flatnonzero(short)
        if cand.size == 0:
            return short
        cov = self.last_result.covariance
        vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
        poses = []
        for lam, v in zip(np.sqrt(np.clip(vals, 0.0, None)) * c.laser_short_reading_sigmas, vecs.T, strict=True):
            for sign in (1.0, -1.0):
                d = sign * lam * v  # in the map frame: x, y, heading
                poses.append(compose((mean[0] + d[0], mean[1] + d[1], mean[2] + d[2]), self.mount))
        p = np.asarray(poses)
        b = bearings[cand]
        rays = self._caster.cast(np.repeat(p[:, 0], b.size), np.repeat(p[:, 1], b.size),
                                 (p[:, 2:3] + b[None, :]).ravel(), c.laser_max_range_m)
        short[cand] = self._short(ranges[cand], np.minimum(expected[cand], rays.reshape(p.shape[0], b.size).min(axis=0)))
        return short

    def _need_map(self) -> ParticleFilter:
        if self.pf is None:
            raise AmclError("no map yet")
        return self.pf

    def set_initial_pose(self, pose: Pose2, cov: np.ndarray) -> None:
        pf = self._need_map()
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise AmclError(f"initial pose must be three finite numbers, got {pose!r}")
        pf.set_gaussian((float(pose[0]), float(pose[1]), wrap_angle(float(pose[2]))), cov)
        self._reset_filter_state()
        # a given pose and its covariance: the short-reading rejection trusts them until the
        # cloud is localized (``update``)
        self._prior_cov = np.array(cov, dtype=np.float64).reshape(3, 3)
        self._converging = True

    def global_localization(self) -> None:
        self._need_map().set_uniform()
        self._reset_filter_state()
        self._converging = False

    def odom_jump(self, odom_pose: Pose2, stamp: float | None) -> tuple[float, float] | None:
        """When the increment from the last update's odometry pose to ``odom_pose`` is faster than
        the robot can move (``odom_jump_check``): the bounds (m, rad) of what it could have done
        meanwhile; else None."""
        c = self.config
        if (not c.odom_jump_check or self.max_speed is None or stamp is None or self.last_stamp is None
                or self.last_odom is None):
            return None
        dt = max(0.0, stamp - self.last_stamp)
        d = compose(inverse(self.last_odom), odom_pose)
        reach_m = self.max_speed[0] * dt + c.odom_jump_margin_m
        reach_rad = min(math.pi, self.max_speed[1] * dt + c.odom_jump_margin_rad)
        if math.hypot(d[0], d[1]) <= reach_m and abs(wrap_angle(d[2])) <= reach_rad:
            return None
        return reach_m, reach_rad

    def _reset_filter_state(self) -> None:
        self.w_slow = self.w_fast = 0.0
        self.last_result = None  # a new belief: nothing tracked to hold on to, nothing to reject by
        self._contender, self._contender_updates = None, 0
        self._tracking = False
        self._lost_updates = 0
        self.force_update = True
        if self.last_odom is not None and not self.pf.dense:  # type: ignore[union-attr]
            mean, _, _, _ = self.pf.estimate()  # type: ignore[union-attr]
            self.map_odom = compose(tuple(mean), inverse(self.last_odom))

    def _count_contender(self, far_mean, tracked: Pose2, strong: bool) -> None:
        """Count the updates in a row in which a far cluster held the weight (``strong``) at the
        same place: its mean, relative to the tracked pose (both move with the odometry), within
        ``global_jump_distance_m`` of the last update's; another place starts the count again."""
        rel = compose(inverse(tracked), (float(far_mean[0]), float(far_mean[1]), float(far_mean[2])))
        if not strong:
            self._contender, self._contender_updates = None, 0
            return
        same = (self._contender is not None
                and math.hypot(rel[0] - self._contender[0], rel[1] - self._contender[1]) <= self.config.global_jump_distance_m)
        self._contender_updates = self._contender_updates + 1 if same else 1
        self._contender = rel

    # --- the filter step --------------------------------------------------------------------
    def needs_update(self, odom_pose: Pose2) -> bool:
        if self.force_update or self.last_odom is None:
            return True
        if (self.config.update_while_not_localized and self.last_result is not None
                and not self.is_localized(self.last_result.covariance)):
            return True
        d = compose(inverse(self.last_odom), odom_pose)
        return math.hypot(d[0], d[1]) > self.config.update_min_d_m or abs(d[2]) > self.config.update_min_a_rad

    def update(self, odom_pose: Pose2, ranges: np.ndarray, bearings: np.ndarray,
               point_poses: np.ndarray | None = None, stamp: float | None = None,
               odom_cov: np.ndarray | None = None) -> UpdateResult | None:
        """One scan with the odometry pose of its stamp; None when the robot has not moved enough.
        ``point_poses``: optional de-skewing motion, see ``beam_endpoints``. ``stamp`` (s): the
        scan's, for the odometry jump check. ``odom_cov``: the odometry pose's accumulated
        covariance (3x3, the odometry's frame, as the scan matcher publishes it); with
        ``odom_use_covariance`` the step's part of it beyond the motion model spreads the
        particles (``odom_step_covariance``)."""
        pf = self._need_map()
        if len(odom_pose) != 3 or not all(math.isfinite(float(v)) for v in odom_pose):
            raise AmclError(f"odometry pose must be three finite numbers, got {odom_pose!r}")
        odom_pose = (float(odom_pose[0]), float(odom_pose[1]), float(odom_pose[2]))
        if not self.needs_update(odom_pose):
            return None
        c = self.config
        t0 = time.perf_counter()
        jump = self.odom_jump(odom_pose, stamp)
        odom_jumped = jump is not None
        if jump is not None:
            # the robot is where the last update put it, give or take what it could do meanwhile:
            # the correction takes the jump in, so that compose(map_odom, odom_pose) is unchanged
            self.map_odom = compose(compose(self.map_odom, self.last_odom), inverse(odom_pose))  # type: ignore[arg-type]
            self.last_odom = odom_pose
            self.odom_jumps += 1
        # where the last estimate is now by the odometry: the tracked pose a jump is measured from
        tracked = compose(self.map_odom, odom_pose)
        short = 0
        recovery = c.recovery_alpha_slow > 0.0 and c.recovery_alpha_fast > 0.0
        check_lost = recovery and self._tracking and self.w_slow > 0.0 and not pf.dense
        if jump is not None:
            pf.diffuse(0.5 * jump[0], 0.5 * jump[1])
            self._converging = True  # placed where the last update put it, spread by what the robot could do
        elif self.last_odom is not None:
            step_cov = None
            if c.odom_use_covariance and odom_cov is not None and self._last_odom_cov is not None:
                step_cov = odom_step_covariance(self.last_odom, self._last_odom_cov, odom_pose, odom_cov)
            pf.predict(*odometry_increment(self.last_odom, odom_pose), step_cov)
        # The short-reading rejection's prediction spans the estimate's own uncertainty (the
        # shortest range any likely pose predicts), so it also serves while the cloud converges
        # from a given initial pose and when people make it wobble past "localized": people in
        # front of the walls dragged it 0.18 m (five people, seed room) when this waited for
        # "localized". The covariance decides, not N_eff (a sharp likelihood makes N_eff small on a
        # well-placed cloud). A cloud spread wider than laser_short_reading_max_std_m since it left
        # a given pose, or more than laser_short_reading_max_fraction of the readings short, may be
        # a wrong cloud (a kidnapping), and every reading must vote, or those that back the true
        # pose would be left out; while tracking, the readings no person could have made decide
        # (``_unobstructed_fit``): a tracked pose that still fits them is not wrong, whatever
        # stands in front of the walls.
        reject_on = c.laser_short_reading_rejection and not pf.dense
        plain = reject_on and (self._converging or _major_std_m(self._rejection_cov()) <= c.laser_short_reading_max_std_m)
        cand, short_mask, free_fit = None, None, None
        if reject_on or check_lost:
            cand = _candidate_beams(ranges, bearings, point_poses, c)
            short_mask = self._short_mask(odom_pose, cand[0], cand[1])
        n_short = 0 if short_mask is None else int(short_mask.sum())
        few = short_mask is not None and n_short <= c.laser_short_reading_max_fraction * short_mask.size
        if n_short and check_lost and not (plain and few):
            free_fit = self._unobstructed_fit(tracked, short_mask, cand)  # type: ignore[arg-type]
        apply = reject_on and n_short > 0 and ((plain and few) or (free_fit is not None and self._fits(free_fit)))
        if plain or apply:
            assert cand is not None
            ranges, bearings, point_poses = cand
            if apply:
                assert short_mask is not None
                ranges, short = np.where(short_mask, np.nan, np.asarray(ranges, dtype=np.float64)), n_short
        ex, ey = beam_endpoints(ranges, bearings, range_min=c.laser_min_range_m, range_max=c.laser_max_range_m,
                                max_beams=c.laser_max_beams, mount=self.mount, point_poses=point_poses)
        self.last_odom = odom_pose
        self._last_odom_cov = None if odom_cov is None else np.array(odom_cov, dtype=np.float64).reshape(3, 3)
        self.last_stamp = stamp
        self.force_update = False
        skipped = 0
        if c.laser_beam_skip and ex.shape[0] and not pf.dense:
            keep = pf.beams_to_keep(ex, ey)
            skipped = int(ex.shape[0] - keep.sum())
            if skipped:
                ex, ey = np.ascontiguousarray(ex[keep]), np.ascontiguousarray(ey[keep])
        nb = int(ex.shape[0])
        beta = 1.0
        # each beam's own hit sigma (laser_sigma_hit_range_pct), its incidence seen from the
        # tracked pose; empty: every beam has laser_sigma_hit_m
        scale = pf.field.beam_scales(tracked, ex, ey)
        if nb == 0:  # nothing to weigh: the weights (and N_eff) stay as they were
            n_eff = 1.0 / float(np.sum(pf.weights[: pf.n] ** 2))
        else:
            log_total, n_eff, beta = pf.weigh(ex, ey, scale)
            if math.isfinite(log_total):
                w_avg = math.exp(log_total / nb)  # per-beam geometric mean: independent of nb
                if self.w_slow == 0.0:
                    self.w_slow = w_avg
                else:
                    self.w_slow += c.recovery_alpha_slow * (w_avg - self.w_slow)
                if self.w_fast == 0.0:
                    self.w_fast = w_avg
                else:
                    self.w_fast += c.recovery_alpha_fast * (w_avg - self.w_fast)
        self.updates += 1
        # a tracked pose that itself no longer explains the scans is lost (a kidnapped robot): its
        # fit, against what the filter has seen long-term, is the evidence, whatever the far
        # clusters injection found meanwhile (in a room with look-alike walls the first one found
        # takes the cloud, and the true place, never sampled close enough, cannot win it back)
        lost = False
        if check_lost and nb:
            # judged on the readings no person could have made: the update's own likelihoods when it
            # weighed no short reading, else the fit on the others (None: too few of them, no
            # evidence either way)
            fit = (free_fit if n_short and not apply
                   else pf.best_fit_near(tracked[0], tracked[1], c.global_jump_distance_m) / nb)
            if fit is not None:
                self._lost_updates = 0 if self._fits(fit) else self._lost_updates + 1
            lost = self._lost_updates >= c.kidnapped_min_updates
        p_random = 0.0
        if recovery and self.w_slow > 0.0:
            p_random = min(c.recovery_max_random_fraction, max(0.0, 1.0 - self.w_fast / self.w_slow))
        resampled = False
        cluster_jump, jump_m, jump_w, tracked_loss, reseeded = "", 0.0, 0.0, 0.0, False
        if pf.dense:  # a global spread: resample it down to [min, max] first, then estimate
            pf.resample(0.0)
            resampled = True
            mean, cov, ncl, _ = pf.estimate()
        else:
            # the estimate comes from the weighted set (lower variance than after resampling)
            mean, cov, ncl, jump_w = pf.estimate()
            jump_m = math.hypot(float(mean[0]) - tracked[0], float(mean[1]) - tracked[1])
            if jump_m > c.global_jump_distance_m and self.last_result is not None and self._tracking:
                # a far cluster outweighs the tracked one. On a repetitive floor a look-alike
                # corridor fits the scan as well as the true one, and an injected particle there
                # can take the weight by resampling drift alone: a far cluster scoring a little
                # higher is no evidence against the tracked pose. Only a tracked pose that no
                # longer explains the scan (its likelihood per beam global_jump_min_loss_per_beam
                # below the far cluster's) is given up: for the far cluster once it has held a
                # clear majority for global_jump_min_updates updates in a row at the same place
                # (the pose untrusted meanwhile), at once when no particle is left near the tracked
                # pose (a kidnapped robot). A far majority against a tracked pose that still fits
                # is dismissed: the cloud is placed back at the tracked pose.
                here = pf.cluster_at(tracked[0], tracked[1], c.global_jump_distance_m)
                at = tracked if here is None else here[0]
                need = c.global_jump_min_loss_per_beam
                if nb:
                    # the evidence for the jump is what the scan says about the displacement
                    # between the two places, not about the clusters' headings: the far cluster's
                    # pose carried back to the tracked place is the tracked pose too (a heading
                    # 0.05 rad off costs 0.4 nats a beam on the long beams along a corridor's walls)
                    at_fit = pf.pose_log_likelihood(at, ex, ey, scale)
                    back = (float(at[0]), float(at[1]), float(mean[2]))
                    tracked_loss = (pf.pose_log_likelihood(mean, ex, ey, scale)
                                    - max(at_fit, pf.pose_log_likelihood(back, ex, ey, scale))) / nb
                    # a jump along a direction the scan hardly constrains (a corridor: sliding the
                    # tracked pose along it changes the fit of the one or two beams that reach the
                    # ends) is the look-alike problem in one dimension: those beams, occluded by
                    # people or dropped, make a single scan's loss noise up to about 0.2 nats a
                    # beam, so it must stand out of that noise
                    ux, uy = (float(mean[0]) - float(at[0])), (float(mean[1]) - float(at[1]))
                    norm = math.hypot(ux, uy)
                    if norm > 0.0:
                        sl = c.global_jump_degenerate_slide_m / norm
                        slid = max(pf.pose_log_likelihood((float(at[0]) + sgn * sl * ux, float(at[1]) + sgn * sl * uy,
                                                           float(at[2])), ex, ey, scale) for sgn in (1.0, -1.0))
                        if (at_fit - slid) / nb < c.global_jump_degenerate_min_loss_per_beam:
                            need = max(need, c.global_jump_degenerate_min_loss_per_beam)
                fits = tracked_loss < need
                majority = here is None or jump_w >= c.global_jump_min_weight
                # no particle left near the tracked pose (a kidnapped robot): the filter's own
                # evidence has moved away from it, so its fit to one scan is no reason to stay
                # (in a room with look-alike walls it fits now and then) and the far cluster is
                # taken, never dismissed: placing the cloud back there would throw that away
                strong = majority and (here is None or not fits)
                self._count_contender(mean, tracked, strong)
                if strong and (here is None or self._contender_updates >= c.global_jump_min_updates):
                    cluster_jump = "taken"
                    self.jumps_taken += 1
                    self._contender, self._contender_updates = None, 0
                else:
                    far_mean = mean
                    if here is not None:
                        mean, cov, _ = here
                    else:  # nothing left where the robot is tracked: the odometry's pose
                        mean, cov = np.asarray(tracked, dtype=np.float64), self._tracked_cov.copy()
                    if majority and fits and here is not None:
                        cluster_jump = "dismissed"
                        self.jumps_dismissed += 1
                        pf.set_gaussian((float(mean[0]), float(mean[1]), float(mean[2])), cov, pf.n)
                        reseeded = True
                    else:
                        cluster_jump = "held"
                        self.jumps_held += 1
                        self._tracked_cov = np.array(cov, dtype=np.float64)
                        if not fits:
                            # undecided between two places, the tracked one failing: the
                            # covariance spans both, so the pose is not trusted (the controller
                            # holds the robot) until the evidence settles
                            d = np.array([far_mean[0] - mean[0], far_mean[1] - mean[1], 0.0])
                            cov = cov + np.outer(d, d)
            else:
                self._contender, self._contender_updates = None, 0
            if cluster_jump != "held":
                # the covariance of the tracked estimate itself (a contention widens it, above)
                self._tracked_cov = np.array(cov, dtype=np.float64)
            if nb > 0 and self.updates % c.resample_interval == 0 and not reseeded:
                if (not c.selective_resampling) or n_eff < 0.5 * pf.n or p_random > 0.0:
                    pf.resample(p_random)
                    resampled = True
        pose = (float(mean[0]), float(mean[1]), float(mean[2]))
        self.map_odom = compose(pose, inverse(odom_pose))
        self._estimated = True  # after map_odom: the service's odometry loop reads it meanwhile
        res = UpdateResult(
            pose=pose, covariance=cov, map_odom=self.map_odom, odom_pose=odom_pose, particles=pf.n,
            n_eff=float(n_eff), beams=nb, resampled=resampled, clusters=ncl, w_slow=self.w_slow,
            w_fast=self.w_fast, p_random=p_random, beta=beta, duration_s=time.perf_counter() - t0,
            localized=self.is_localized(cov) and n_eff >= c.localized_min_n_eff, beams_skipped=skipped,
            readings_short=short, odom_jump=odom_jumped, jump=cluster_jump, jump_m=jump_m, jump_weight=jump_w,
            tracked_loss=tracked_loss)
        if lost:
            # relocalize globally: every place competes from an even start (the next update
            # weighs the spread); the pose published meanwhile is this update's, not trusted
            self.global_localization()
            self.relocalizations += 1
            res.jump = "relocalized"
            res.localized = False
            return res
        self.last_result = res
        if res.localized or self.is_localized(cov):
            self._converging = False
        if res.localized:
            self._tracking = True
        return res

    @property
    def has_estimate(self) -> bool:
        """A filter update has tied the particles to the odometry: ``map_odom`` is a correction
        (kept through a new initial pose or a global localization), not the identity of a filter
        that never ran."""
        return self._estimated

    def is_localized(self, cov: np.ndarray) -> bool:
        return covariance_localized(cov, self.config)

    def pose_in_map(self, odom_pose: Pose2) -> Pose2:
        """The continuous pose: the latest correction applied to an odometry pose."""
        return compose(self.map_odom, odom_pose)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel with the production argument types, on a
    tiny map, so the first real scan does not wait for numba."""
    data = np.zeros((24, 24), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 100
    data[8:12, 14:18] = 100
    grid = OccupancyGrid(data, 0.1, (-1.0, -1.0, 0.0))
    cfg = AmclConfig(min_particles=20, max_particles=60, global_localization_max_particles=80, seed=0)
    amcl = Amcl(cfg, (0.05, 0.0, 0.0), seed=0)
    amcl.set_map(grid)
    bearings = np.linspace(-math.pi, math.pi, 32, endpoint=False)
    ranges = np.full(32, 0.5, dtype=np.float32)
    amcl.update((0.0, 0.0, 0.0), ranges, bearings)
    amcl.update((0.05, 0.0, 0.02), ranges, bearings)
    amcl.reject_short_readings((0.05, 0.0, 0.02), ranges, bearings)  # the map's ray caster
    amcl.global_localization()
    amcl.update((0.1, 0.0, 0.04), ranges, bearings)
    amcl.pf.resample(0.5)  # type: ignore[union-attr]


def covariance_localized(cov: np.ndarray, amcl_cfg) -> bool:
    """The one definition of "localized" (AMCL's own, and what every tool waits for): the largest
    position std dev (the covariance's major axis) at most ``amcl.localized_max_std_xy_m`` and the
    heading std dev at most ``amcl.localized_max_std_theta_rad``."""
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return False
    sxy = math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(c[:2, :2])))))
    return (sxy <= amcl_cfg.localized_max_std_xy_m
            and math.sqrt(max(0.0, float(c[2, 2]))) <= amcl_cfg.localized_max_std_theta_rad)
