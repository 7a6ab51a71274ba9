"""The seed's navigation controller (§5.6), differential-drive kinematics and duty-cycle model.

Pure functions of floats (no numpy needed, no I/O): the daemon runs them in "computer" mode and
the MCU emulator runs the very same code in "mcu" mode, so both give the same duty cycles.

Controller (eq. 5.4-5.6)::

    d_e     = hypot(x_pp - x_r, y_pp - y_r)
    theta_n = atan2(y_pp - y_r, x_pp - x_r)          (the seed writes atan; atan2 is the quadrant-correct one)
    theta_e = wrap(theta_n - theta_r)  in (-pi, pi]  (the short way round, see below)
    v       = Kv * d_e,   omega = Kw * theta_e

The short way (the seed's "special case"): the seed computed theta_e = theta_n - theta_r with both
angles in [-pi, pi], which is off by 2*pi whenever |theta_n - theta_r| > pi, so the robot turned
the long way; its fix moved the negative angle to [0, 2*pi) in exactly those cases. That equals
``wrap`` for every pair of wrapped inputs (``seed_heading_error`` reproduces it, the tests compare
all quadrant pairs); the wrap also stays right for unwrapped inputs (an odometry heading of 4 rad),
where the seed's rule does not, and it resolves the exact tie |theta_e| = pi to +pi.

Speed limits: v is never negative (the seed's controller only drives forwards; a target behind is
reached by turning first, which Kw * theta_e does). When v or omega exceeds its limit both are
scaled by the same factor, so the commanded arc (curvature omega / v) is kept: the robot follows
the same circle, only slower.

Kinematics (eq. 5.7-5.8): omega_r = (v + omega d / 2) / r, omega_l = (v - omega d / 2) / r.

Duty cycle (eq. 5.10): |DC| = m r |omega_wheel| + q, signed with the wheel's direction (negative =
reverse). The seed fitted it for 15 %..50 % and found that below 15 % the robot barely moves, so:

* a wheel asked for (practically) nothing, |r omega| < ``STOP_SPEED_MPS``, gets DC 0 -- stopped,
  not q (9.855 %, which would hum without moving);
* above dc_max both wheels are scaled down together (keeping their ratio, hence the curvature)
  until the faster one is at dc_max;
* below the dead band -- the faster wheel's DC under dc_min (the slowest speed that moves,
  m = 37.299, q = 9.855: 0.138 m/s) -- both wheels are scaled *up* together, the same way, until
  the faster one is at dc_min, so a slow request still moves the robot;
* a slower wheel still inside the dead band after that (only the slower one can be) cannot run at
  its speed. At least half-way to dc_min, both wheels are sped up together once more until it is
  at dc_min: the arc is kept, at most twice as fast and never past the commanded speed limit
  (when that would pass it, the slower wheel is rounded to the nearer of stopped and dc_min).
  Under half-way it stops: the robot pivots on it, the nearest motion to the request it can make
  without going faster still.

Why the arc is kept at the bottom too: the robot commanded below the dead band is the normal case
here (Kv * d_e is 0.05..0.2 m/s with the target T..T + spacing ahead). Raising each wheel to
dc_min on its own turned every request whose wheels were both under 0.138 m/s into driving
straight, and rounding the slower wheel alone up or down still drove straight for every small
heading correction: with the target L ahead, an offset from the path under about 0.93 L^2
(0.06 m at L = 0.25, 0.11 m at L = 0.35) was never corrected. The robot ran parallel to the path
by a T-dependent amount, and the seed's final test showed its measured-ideal RMSE flat from
T = 0.35 to 0.45 for that reason (tests/test_control_final_test_replay.py replays it). Keeping the
arc, the robot converges on every straight and only cuts the corners, more as T grows.

``wheel_speed_from_duty_cycle`` is the inverse with the dead band: |DC| < dc_min -> 0, otherwise
sign(DC) (|DC| - q) / (m r); above dc_max it extrapolates the fitted line (the sim's physics uses
it; the MCU never sends more than dc_max).
"""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi
STOP_SPEED_MPS = 1e-3  # wheel rim speed below which a wheel is simply stopped (m/s)


class ControlError(ValueError):
    """A non-finite or out-of-range input to a control formula."""


