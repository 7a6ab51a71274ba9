"""Hector-style scan matcher with a failure detector and a correlative recovery.

Per scan (``ScanMatcher.process``):
  1. predict the pose: the log's / robot's odometry increment when there is one, otherwise a
     constant-velocity model of a differential drive (arcs, no sideways velocity, speed and turn
     rate clamped; the seed's failure mode is a fast turn in place: hector starts every match at
     the previous pose, so a 0.1 rad turn between scans already leaves its basin);
  2. filter the endpoints and, with odometry, de-skew them (``kernels.scan_to_points``);
  3. Gauss-Newton on every level, coarse to fine (eq. 2.5), in one compiled call
     (``kernels.match_levels``) with a weak prior on the prediction, stopping a level as soon as
     its step is negligible; where the translation Hessian is degenerate (a corridor) the step
     is taken in the constrained subspace only; once the finest level's step is below
     ``subcell_switch_cells`` it matches the sub-cell surface (each cell's mean hit position)
     instead of cell centres, so the optimum lies on the walls, not up to half a cell off;
  3b. a poor first match (few mapped endpoints on walls: the prediction was off, as on a
     decimated or burst-timed log) is also started from the best pose of a small correlative
     search round the prediction on the coarsest level; the clearly better match is kept;
  4. judge the match at the finest level: fraction of endpoints inside the known map, fraction on
     occupied cells, Hessian conditioning; a bad match triggers a correlative search of a pose
     window around the prediction on a coarse level (grown with the time lost), refined again
     by Gauss-Newton; if that is also bad the scan is declared lost: the prediction is returned
     (always finite) and the map is not touched, so a lost scan cannot corrupt the map; lost
     for ``lost_remap_s``, mapping resumes from the best estimate (the robot has left the
     mapped area);
  5. update every level (one compiled call) when the robot moved ``map_update_distance_m`` /
     ``map_update_angle_rad`` since the last update; with ``local_map_length_m`` the scans are
     matched against the active local maps (``grid.ActiveSubmaps``: the latest travel only) and
     the whole map (``map``, finest level) is updated beside them for saving;
  6. update the constant-velocity model from the match, except along a weakly constrained
     direction, where the match corrects it only in proportion to the information (a corridor's
     noise must not become velocity), and by no more than the robot's acceleration allows in the
     time since the last match; a recovery found one period or so after the last good match
     is motion too (the velocity that led into it was the wrong one); a step measured across a
     gap in the log (many scan periods) counts for one period in the per-scan model.

Pure numerics: numpy + the compiled kernels, no I/O.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from ..config.slam import SlamConfig
from ..geometry import between, compose, wrap_angle
from . import kernels
from .grid import ActiveSubmaps, MultiResolutionMap, local_window_cells
from .odometry import OdometryTrust

TRACKING = "tracking"
RECOVERED = "recovered"
LOST = "lost"
DEGENERATE = "degenerate"  # matched, but one direction is held by the prediction only


@dataclasses.dataclass
class MatchResult:
    stamp: float
    pose: tuple[float, float, float]  # base_link in the matcher's frame (map / odom)
    covariance: np.ndarray  # 3x3 over (x, y, theta), m^2 / rad^2
    status: str  # tracking, recovered, degenerate, lost
    n_points: int
    inside_fraction: float
    match_fraction: float
    condition: float
    map_updated: bool
    recovery_tried: bool

    @property
    def ok(self) -> bool:
        return self.status != LOST


class _Quality:
    """How well one Gauss-Newton result fits the finest level: a snapshot of the kernel's stats
    vector (``kernels.ST_*``), which computes all of it; here only numbers are copied."""

    __slots__ = ("inside", "matched", "condition", "info", "h00", "h01", "h11", "resid", "n_inside", "score",
                 "_stats")

    def __init__(self, stats: np.ndarray, n: int) -> None:
        st = stats.tolist()
        n_inside = int(st[kernels.ST_INSIDE])
        self.n_inside = n_inside
        self.inside = n_inside / n if n else 0.0
        self.matched = st[kernels.ST_MATCHED] / n_inside if n_inside else 0.0
        self.condition = st[kernels.ST_COND]
        self.info = st[kernels.ST_INFO]  # largest translation eigenvalue (per cell^2), 0 if no information
        self.h00 = st[0]  # translation block of the data-term Hessian (per cell^2)
        self.h01 = st[1]
        self.h11 = st[4]
        self.resid = st[kernels.ST_RESID]
        self.score = st[kernels.ST_SCORE]  # sum of M over the endpoints
        self._stats = st

    def covariance(self) -> np.ndarray | None:
        """sigma^2 (H + prior)^-1 (m^2 / rad^2), None when it is not finite."""
        st = self._stats
        if st[kernels.ST_COV_OK] != 1.0:
            return None
        return np.array(st[kernels.ST_COV:kernels.ST_COV + 9]).reshape(3, 3)


def _xyt(values) -> tuple[float, float, float]:
    """Three numbers as an (x, y, theta) tuple of floats; ValueError naming what came instead."""
    v = tuple(values)
    if len(v) != 3:
        raise ValueError(f"expected three numbers (x, y, theta), got {v!r}")
    return float(v[0]), float(v[1]), float(v[2])


def _weak_eigenvector(h00: float, h01: float, h11: float) -> tuple[float, float]:
    """Unit eigenvector of the smaller eigenvalue of the 2x2 translation Hessian [[h00, h01],
    [h01, h11]] (the direction the scan constrains least)."""
    tr, det = h00 + h11, h00 * h11 - h01 * h01
    lmin = 0.5 * tr - math.sqrt(max(0.25 * tr * tr - det, 0.0))
    # (H - lmin I) e = 0: e is orthogonal to the longer row of H - lmin I
    ax, ay, bx, by = h00 - lmin, h01, h01, h11 - lmin
    ex, ey = (-ay, ax) if ax * ax + ay * ay >= bx * bx + by * by else (-by, bx)
    nrm = math.hypot(ex, ey)
    return (1.0, 0.0) if nrm < 1e-300 else (ex / nrm, ey / nrm)


def _finite3(p) -> bool:
    return math.isfinite(p[0]) and math.isfinite(p[1]) and math.isfinite(p[2])


_BURST_SCANS = 3  # the recent stamp gaps a short gap's time may have gone by in (see ScanMatcher._elapsed)
_PERIOD_SCANS = 16  # the recent scans whose median time is the log's scan period (ScanMatcher._period)
# A scan whose time is more than this many periods is a gap in the log (scans dropped or not
# recorded): the per-scan model's step across it is no one scan's motion
_GAP_PERIODS = 2.0


def _moved(a, b, dist_m: float, angle_rad: float) -> bool:
    return math.hypot(a[0] - b[0], a[1] - b[1]) > dist_m or abs(wrap_angle(a[2] - b[2])) > angle_rad


class ScanMatcher:
    """Incremental matcher and mapper. ``process`` takes one scan (laser frame, CCW radians)."""

    def __init__(self, params: SlamConfig | None = None, initial_pose=(0.0, 0.0, 0.0),
                 laser_pose=(0.0, 0.0, 0.0)) -> None:
        """``params``: the ``slam`` config section (every parameter and its default is defined
        there once; ``SlamConfig.replaced`` varies one); ``laser_pose``: base_link -> laser
        (``robot.laser``, or the mount a log carries)."""
        self.params = params if params is not None else SlamConfig()
        p = self.params
        init = _xyt(initial_pose)
        if not all(math.isfinite(v) for v in init):
            raise ValueError(f"initial pose must be finite, got {initial_pose!r}")
        mount = tuple(float(v) for v in laser_pose)
        if len(mount) != 3 or not all(math.isfinite(v) for v in mount):
            raise ValueError(f"laser_pose must be three finite numbers, got {laser_pose!r}")
        self.laser_pose = _xyt(mount)
        # the whole map (saved, published); with a local front end (local_map_length_m) the scans
        # are matched against the active local maps instead, and the whole map needs its finest level only
        local = p.local_map_length_m > 0.0
        self.map = MultiResolutionMap(p.size_cells, p.resolution_m, 1 if local else p.levels, p_free=p.update_factor_free,
                                      p_occupied=p.update_factor_occupied, center=(init[0], init[1]),
                                      logodds_limit=p.logodds_limit)
        # (a local map's window holds what its travel sees, not the whole map's size_cells)
        local_cells = local_window_cells(p.local_map_length_m, p.laser_max_range_m, p.map_recentre_margin_m,
                                         p.resolution_m, p.levels, p.size_cells)
        self.local_maps = (ActiveSubmaps(local_cells, p.resolution_m, p.levels, p_free=p.update_factor_free,
                                         p_occupied=p.update_factor_occupied, logodds_limit=p.logodds_limit,
                                         length_m=p.local_map_length_m) if local else None)
        self._initial = init
        self._stats = np.zeros(kernels.ST_LEN)
        self._iters = np.asarray(self.params.iterations_per_level, dtype=np.int64)
        self._pose_buf = np.zeros(3)
        self._prior_buf = np.zeros(3)
        self._corr_out = np.zeros(5)
        self._support = np.zeros(3)
        self._pts = np.zeros((0, 2))
        self._n_points = 0
        self._trig = np.full((0, 3), np.nan)  # beam (angle, cos, sin) cache of scan_to_points
        self._zeros = np.zeros(0)
        self.reset(init)

    # ------------------------------------------------------------------ state
    def reset(self, pose=(0.0, 0.0, 0.0)) -> None:
        """Forget the map and the motion; start again at ``pose``."""
        self.map.reset()
        if self.local_maps is not None:
            self.local_maps.reset()
        self.pose = _xyt(pose)
        self.velocity = (0.0, 0.0, 0.0)  # base frame, per second
        self.last_stamp: float | None = None
        self.last_odom: tuple[float, float, float] | None = None
        # learned from the log: where the odometry holds a weak match direction
        p = self.params
        self.odometry_trust = (OdometryTrust(p.odometry_match_sigma_m, learn_condition=p.odometry_learn_condition)
                               if p.odometry_match_sigma_m > 0.0 else None)
        self._degenerate_condition = p.degenerate_condition  # this scan's (see process)
        # the pose's covariance in the matcher's frame accumulated over the increments (an
        # odometry's pose covariance, REP 105): what AMCL's motion model reads its steps' from
        self._odom_cov = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # (xx, xy, xt, yy, yt, tt)
        self._held_m = 0.0  # distance the odometry has held a direction the scan did not constrain, this stretch
        self.last_update_pose: tuple[float, float, float] | None = None
        self.status = TRACKING
        self.scans = 0
        self.lost_scans = 0
        self.lost_events = 0
        self.recoveries = 0
        self.remaps = 0  # lost for lost_remap_s: mapping resumed from the best estimate
        self.jumps = 0  # tracking matches beyond _correction_bound (reported as recoveries)
        self.map_updates = 0
        self.recentres = 0  # the map window moved (_keep_inside)
        self._consecutive_lost = 0
        self._time_since_good = 0.0
        self._last_good = self.pose  # the pose of the last scan not lost
        self._step = (0.0, 0.0, 0.0)  # last matched increment (base frame): the per-scan model
        self._gaps: collections.deque[float] = collections.deque(maxlen=_BURST_SCANS)  # recent stamp gaps (s)
        # the current burst (see _elapsed): the stamp gap that opened it and the stamps' span since (s)
        self._burst_gap = 0.0
        self._burst_span = 0.0
        self._times: collections.deque[float] = collections.deque(maxlen=_PERIOD_SCANS)  # recent scans' _elapsed (s)
        self._step_s = 0.0  # the time _step was measured over (its scan's _elapsed)
        self._pred_per_s = self._pred_per_scan = self.pose
        self._clock_err = [0.0, 0.0]  # recent squared prediction error: per second, per scan
        self.per_scan_prediction = False
        self._track: collections.deque[tuple[float, tuple[float, float, float]]] = collections.deque()  # (stamp, pose)

    @property
    def matched_map(self) -> MultiResolutionMap:
        """The map a scan is matched against: the oldest active local map, or the whole map."""
        lm = self.local_maps
        got = lm.matched if lm is not None else None
        return self.map if got is None else got

    @property
    def points(self) -> np.ndarray:
        """The last scan's endpoints as matched (base_link, filtered; a view, valid until the next
        ``process``): what a back end (loop closure) keeps of a scan."""
        return self._pts[: self._n_points]

    def warm_up(self) -> None:
        """Run every kernel of the per-scan path once on a throw-away map so compilation (or the
        cache load) happens now, not on the first real scan. (``kernels.interpolate`` is for
        tests and tools: the matcher does not call it.)"""
        tmp = ScanMatcher(self.params.replaced(size_cells=64 << (self.params.levels - 1), map_recentre_margin_m=1.0),
                          laser_pose=self.laser_pose)
        a = np.linspace(-math.pi, math.pi, 90, endpoint=False).astype(np.float32)
        r = (1.0 + 0.2 * np.cos(3 * a)).astype(np.float32)
        tmp.process(0.0, r, a)
        tmp.process(0.1, r, a)
        g = tmp.matched_map.finest
        pts = np.ascontiguousarray(tmp._pts[:10])
        kernels.correlative_search(g.value, g.origin[0], g.origin[1], g.resolution, pts, pts.shape[0], 1,
                                   np.zeros(3), 0.1, 0.05, 0.05, 0.1, np.zeros(5))
        kernels.match_support(g.value, g.marks, g.origin[0], g.origin[1], g.resolution, pts, pts.shape[0],
                              0.0, 0.0, 0.0, 0.0, 0.0, np.zeros(3))

    # ------------------------------------------------------------------ main entry
    def process(self, stamp: float, ranges, angles, time_offsets=None, odom=None) -> MatchResult:
        """Match one scan and update the map. ``ranges``/``angles`` in the laser frame (m, rad CCW),
        ``time_offsets`` per point (s after ``stamp``; used to de-skew when there is odometry),
        ``odom`` the base pose in any fixed frame at ``stamp`` (only its increments are used) or
        None."""
        p = self.params
        if not (isinstance(stamp, (int, float)) and math.isfinite(stamp)):
            raise ValueError(f"scan stamp must be a finite number, got {stamp!r}")
        rng = np.ascontiguousarray(ranges, dtype=np.float64).ravel()
        ang = np.ascontiguousarray(angles, dtype=np.float64).ravel()
        if rng.shape != ang.shape:
            raise ValueError(f"scan has {rng.shape[0]} ranges but {ang.shape[0]} angles")
        if time_offsets is None:
            if self._zeros.shape[0] < rng.shape[0]:
                self._zeros = np.zeros(rng.shape[0])
            tof = self._zeros[: rng.shape[0]]
        else:
            tof = np.ascontiguousarray(time_offsets, dtype=np.float64).ravel()
            if tof.shape != rng.shape:
                raise ValueError(f"scan has {rng.shape[0]} ranges but {tof.shape[0]} time offsets")
        if odom is not None:
            odom = tuple(float(v) for v in odom)
            if len(odom) != 3 or not all(math.isfinite(v) for v in odom):
                odom = None  # unusable odometry: fall back on the motion model for this scan
            else:
                odom = _xyt(odom)

        dt = 0.0 if self.last_stamp is None else stamp - self.last_stamp
        if dt < 0.0:
            raise ValueError(f"scan stamp {stamp} is earlier than the previous one {self.last_stamp}")
        if self.last_stamp is not None:
            self._gaps.append(dt)
            if dt >= p.velocity_baseline_s:
                self._burst_gap, self._burst_span = dt, 0.0
            else:
                self._burst_span += dt
        elapsed = self._elapsed(dt)
        pred, vel = self._predict(dt, odom)
        # De-skew only with a velocity measured independently of this matcher (odometry): with
        # its own estimate the loop closes on itself (a velocity error bends the scan, the bent
        # scan biases the pose, the pose makes the next velocity) and diverged in the simulator
        # at 15 Hz. Without odometry the pose refers to the sweep as a whole.
        deskew = vel if (odom is not None and self.last_odom is not None) else (0.0, 0.0, 0.0)
        # with odometry, along a direction the scan constrains less than the odometry does (a
        # corridor) the pose is held at the odometry's prediction (OdometryTrust)
        odom_step = between(self.last_odom, odom) if (odom is not None and self.last_odom is not None) else None
        self._degenerate_condition = p.degenerate_condition
        if odom_step is not None and self.odometry_trust is not None:
            self._degenerate_condition = self.odometry_trust.degenerate_condition(
                odom_step, p.degenerate_condition, p.odometry_max_degenerate_condition)

        if self._pts.shape[0] < rng.shape[0]:
            self._pts = np.zeros((rng.shape[0], 2))
            self._trig = np.full((rng.shape[0], 3), np.nan)
        lx, ly, lth = self.laser_pose
        n = kernels.scan_to_points(rng, ang, self._trig, tof, p.laser_min_range_m, p.laser_max_range_m, p.scan_min_spacing_m,
                                   lx, ly, lth, deskew[0], deskew[1], deskew[2], self._pts)
        pts = self._pts
        self._n_points = n

        first = self.map.updates == 0
        recovery_tried = False
        remap = False  # lost for lost_remap_s: mapping again from the best estimate
        jump = False  # a tracking match farther from the prediction than the robot can have moved (_correction_bound)
        if first:
            cov = np.diag([1e-4, 1e-4, 1e-4])
            pose = self._initial if self.scans == 0 else pred
            status = TRACKING if n > 0 else LOST
            q = None
        else:
            # with odometry the prediction is a measurement, and along a corridor, where the scan
            # hardly constrains the motion, good odometry should hold it (its own weight)
            w_t = p.odometry_prior_weight_translation if (odom is not None and self.last_odom is not None) else None
            pose, q = self._refine(pred, pts, n, self.params.levels - 1, w_t)
            if odom is None and abs(wrap_angle(pred[2] - self.pose[2])) > 0.05:
                # Without odometry the constant-velocity model overshoots when a turn stops or
                # reverses, and its own error feeds the next prediction (an oscillation). Also
                # start from half the predicted motion and keep the clearly better match.
                halfway = compose(self.pose, _xyt(0.5 * v for v in between(self.pose, pred)))
                pose_b, q_b = self._refine(halfway, pts, n, self.params.levels - 1)
                if q_b.score > 1.02 * q.score:
                    pose, q = pose_b, q_b
            if (odom is None and p.standstill_turn_check_rad > 0.0 and self._standing()
                    and math.hypot(pose[0] - pred[0], pose[1] - pred[1]) > p.standstill_jump_m):
                # At a standstill the prediction is the previous pose. A differential drive
                # leaves a standstill mostly by turning in place, and Gauss-Newton can read the
                # first few degrees of such a turn as a slide (ACES scan 4608: 5 deg turn matched
                # as 0.2 m + -3 deg, which then became velocity). When the match moved the robot
                # this far from rest, also start from turns in place and keep a clearly better fit.
                t = p.standstill_turn_check_rad
                for dth in (t, -t, 2.0 * t, -2.0 * t):
                    pose_b, q_b = self._refine(compose(self.pose, (0.0, 0.0, dth)), pts, n, self.params.levels - 1)
                    if q_b.score > 1.01 * q.score:
                        pose, q = pose_b, q_b
            if p.presearch_below_match_fraction > 0.0 and n > 0 and q.matched < p.presearch_below_match_fraction:
                pose_c, q_c = self._presearch(pred, pts, n, dt)
                if q_c.score > 1.02 * q.score:
                    pose, q = pose_c, q_c
            status = self._judge(q, pose, pts, n)
            jump = status != LOST and math.hypot(pose[0] - pred[0], pose[1] - pred[1]) > self._correction_bound(dt)
            if status == LOST and n > 0:
                recovery_tried = True
                pose2, q2 = self._recover(pred, pts, n, dt)
                # a recovery jumps: accept it only when it is clearly right
                if self._judge(q2, pose2, pts, n, p.recovery_min_match_fraction) != LOST:
                    pose, q, status = pose2, q2, RECOVERED
            if status == LOST and n > 0 and p.lost_remap_s > 0.0 and self._time_since_good + dt >= p.lost_remap_s:
                # Lost for long: the robot has most likely left the mapped area, and a lost
                # matcher never maps, so the area would stay unknown and the matcher lost for
                # good (ACES: 1843 scans). Map again from the best estimate at hand; the jump this
                # may leave is reported as a recovery, and the covariance stays large.
                remap = True
                if not (q.n_inside >= 3 and q.info > 1e-9):
                    pose = pred
                status = RECOVERED
                self.remaps += 1
            if status == LOST:
                pose = pred
            elif remap:
                cov = self._lost_covariance()
            else:
                cov = self._covariance(q)
                if jump:
                    # the pose is the map's, the step to it no motion: its covariance covers the correction
                    d2 = (pose[0] - pred[0]) ** 2 + (pose[1] - pred[1]) ** 2
                    cov = cov + np.diag([d2, d2, wrap_angle(pose[2] - pred[2]) ** 2])

        if self.odometry_trust is not None:
            if odom_step is not None and q is not None and status in (TRACKING, DEGENERATE) and not jump:
                self.odometry_trust.update(odom_step, between(self.pose, pose), q.condition)
            else:  # no increment to compare this scan's by: the baseline starts again
                self.odometry_trust.break_chain()
        if not _finite3(pose):  # cannot happen by construction; never leak it
            pose, status = pred, LOST
        if not _finite3(pose):
            pose, status = self.pose, LOST

        if status == LOST:
            cov = self._lost_covariance()
            self.lost_scans += 1
            if self._consecutive_lost == 0:
                self.lost_events += 1
            self._consecutive_lost += 1
        else:
            if status == RECOVERED:
                self.recoveries += 1
            self._consecutive_lost = 0

        updated = False
        if status != LOST and n > 0 and self._needs_update(pose):
            self._keep_inside(pose)
            self.map.update(np.asarray(pose), (lx, ly), pts, n)
            if self.local_maps is not None:
                last = self.last_update_pose
                travel = 0.0 if last is None else math.hypot(pose[0] - last[0], pose[1] - last[1])
                self.local_maps.insert(np.asarray(pose), (lx, ly), pts, n, travel, p.map_recentre_margin_m)
            self.last_update_pose = pose
            self.map_updates += 1
            updated = True

        # motion model state
        # the time the velocity may have changed in since it was last measured
        t_motion = self._time_since_good + elapsed
        if status == LOST:
            self._time_since_good += dt
        else:
            self._time_since_good = 0.0
        anchor = self._velocity_anchor(float(stamp))
        gap = self.scans > 0 and elapsed > _GAP_PERIODS * self._period(elapsed)
        if status not in (LOST, RECOVERED) and odom is None and self.scans > 0 and p.motion_prediction:
            if not gap:
                # (across a gap in the log neither model predicts: its error says nothing of the clock)
                self._judge_clock(pose)
            # nonholonomic: an arc, as in _measured_velocity (no sideways step)
            d = between(self.pose, self._velocity_pose(pred, pose, q))
            if p.nonholonomic_prediction:
                half = 0.5 * d[2]
                fwd = d[0] * math.cos(half) + d[1] * math.sin(half)
                d = (fwd * math.cos(half), fwd * math.sin(half), d[2])
            self._step = d
            self._step_s = elapsed
        elif status == LOST:
            self._step = _xyt(p.lost_velocity_decay * v for v in self._step)
        elif status == RECOVERED:
            # the step that led into the loss was the wrong one (ACES every 3rd scan: a 72 deg
            # turn repeated by the per-scan model after the turn had stopped); kept, every later
            # scan would start that far off and need the recovery search again
            self._step = (0.0, 0.0, 0.0)
        if anchor is not None and status not in (LOST, RECOVERED):
            # (a recovery is a correction of the prediction, not motion: it must not become velocity)
            a = p.velocity_smoothing
            span = max(float(stamp) - anchor[0], p.velocity_baseline_s)
            mx, my, mw = self._measured_velocity(between(anchor[1], self._velocity_pose(pred, pose, q)), span)
            vx, vy, vw = self.velocity
            self.velocity = self._reachable((a * vx + (1.0 - a) * mx, a * vy + (1.0 - a) * my, a * vw + (1.0 - a) * mw),
                                            t_motion)
        elif (status == RECOVERED and recovery_tried and not remap and odom is None and p.motion_prediction
              and t_motion <= _GAP_PERIODS * self._period(elapsed)):
            # The recovery search found the robot where the prediction did not: the velocity
            # that led there is stale (ACES every 3rd scan: a turn stopped, the model kept its
            # -1 rad/s and the next five scans needed the search again). What the robot did is
            # the step from the last good match to this one; as velocity it is bounded by what
            # the robot can reach from the old estimate in that time. Across a gap in the log
            # that step is the mean of a motion not seen, no velocity at its end (ACES scan
            # 2945: -0.48 rad/s over 3 s between -1.6 rad/s before and +0.4 rad/s after): the
            # model is left as it was.
            span = max(t_motion, p.velocity_baseline_s)
            self.velocity = self._reachable(self._measured_velocity(between(self._last_good, pose), span), t_motion)
        elif status == LOST:
            # no measurement: keep extrapolating (a robot rarely stops the moment the matcher
            # loses it) but let the velocity fade so a wrong one cannot run away for long
            self.velocity = _xyt(p.lost_velocity_decay * v for v in self.velocity)
        if status != LOST:
            self._last_good = pose
        if self.scans > 0:
            self._times.append(elapsed)
        if status == RECOVERED:
            self._track.clear()  # the jump is no motion: measure from the recovered pose on
        if self.scans > 0:
            step = self._step_covariance(q, status, odom_step)
            if any(step) or any(self._odom_cov):  # (without odometry it stays zero: nothing to carry)
                self._accumulate(self.pose, pose, step)
        self._track.append((float(stamp), pose))
        self.pose = pose
        self.last_stamp = float(stamp)
        # a scan without odometry breaks the chain of increments: the next one has nothing to
        # start from (an increment over two scans composed onto the latest pose counts one twice)
        self.last_odom = odom
        if jump:
            # A correction no motion of the robot explains (ACES scan 4083: a coarse level slid
            # 0.62 m from a prediction 0.03 m from the last pose onto space mapped before, at a
            # junction into wider space; the bound there is 0.47 m). The pose fits the map and the
            # front end keeps it as it was (taking it as no motion made ACES and its variants
            # worse); it is reported as a recovery, with a covariance that covers the correction,
            # so the back end takes the step across it as unknown and its loops say where it lies.
            status = RECOVERED
            self.jumps += 1
            self.recoveries += 1
        self.status = status
        self.scans += 1
        inside = q.inside if q is not None else 1.0
        matched = q.matched if q is not None else 1.0
        cond = q.condition if q is not None else 1.0
        return MatchResult(float(stamp), pose, cov, status, int(n), inside, matched, cond, updated, recovery_tried)

    # ------------------------------------------------------------------ pieces
    def _predict(self, dt: float, odom):
        """Predicted pose and the base velocity used for de-skew."""
        if odom is not None and self.last_odom is not None:
            d = between(self.last_odom, odom)
            span = max(dt, self.params.velocity_baseline_s)  # a stamp gap of a few ms is clock noise
            vel = (d[0] / span, d[1] / span, d[2] / span) if span > 1e-6 else (0.0, 0.0, 0.0)
            return compose(self.pose, d), vel
        p = self.params
        if not p.motion_prediction:
            return self.pose, (0.0, 0.0, 0.0)
        step = self._step
        period = self._period(self._step_s)
        if self._step_s > _GAP_PERIODS * period > 0.0:
            # a step measured across a gap in the log (many scan periods: ACES scan 2945, 3 s
            # and an 83 deg turn) is not one scan's motion: its share of one period is
            step = _xyt(v * period / self._step_s for v in step)
        self._pred_per_scan = compose(self.pose, step)
        if dt <= 0.0:
            self._pred_per_s = self.pose
        else:
            vx, vy, w = self.velocity
            if p.nonholonomic_prediction:
                # a differential drive moves along an arc: the chord points along the mid heading
                half = 0.5 * w * dt
                self._pred_per_s = compose(self.pose, (vx * dt * math.cos(half), vx * dt * math.sin(half), w * dt))
            else:
                self._pred_per_s = compose(self.pose, (vx * dt, vy * dt, w * dt))
        return (self._pred_per_scan if self.per_scan_prediction else self._pred_per_s), self.velocity

    def _correction_bound(self, dt: float) -> float:
        """The largest correction of the prediction (m) that a motion of the robot explains: the
        match's and the prediction's own error (``max_correction_m``) plus how far the velocity
        estimate's error (``correction_speed_mps``) and the robot's acceleration
        (``max_accel_mps2``) move it from the prediction in the time since the last scan."""
        p = self.params
        t = self._elapsed(dt)
        return p.max_correction_m + p.correction_speed_mps * t + 0.5 * p.max_accel_mps2 * t * t

    def _elapsed(self, dt: float) -> float:
        """How long the robot may have moved since the last scan: the stamp gap, except that a
        gap shorter than ``velocity_baseline_s`` is clock noise (a middleware burst stamps scans
        a few ms apart that were taken a period, or a pause, apart): then the longest of the last
        ``_BURST_SCANS`` gaps, in which the time went by, and the gap that opened the burst, in
        which every scan of the burst was taken however many it holds (ACES in bursts of 4: the
        burst a 3.7 s pause opened ends in a turn of 80 deg that its last scan sees 9 ms after
        the one before), as long as the burst's stamps span less than ``velocity_baseline_s``
        (beyond that the short gaps are the sensor's own period)."""
        b = self.params.velocity_baseline_s
        if dt >= b:
            return dt
        recent = max(dt, max(self._gaps, default=0.0))
        return max(recent, self._burst_gap) if self._burst_span < b else recent

    def _period(self, default: float) -> float:
        """The log's scan period (s): the median time of the last ``_PERIOD_SCANS`` scans
        (``_elapsed``, so a burst's few-ms stamps count as the time that went by); ``default``
        before there is any."""
        t = self._times
        return sorted(t)[len(t) // 2] if t else default

    def _judge_clock(self, pose) -> None:
        """Which constant-velocity model the log's clock supports: per second (motion in
        proportion to the stamp gaps: a sensor whose scans are stamped when taken, a logger that
        drops some) or per scan (the last increment again: stamps taken on receipt, in bursts,
        where the gaps say little about the motion). Each model's recent squared prediction
        error (translation + 1 m x rotation) is tracked; the per-scan model takes over when its
        error is below ``per_scan_prediction_ratio`` of the other's and keeps the lead while it
        stays the smaller."""
        ratio = self.params.per_scan_prediction_ratio
        if ratio <= 0.0:
            return
        a = 0.1
        for k, pr in ((0, self._pred_per_s), (1, self._pred_per_scan)):
            e2 = (pose[0] - pr[0]) ** 2 + (pose[1] - pr[1]) ** 2 + wrap_angle(pose[2] - pr[2]) ** 2
            self._clock_err[k] = (1.0 - a) * self._clock_err[k] + a * e2
        e_s, e_scan = self._clock_err
        self.per_scan_prediction = e_scan < (e_s if self.per_scan_prediction else ratio * e_s)

    def _velocity_anchor(self, stamp: float):
        """The earlier (stamp, pose) the velocity is measured from: the latest at least
        ``velocity_baseline_s`` before ``stamp``, else the oldest kept (the span is then read as
        the baseline, which can only under-state the speed). A real log's clock puts scans a
        few ms apart that were taken a scan period apart (middleware bursts): an increment over
        such a gap is no velocity (a 4 deg turn "in 9 ms" is 7.7 rad/s), and extrapolated over
        the next, long gap it leaves the matcher's basin."""
        tr = self._track
        if not tr or stamp - tr[-1][0] <= 1e-6:
            return None
        horizon = stamp - self.params.velocity_baseline_s
        while len(tr) > 1 and tr[1][0] <= horizon:
            tr.popleft()
        return tr[0]

    def _velocity_pose(self, pred, pose, q):
        """The pose the velocity estimate is taken from: the match, except that along a weakly
        constrained translation direction (a corridor) the correction of the prediction counts
        only in proportion to how well the scan constrains it (gain = eigenvalue ratio /
        ``velocity_condition``, at most 1). Along such a direction the match is mostly noise and
        the map's own drift; fed into the constant-velocity model it becomes velocity, the next
        prediction slides further and the next match follows it (the loop that made the ACES
        runs slide along corridors). The pose itself stays the match."""
        p = self.params
        if q is None or p.velocity_condition <= 0.0 or q.info <= 0.0:
            return pose
        a, b, c = q.h00, q.h01, q.h11
        tr, det = a + c, a * c - b * b
        disc = math.sqrt(max(0.25 * tr * tr - det, 0.0))
        lmax, lmin = 0.5 * tr + disc, max(0.5 * tr - disc, 0.0)
        gain_weak = min(1.0, lmin / lmax / p.velocity_condition)
        if gain_weak >= 1.0:
            return pose
        # eigenvector of lmax (the constrained direction); the weak one is orthogonal
        if abs(b) > 1e-12 * lmax:
            ux, uy = lmax - c, b
        elif a >= c:
            ux, uy = 1.0, 0.0
        else:
            ux, uy = 0.0, 1.0
        nrm = math.hypot(ux, uy)
        ux, uy = ux / nrm, uy / nrm
        ex, ey = pose[0] - pred[0], pose[1] - pred[1]
        along_u = ex * ux + ey * uy
        along_w = -ex * uy + ey * ux
        along_w *= gain_weak
        return (pred[0] + along_u * ux - along_w * uy, pred[1] + along_u * uy + along_w * ux, pose[2])

    def _measured_velocity(self, d, dt: float):
        """Base-frame velocity (vx, vy, omega) implied by the matched increment ``d`` over ``dt``,
        for the constant-velocity model. A differential drive cannot move sideways, so with
        ``nonholonomic_prediction`` the increment is read as an arc (speed along the chord
        projected on the mid heading, vy = 0): a lateral match error then cannot become lateral
        velocity and run away. Speed and turn rate are clamped to what the base can do; a match
        that implies more is an error, and extrapolating it would carry the error forward."""
        p = self.params
        w = d[2] / dt
        if p.nonholonomic_prediction:
            half = 0.5 * d[2]
            vx = (d[0] * math.cos(half) + d[1] * math.sin(half)) / dt
            vy = 0.0
        else:
            vx = d[0] / dt
            vy = d[1] / dt
        sp = math.hypot(vx, vy)
        if sp > p.max_speed_mps:
            vx *= p.max_speed_mps / sp
            vy *= p.max_speed_mps / sp
        w = min(max(w, -p.max_turn_radps), p.max_turn_radps)
        return vx, vy, w

    def _reachable(self, v, t: float):
        """The velocity ``v`` (vx, vy, omega, base frame) bounded by what the robot can reach from
        the current estimate in ``t`` seconds (``max_accel_mps2``, ``max_angular_accel_radps2``):
        a match that implies more is a slide of the match (a corridor, space mapped before with
        the drift since), and as velocity it would carry the next prediction further off."""
        p = self.params
        vx, vy, w = v
        ox, oy, ow = self.velocity
        if p.max_accel_mps2 > 0.0:
            da = p.max_accel_mps2 * t
            vx = min(max(vx, ox - da), ox + da)
            vy = min(max(vy, oy - da), oy + da)
        if p.max_angular_accel_radps2 > 0.0:
            dw = p.max_angular_accel_radps2 * t
            w = min(max(w, ow - dw), ow + dw)
        return vx, vy, w

    def _refine(self, start, pts, n, top_level, prior_weight_translation=None):
        """Gauss-Newton from ``start`` on levels top_level .. 0 (one compiled call), with the
        prior at ``start`` (translation weight ``prior_weight_translation``, default the
        config's); returns (pose, quality at level 0)."""
        p = self.params
        prior = self._prior_buf
        prior[0], prior[1], prior[2] = start
        mm = self.matched_map
        kernels.match_levels(mm.values, mm.hit_means, mm.origin[0], mm.origin[1], mm.finest.resolution,
                             pts, n, prior, p.prior_weight_translation if prior_weight_translation is None else prior_weight_translation,
                             p.prior_weight_rotation, self._iters,
                             top_level, 3.0, 0.2, p.convergence_tol_cells, p.coarse_convergence_tol_cells,
                             self._degenerate_condition,
                             p.subcell_switch_cells, self._pose_buf,
                             self._stats)
        pose = self._pose_buf
        x, y, th = pose.tolist()
        return (x, y, th), _Quality(self._stats, n)

    def _judge(self, q: _Quality, pose, pts, n: int, min_fraction: float | None = None) -> str:
        """Lost, degenerate or tracking. A match is judged against what the map can explain:
        when most endpoints fall inside the grid and on occupied cells it is good; otherwise
        the endpoints are sorted (``kernels.match_support``) into those on occupied cells,
        those the map contradicts (in mapped space the pose says is empty, or behind a known
        wall their beam would have crossed) and those in space never observed (no evidence:
        new ground, or far walls mapped only where earlier rays hit them, as in a hall); the match is good when at least ``min_matched_points``
        endpoints are on walls and they are ``min_fraction`` (``min_match_fraction``) of the
        endpoints with evidence."""
        p = self.params
        frac = p.min_match_fraction if min_fraction is None else min_fraction
        if q.n_inside < 3 or q.info <= 1e-9:
            return LOST
        if not (q.inside >= p.min_inside_fraction and q.matched >= frac):
            mm = self.matched_map
            g = mm.finest
            sup = self._support
            kernels.match_support(g.value, g.marks, g.origin[0], g.origin[1], g.resolution, pts, n,
                                  pose[0], pose[1], pose[2], self.laser_pose[0], self.laser_pose[1], sup)
            on, against = sup[0], sup[1]
            # A map of one or two scans holds far walls as dots a beam apart, and a right pose
            # puts many endpoints between them, in cells a grazing ray marked free; a lost scan
            # is not inserted, so the map would stay that young: until it holds
            # judge_after_map_updates scans, the endpoints with evidence need only the plain
            # share on walls.
            mapped_frac = frac if mm.updates < p.judge_after_map_updates else max(frac, p.min_mapped_match_fraction)
            if on < p.min_matched_points or on < mapped_frac * (on + against):
                return LOST
        if q.condition < p.degenerate_condition:
            return DEGENERATE
        return TRACKING

    def _recover(self, pred, pts, n, dt):
        """Correlative search around the prediction on the second level (or the only one), then
        Gauss-Newton from the best cell down to the finest level."""
        p = self.params
        k = min(1, p.levels - 1)
        mm = self.matched_map
        g = mm.levels[k]
        # the longer since the last good match, the farther the robot may be from the prediction
        t_lost = self._time_since_good + self._elapsed(dt)
        lin = min(p.recovery_window_m + p.recovery_speed_mps * t_lost, p.recovery_max_window_m)
        ang = min(p.recovery_window_rad + p.recovery_turn_radps * t_lost, math.pi)
        stride = max(1, n // p.recovery_max_points)
        # cost = poses x points, kept within recovery_max_lookups: a wide window (lost for long)
        # is searched on a coarser level (cells and angle steps twice as large, an eighth of the
        # poses; Gauss-Newton then refines from that level down), and only beyond the top
        # level with fewer endpoints and finally a smaller window
        step = p.recovery_angle_step_rad
        points = (n + stride - 1) // stride

        def lookups(res, step):
            cells = 2.0 * lin / res + 1.0
            return cells * cells * (2.0 * ang / step + 1.0) * points

        while lookups(g.resolution, step) > p.recovery_max_lookups and k + 1 < p.levels:
            k += 1
            g = mm.levels[k]
            step *= 2.0
        if lookups(g.resolution, step) > p.recovery_max_lookups:
            points = max(60, int(points * p.recovery_max_lookups / lookups(g.resolution, step)))
            stride = max(stride, -(-n // points))
            points = (n + stride - 1) // stride
            over = lookups(g.resolution, step) / p.recovery_max_lookups
            if over > 1.0:
                lin = max(lin / over ** (1.0 / 3.0), g.resolution)
                ang = max(ang / over ** (1.0 / 3.0), step)
        c = np.asarray(pred, dtype=np.float64)
        kernels.correlative_search(g.value, g.origin[0], g.origin[1], g.resolution, pts, n, stride, c,
                                   lin, ang, step, p.recovery_distance_penalty, self._corr_out)
        start = (float(self._corr_out[0]), float(self._corr_out[1]), float(self._corr_out[2]))
        return self._refine(start, pts, n, k)

    def _presearch(self, pred, pts, n, dt):
        """A poor first match: a small correlative search round the prediction on the coarsest
        level (the window grows with the time since the last scan: the prediction's error does),
        then Gauss-Newton from its best pose down to the finest level."""
        p = self.params
        k = p.levels - 1
        g = self.matched_map.levels[k]
        lin = min(p.presearch_window_m + p.presearch_speed_mps * dt, p.recovery_max_window_m)
        ang = min(p.presearch_window_rad + p.presearch_turn_radps * dt, math.pi)
        stride = max(1, n // p.recovery_max_points)
        c = np.asarray(pred, dtype=np.float64)
        kernels.correlative_search(g.value, g.origin[0], g.origin[1], g.resolution, pts, n, stride, c,
                                   lin, ang, p.presearch_angle_step_rad, p.recovery_distance_penalty, self._corr_out)
        start = (float(self._corr_out[0]), float(self._corr_out[1]), float(self._corr_out[2]))
        return self._refine(start, pts, n, k)

    def _keep_inside(self, pose) -> None:
        """The map has no size limit: its grids are a window of ``size_cells`` round the robot,
        moved (``MultiResolutionMap.recentre``) once the robot comes within
        ``map_recentre_margin_m`` of an edge; what it leaves is kept for the whole map."""
        cx, cy = self.map.center
        half = 0.5 * self.map.finest.size * self.map.finest.resolution
        if max(abs(pose[0] - cx), abs(pose[1] - cy)) > half - self.params.map_recentre_margin_m:
            self.map.recentre((pose[0], pose[1]))
            self.recentres += 1

    def _standing(self) -> bool:
        """The constant-velocity model says the robot is at rest."""
        vx, vy, w = self.velocity
        return math.hypot(vx, vy) < 0.05 and abs(w) < 0.1

    def _needs_update(self, pose) -> bool:
        if self.last_update_pose is None:
            return True
        d = between(self.last_update_pose, pose)
        return (math.hypot(d[0], d[1]) >= self.params.map_update_distance_m
                or abs(d[2]) >= self.params.map_update_angle_rad)

    def _step_covariance(self, q: _Quality | None, status: str, odom_step):
        """The covariance this scan's increment adds to the odometry's (the matcher's frame; its
        six distinct entries xx, xy, xt, yy, yt, tt): what does not stay bounded by the map. A
        match fixes the pose against its map where its scan constrains it: its own millimetre
        jitter does not add up from scan to scan, and adds nothing. Along the weak direction of a
        match whose step the prediction held there (the kernel's subspace step,
        ``_degenerate_condition``: the scan did not constrain it) the pose moved as the
        prediction said, and that error adds up: with wheel odometry, a wheel's scale error
        persists, so over a stretch of L metres held the error grows as s L (s^2: the odometry's
        error per metre squared that ``OdometryTrust`` learned, both axes), not as the square
        root of the steps, and each step adds s^2 ((L + d)^2 - L^2). Without odometry (or before
        its error is learned) nothing is added: the constant-velocity model's error along a
        corridor has no measure here. A stretch ends with a match that constrains every direction (condition at least
        ``odometry_learn_condition``), or one that is not a plain match (lost, recovered)."""
        trust = self.odometry_trust
        if q is None or status not in (TRACKING, DEGENERATE) or q.condition >= self.params.odometry_learn_condition:
            self._held_m = 0.0
        if q is None or status not in (TRACKING, DEGENERATE) or not q.info > 0.0 or q.condition >= self._degenerate_condition:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        if odom_step is None or trust is None or trust.samples < trust.min_samples:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        ex, ey = _weak_eigenvector(q.h00, q.h01, q.h11)
        d = math.hypot(odom_step[0], odom_step[1])
        grow = 2.0 * trust.var_per_m2 * ((self._held_m + d) ** 2 - self._held_m ** 2)
        self._held_m += d
        return grow * ex * ex, grow * ex * ey, 0.0, grow * ey * ey, 0.0, 0.0

    def _accumulate(self, before, after, step) -> None:
        """The accumulated covariance carried from ``before`` to ``after`` (the compounding's
        Jacobian [[1, 0, a], [0, 1, b], [0, 0, 1]], a = -dy, b = dx) plus the step's own."""
        a, b = before[1] - after[1], after[0] - before[0]
        s00, s01, s02, s11, s12, s22 = self._odom_cov
        self._odom_cov = (s00 + 2.0 * a * s02 + a * a * s22 + step[0], s01 + a * s12 + b * s02 + a * b * s22 + step[1],
                          s02 + a * s22 + step[2], s11 + 2.0 * b * s12 + b * b * s22 + step[3], s12 + b * s22 + step[4],
                          s22 + step[5])

    @property
    def degenerate_condition_used(self) -> float:
        """The last scan's degenerate threshold: below it the prediction held the weak direction."""
        return self._degenerate_condition

    @property
    def held_m(self) -> float:
        """How far the odometry has held a direction the scan did not constrain, this stretch (m)."""
        return self._held_m

    @property
    def odom_covariance(self) -> np.ndarray:
        """The pose's covariance in the matcher's frame accumulated over its increments (3x3,
        m^2 / rad^2): as an odometry's pose covariance (REP 105's ``odom``) it grows with the
        travel, and the difference between two poses' is their increment's (AMCL's motion noise)."""
        s00, s01, s02, s11, s12, s22 = self._odom_cov
        return np.array([[s00, s01, s02], [s01, s11, s12], [s02, s12, s22]])

    def _covariance(self, q: _Quality) -> np.ndarray:
        """The finest level's covariance, in metres / radians (``kernels._judge_stats``:
        sigma^2 (H + prior)^-1, finite for a degenerate scan, plus a cell's uniform variance along
        a weak direction held only by the raster of walls running along it); the lost covariance
        when it is not finite."""
        cov = q.covariance()
        return self._lost_covariance() if cov is None else cov

    def _lost_covariance(self) -> np.ndarray:
        k = 1.0 + self._consecutive_lost
        return np.diag([0.25 * k, 0.25 * k, 0.1 * k])


__all__ = ["MatchResult", "ScanMatcher", "TRACKING", "RECOVERED", "LOST", "DEGENERATE"]
