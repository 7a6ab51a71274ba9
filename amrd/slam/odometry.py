"""Wheel odometry for the live scan matcher: the MCU's wheel speeds integrated into a pose.

The MCU reports its wheel speeds (the ``omega_wheels`` frame of ``mcu/feedback``, seed Table 3.2 message 12:
``omega_right``, ``omega_left`` in rad/s) at the UART feedback rate. ``WheelOdometry`` integrates
them with the differential-drive kinematics (seed eq. 5.7-5.8: v = r (wR + wL) / 2,
omega = r (wR - wL) / d), each interval with the mean of its two end samples and along an arc, and
answers the pose at a scan's stamp (``pose_at``), interpolated between samples or extrapolated
a little past the last one. The matcher only uses increments between two scans, so the frame of
the integrated pose is arbitrary; a gap in the feedback longer than ``max_gap_s`` starts a new
``segment`` (the motion across the gap is unknown, and an increment across it would be a guess),
and ``pose_at`` says which segment a pose belongs to.

Pure numerics: no I/O, no bus; the ``scan_matcher`` service feeds it.
"""

from __future__ import annotations

import collections
import math
from typing import Any

from ..geometry import compose


class OdometryError(ValueError):
    """A wheel-speed sample that cannot be used (names what was wrong)."""


class WheelOdometry:
    def __init__(self, wheel_radius_m: float, axle_length_m: float, *, max_gap_s: float,
                 max_extrapolation_s: float, history_s: float = 3.0) -> None:
        if not (wheel_radius_m > 0.0 and axle_length_m > 0.0):
            raise ValueError(f"wheel radius and axle length must be > 0, got {wheel_radius_m}, {axle_length_m}")
        self.r = float(wheel_radius_m)
        self.d = float(axle_length_m)
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.history_s = float(history_s)
        self.segment = 0
        self.samples = 0
        self.out_of_order = 0
        self.gaps = 0
        # (stamp, x, y, theta, v, omega): the integrated pose at each sample and the body speed there
        self._hist: collections.deque[tuple[float, float, float, float, float, float]] = collections.deque()

    def add(self, stamp: float, omega_right: Any, omega_left: Any) -> None:
        """One wheel-speed sample. Raises ``OdometryError`` for non-finite values; a sample older
        than the last one is counted (``out_of_order``) and ignored."""
        vals = (stamp, omega_right, omega_left)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals):
            raise OdometryError(f"wheel speeds need finite numbers (stamp, omega_right, omega_left), got {vals!r}")
        t, wr, wl = float(stamp), float(omega_right), float(omega_left)
        v = 0.5 * self.r * (wr + wl)
        w = self.r * (wr - wl) / self.d
        h = self._hist
        if h and t <= h[-1][0]:
            self.out_of_order += 1
            return
        self.samples += 1
        if not h or t - h[-1][0] > self.max_gap_s:
            if h:
                self.gaps += 1
                self.segment += 1
                h.clear()
            h.append((t, 0.0, 0.0, 0.0, v, w))
            return
        t0, x, y, th, v0, w0 = h[-1]
        x, y, th = _arc(x, y, th, 0.5 * (v0 + v), 0.5 * (w0 + w), t - t0)
        h.append((t, x, y, th, v, w))
        while len(h) > 2 and h[-1][0] - h[1][0] > self.history_s:
            h.popleft()

    def pose_at(self, stamp: float) -> tuple[int, tuple[float, float, float]] | None:
        """(segment, pose) at ``stamp``: interpolated between the samples around it, or carried on
        with the last sample's speeds up to ``max_extrapolation_s`` after it; None when ``stamp``
        is before the kept history or too far after the last sample (no odometry for it)."""
        h = self._hist
        if not h or not math.isfinite(stamp):
            return None
        last = h[-1]
        if stamp >= last[0]:
            if stamp - last[0] > self.max_extrapolation_s:
                return None
            return self.segment, _arc(last[1], last[2], last[3], last[4], last[5], stamp - last[0])
        if stamp < h[0][0]:
            return None
        # the newest sample at or before stamp (the deque is short: a few seconds at 50 Hz)
        i = len(h) - 2
        while h[i][0] > stamp:
            i -= 1
        a, b = h[i], h[i + 1]
        # the same arc the integration took over this interval, cut at stamp
        return self.segment, _arc(a[1], a[2], a[3], 0.5 * (a[4] + b[4]), 0.5 * (a[5] + b[5]), stamp - a[0])


def _finite(p) -> bool:
    return len(p) == 3 and all(isinstance(v, (int, float)) and math.isfinite(v) for v in p)