def _number(name: str, v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ControlError(f"{name} must be a number, got {v!r}") from None


def _finite(name: str, v) -> float:
    f = _number(name, v)
    if not math.isfinite(f):
        raise ControlError(f"{name} must be finite, got {f}")
    return f


def _positive(name: str, v) -> float:
    f = _finite(name, v)
    if f <= 0.0:
        raise ControlError(f"{name} must be > 0, got {f}")
    return f


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi] (same rule as ``amrd.geometry.wrap_angle``, kept here so the MCU code
    has no dependency outside this module)."""
    w = math.fmod(a + math.pi, TWO_PI)
    if w <= 0.0:
        w += TWO_PI
    return w - math.pi


def heading_error(theta_r: float, theta_n: float) -> float:
    """theta_e = wrap(theta_n - theta_r): the signed turn, the short way, in (-pi, pi]."""
    return wrap_angle(_finite("theta_n", theta_n) - _finite("theta_r", theta_r))


def seed_heading_error(theta_r: float, theta_n: float) -> float:
    """The seed's special-case code (§5.6), verbatim in logic, for comparison only."""
    if (theta_n < 0 and theta_r > math.pi + theta_n) or (theta_n > 0 and theta_r < -math.pi + theta_n):
        if theta_n < 0:
            theta_n = theta_n + TWO_PI
        if theta_r < 0:
            theta_r = theta_r + TWO_PI
    return theta_n - theta_r


def control_command(pose_xyt, target_xy, kv, kw, max_v, max_w) -> tuple[float, float]:
    """(v, omega) towards the target: eq. 5.4-5.6 with the short-way heading and the limits."""
    try:
        x, y, th = pose_xyt
        tx, ty = target_xy
    except (TypeError, ValueError):
        raise ControlError(f"pose must be (x, y, theta) and target (x, y), got {pose_xyt!r}, {target_xy!r}") from None
    x, y, th = _finite("pose x", x), _finite("pose y", y), _finite("pose theta", th)
    tx, ty = _finite("target x", tx), _finite("target y", ty)
    kv, kw = _positive("kv", kv), _positive("kw", kw)
    max_v, max_w = _positive("max_v", max_v), _positive("max_w", max_w)
    dx, dy = tx - x, ty - y
    d_e = math.hypot(dx, dy)
    if d_e == 0.0:
        return 0.0, 0.0
    theta_e = wrap_angle(math.atan2(dy, dx) - th)
    v = kv * d_e
    w = kw * theta_e
    scale = min(1.0, max_v / v, max_w / abs(w) if w != 0.0 else math.inf)
    return v * scale, w * scale


def wheel_speeds(v, omega, wheel_radius, axle_length) -> tuple[float, float]:
    """(omega_r, omega_l) in rad/s, eq. 5.8."""
    v, omega = _finite("v", v), _finite("omega", omega)
    r, d = _positive("wheel_radius", wheel_radius), _positive("axle_length", axle_length)
    return (v + omega * d / 2.0) / r, (v - omega * d / 2.0) / r


def body_speeds(omega_r, omega_l, wheel_radius, axle_length) -> tuple[float, float]:
    """(v, omega) from the wheel speeds, eq. 5.7 (the forward kinematics)."""
    wr, wl = _finite("omega_r", omega_r), _finite("omega_l", omega_l)
    r, d = _positive("wheel_radius", wheel_radius), _positive("axle_length", axle_length)
    return r * (wr + wl) / 2.0, r * (wr - wl) / d


def _check_model(wheel_radius, m, q, dc_min):
    r = _positive("wheel_radius", wheel_radius)
    m = _positive("m", m)
    q = _finite("q", q)
    dc_min = _finite("dc_min", dc_min)
    if q < 0 or dc_min < 0:
        raise ControlError(f"q and dc_min must be >= 0, got q={q}, dc_min={dc_min}")
    return r, m, q, dc_min


def _positive_or_inf(name: str, v) -> float:
    f = _number(name, v)
    if math.isnan(f) or f <= 0:
        raise ControlError(f"{name} must be > 0 (inf for no limit), got {f}")
    return f


def duty_cycles(omega_r, omega_l, wheel_radius, m, q, dc_min, dc_max, *,
                speed_limit_mps: float = math.inf) -> tuple[float, float]:
    """Signed duty cycles (%) for the right and left wheel, eq. 5.10 with the valid range.

    ``speed_limit_mps`` bounds the dead-band speed-up that keeps the arc: it never takes a wheel's
    rim speed past the commanded speed limit (a sharp turn at speed would otherwise be sped up to
    twice the speed asked for, up to dc_max). Give it the controller's ``max_linear_speed_mps``.
    """
    wr, wl = _finite("omega_r", omega_r), _finite("omega_l", omega_l)
    r, m, q, dc_min = _check_model(wheel_radius, m, q, dc_min)
    dc_max = _finite("dc_max", dc_max)
    limit = _positive_or_inf("speed_limit_mps", speed_limit_mps) / r  # the fastest wheel it allows
    if not dc_min < dc_max <= 100.0:
        raise ControlError(f"need dc_min < dc_max <= 100, got dc_min={dc_min}, dc_max={dc_max}")
    fastest = max(abs(wr), abs(wl))
    if fastest * r < STOP_SPEED_MPS:
        return 0.0, 0.0
    # the fastest wheel's speed that dc_max still reaches: scale both wheels together above it
    w_top = (dc_max - q) / (m * r)
    # the slowest wheel speed that moves (dc_min); none when q alone already reaches dc_min
    w_dead = max(0.0, (dc_min - q) / (m * r))
    if fastest > w_top:
        s = w_top / fastest
    elif fastest < w_dead:
        s = w_dead / fastest
    else:
        s = 1.0
    wr, wl = wr * s, wl * s
    fastest *= s
    slowest = min(abs(wr), abs(wl))
    # a slower wheel half-way into the dead band or more: both up together until it moves,
    # unless that passes dc_max or the speed limit (then it is rounded like any other, below)
    if 0.5 * w_dead <= slowest < w_dead and fastest * w_dead / slowest <= min(w_top, max(limit, w_dead)):
        s = w_dead / slowest
        wr, wl = wr * s, wl * s

    def one(w: float) -> float:
        a = abs(w)
        if a < w_dead:
            # cannot run at this speed: the nearer one it can have, stopped or dc_min
            if a < 0.5 * w_dead or a * r < STOP_SPEED_MPS:
                return 0.0
            return math.copysign(dc_min, w)
        if a * r < STOP_SPEED_MPS:
            return 0.0
        dc = min(max(m * r * a + q, dc_min), dc_max)
        return math.copysign(dc, w)

    return one(wr), one(wl)


def wheel_speed_from_duty_cycle(dc, wheel_radius, m, q, dc_min) -> float:
    """Steady wheel speed (rad/s, signed) a duty cycle gives: eq. 5.10 inverted, dead band below dc_min."""
    dc = _finite("dc", dc)
    r, m, q, dc_min = _check_model(wheel_radius, m, q, dc_min)
    if abs(dc) < dc_min or abs(dc) <= q:
        return 0.0
    return math.copysign((abs(dc) - q) / (m * r), dc)


def keyboard_keys(v, omega) -> tuple[int, int]:
    """The MCU's keyboard message for a teleop command (seed §3.1.1): the signs of v and omega
    (-1, 0, 1); the MCU drives its own fixed duty cycles for them (``keyboard_duty_cycles``)."""
    v, omega = _finite("v", v), _finite("omega", omega)
    return (int(math.copysign(1, v)) if abs(v) > 1e-6 else 0, int(math.copysign(1, omega)) if abs(omega) > 1e-6 else 0)


def keyboard_duty_cycles(linear: int, angular: int, linear_dc_pct: float, angular_dc_pct: float) -> tuple[float, float]:
    """(DCr, DCl) the MCU applies for keyboard keys (linear, angular): the linear duty cycle on both
    wheels, the angular one added on the right and taken from the left, within +-100 %."""
    r = linear * linear_dc_pct + angular * angular_dc_pct
    left = linear * linear_dc_pct - angular * angular_dc_pct
    return max(-100.0, min(100.0, r)), max(-100.0, min(100.0, left))


def keyboard_velocity(linear: int, angular: int, robot, firmware) -> tuple[float, float]:
    """(v, omega) the robot really drives for keyboard keys: the MCU's keyboard duty cycles
    (``firmware``: ``mcu.firmware``) through the inverse duty-cycle model of ``robot`` (dead band
    included). The seed platform's forward key is about 0.41 m/s, a turn key about 1.39 rad/s."""
    dcr, dcl = keyboard_duty_cycles(linear, angular, firmware.keyboard_linear_dc_pct, firmware.keyboard_angular_dc_pct)
    m = robot.duty_cycle
    wr = wheel_speed_from_duty_cycle(dcr, robot.wheel_radius_m, m.m, m.q, m.dc_min_pct)
    wl = wheel_speed_from_duty_cycle(dcl, robot.wheel_radius_m, m.m, m.q, m.dc_min_pct)
    return body_speeds(wr, wl, robot.wheel_radius_m, robot.axle_length_m)


def dead_band_speed_mps(robot) -> float:
    """The slowest ground speed a wheel runs at (m/s): the duty cycle's dc_min through the model of
    ``robot`` (``robot.duty_cycle``); a slower request is sped up to it (``duty_cycles``)."""
    dc = robot.duty_cycle
    return max(0.0, (dc.dc_min_pct - dc.q) / dc.m)