def _arc(x: float, y: float, th: float, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Pose after driving (v, omega) for dt from (x, y, th): the chord along the mid heading."""
    dth = w * dt
    s = v * dt
    if abs(dth) > 1e-9:
        s *= math.sin(0.5 * dth) / (0.5 * dth)  # chord of the arc
    mid = th + 0.5 * dth
    return x + s * math.cos(mid), y + s * math.sin(mid), math.atan2(math.sin(th + dth), math.cos(th + dth))




class OdometryTrust:
    """How far to trust odometry increments against the scan match, learned from the log itself.

    A scan match is precise along the directions its scan constrains and weak along the others
    (a corridor: along it). With the condition c of the match's translation Hessian (its weak
    eigenvalue over its strong one), the match's variance along the weak direction is about
    ``match_sigma_m**2 / c``, ``match_sigma_m`` its precision along the strong one. The
    odometry's variance per step is learned here: the squared difference between the
    odometry's increment and the match's over a baseline of ``baseline_m`` travelled, in the
    frame of its start, per metre squared (running means of both over about ``window``
    baselines, their ratio), from matches that constrain every direction (condition at least
    ``learn_condition``: only then is the match's increment the better of the two everywhere),
    starting from ``prior_per_m``; used from ``min_samples`` baselines on.
    ``degenerate_condition`` says below which condition the odometry is the better along the
    weak direction, so that the matcher holds the pose there at the odometry's prediction
    (the kernel's degenerate step): ``match_sigma_m**2`` over the odometry's variance for this
    step, within [``floor``, ``ceiling``]. Good odometry (a simulated 2 % scale error) so holds
    a corridor that the match would slide along; poor odometry (ACES: a step's increment off by
    about 15 % along the motion) leaves the threshold at the floor, the match's own.
    Pure numerics, no I/O.
    """

    def __init__(self, match_sigma_m: float, *, learn_condition: float, prior_per_m: float = 0.5,
                 window: int = 10, min_samples: int = 2, min_step_m: float = 0.005, baseline_m: float = 0.5) -> None:
        if not (match_sigma_m > 0.0 and prior_per_m > 0.0 and window >= 1 and min_step_m > 0.0 and baseline_m > 0.0):
            raise ValueError(f"odometry trust: match_sigma_m, prior_per_m, min_step_m, baseline_m must be > 0 and "
                             f"window >= 1, got {match_sigma_m}, {prior_per_m}, {min_step_m}, {baseline_m}, {window}")
        self.match_var = float(match_sigma_m) ** 2
        self.var_per_m2 = float(prior_per_m) ** 2  # the odometry's variance per step / (step length)^2
        self.learn_condition = float(learn_condition)
        self.window = int(window)
        self.min_samples = max(1, min(int(min_samples), self.window))
        self.min_step_m = float(min_step_m)
        self.baseline_m = float(baseline_m)
        self.samples = 0
        self._err2 = 0.0  # running means over the baselines: squared difference, squared length
        self._len2 = 0.0
        self.break_chain()

    def break_chain(self) -> None:
        """Start the next baseline afresh (a scan with no usable increment: lost, no odometry)."""
        self._odom_chain = (0.0, 0.0, 0.0)
        self._match_chain = (0.0, 0.0, 0.0)
        self._chain_m = 0.0

    def update(self, odom_step, match_step, condition: float) -> None:
        """One scan's odometry increment and the match's (robot frame, x, y, theta) and the
        match's condition. Both are chained over consecutive well-conditioned matches until the
        odometry has travelled ``baseline_m``; the chains' difference is one sample (a less well
        conditioned match breaks the chain). Over a baseline the odometry's error has grown while
        the match's stays its own few millimetres against the map; step by step the match's
        jitter (and a turn in place: millimetres of noise over a step of millimetres) read as an
        odometry 10-40 % off a step, which kept the pose free along the hospital's corridors."""
        if condition < self.learn_condition or not (_finite(odom_step) and _finite(match_step)):
            self.break_chain()
            return
        self._odom_chain = compose(self._odom_chain, odom_step)
        self._match_chain = compose(self._match_chain, match_step)
        self._chain_m += math.hypot(odom_step[0], odom_step[1])
        if self._chain_m < self.baseline_m:
            return
        o, m = self._odom_chain, self._match_chain
        e2 = 0.5 * ((o[0] - m[0]) ** 2 + (o[1] - m[1]) ** 2)
        self.samples += 1
        a = 1.0 / min(self.samples, self.window)
        self._err2 += a * (e2 - self._err2)
        self._len2 += a * (self._chain_m ** 2 - self._len2)
        self.var_per_m2 = self._err2 / self._len2
        self.break_chain()

    def variance(self, step_m: float) -> float:
        """The odometry's variance (m^2, per axis) of a step this long, learned."""
        return self.var_per_m2 * max(step_m, self.min_step_m) ** 2

    def degenerate_condition(self, odom_step, floor: float, ceiling: float) -> float:
        """Below this condition the odometry holds the weak direction of this step's match."""
        if self.samples < self.min_samples:
            return floor
        c = self.match_var / max(self.variance(math.hypot(odom_step[0], odom_step[1])), 1e-12)
        return min(max(c, floor), ceiling)


__all__ = ["OdometryError", "WheelOdometry", "OdometryTrust"]
