"""Footprint, zones and time to collision for the collision monitor (pure numpy, no I/O).

Everything is in ``base_link``: x forward, y left, metres. The footprint is the seed robot's
rectangle ``x in [-rear, front], y in [-half_width, half_width]`` (``robot.footprint``).

Zones (Nav2 collision_monitor's stop and slow-down polygons, shaped by the command): what the
footprint sweeps when it moves along the commanded arc (constant v and omega) until its
fastest-moving point has travelled ``ahead - side``, grown by ``side`` all round; straight ahead
that is the footprint extended by ``ahead`` in the direction of travel and by ``side`` on both
sides (Nav2's polygon), turning in place it is the turning footprint's sweep. A scan point is in
a zone only when the motion brings the footprint nearer to it (its signed distance from the
moved footprint falls below the present one): an obstacle the command moves away from (behind a
robot driving forward, beside a robot turning away from it, touching a robot that backs off) is
not what that command can hit. A zone acts when at least ``min_points`` scan points are in it.

The stop zone's reach grows with the command's speed (``stop_reach_m``): what the robot keeps
free at standstill speed plus what it travels before its wheels are at rest, so a robot creeping
to a goal near a wall is not held by the reach it needs at full speed.

Approach (Nav2's ``approach`` action): the footprint is moved along the commanded arc in steps of
``dt`` up to ``horizon``; the time to collision is the first step at which ``min_points`` points
(outside the footprint now) are inside it (``inf`` when none within the horizon).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..config.collision_monitor import CollisionMonitorConfig


class ZoneError(ValueError):
    """A malformed footprint, zone or point array."""


@dataclasses.dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle in base_link."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float

    def contains(self, pts: np.ndarray) -> np.ndarray:
        """Boolean mask of the (N, 2) points inside (edges included)."""
        x, y = pts[:, 0], pts[:, 1]
        return (x >= self.x_min) & (x <= self.x_max) & (y >= self.y_min) & (y <= self.y_max)

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance of each point from the rectangle (0 inside)."""
        dx = np.maximum(np.maximum(self.x_min - pts[:, 0], pts[:, 0] - self.x_max), 0.0)
        dy = np.maximum(np.maximum(self.y_min - pts[:, 1], pts[:, 1] - self.y_max), 0.0)
        return np.hypot(dx, dy)

    def signed_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Signed distance of the points (x, y), any shape, from the rectangle's boundary:
        positive outside, minus the depth inside."""
        dx = np.maximum(self.x_min - x, x - self.x_max)
        dy = np.maximum(self.y_min - y, y - self.y_max)
        return np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0)) + np.minimum(np.maximum(dx, dy), 0.0)

    @property
    def corners(self) -> np.ndarray:
        return np.array([[self.x_min, self.y_min], [self.x_min, self.y_max], [self.x_max, self.y_min], [self.x_max, self.y_max]])


def footprint_rect(front_m: float, rear_m: float, half_width_m: float) -> Rect:
    for name, v in (("front_m", front_m), ("rear_m", rear_m), ("half_width_m", half_width_m)):
        if not (math.isfinite(v) and v > 0):
            raise ZoneError(f"footprint {name} must be a finite number > 0, got {v!r}")
    return Rect(-float(rear_m), float(front_m), -float(half_width_m), float(half_width_m))


def zone_rect(footprint: Rect, v: float, ahead_m: float, side_m: float) -> Rect:
    """The footprint extended by ``ahead_m`` towards the motion (sign of v) and ``side_m`` sideways:
    the zone of a straight command (``in_swept_zone`` with omega = 0 holds the same points, less
    those the motion leaves behind)."""
    if not (ahead_m >= 0 and side_m >= 0):
        raise ZoneError(f"zone margins must be >= 0, got ahead {ahead_m}, side {side_m}")
    f = footprint
    if v > 0:
        return Rect(f.x_min, f.x_max + ahead_m, f.y_min - side_m, f.y_max + side_m)
    if v < 0:
        return Rect(f.x_min - ahead_m, f.x_max, f.y_min - side_m, f.y_max + side_m)
    return Rect(f.x_min - side_m, f.x_max + side_m, f.y_min - side_m, f.y_max + side_m)


def scan_to_base(angle: np.ndarray, rng: np.ndarray, mount_x: float, mount_y: float, mount_theta: float,
                 range_min: float = 0.0, range_max: float = math.inf) -> np.ndarray:
    """Laser points (angle, range in the laser frame) as (N, 2) points in base_link; readings
    outside [range_min, range_max] or not finite are dropped."""
    a = np.asarray(angle, dtype=np.float64)
    r = np.asarray(rng, dtype=np.float64)
    if a.shape != r.shape or a.ndim != 1:
        raise ZoneError(f"scan angle and range must be 1-D arrays of one length, got {a.shape} and {r.shape}")
    ok = np.isfinite(a) & np.isfinite(r) & (r >= range_min) & (r <= range_max)
    a, r = a[ok] + mount_theta, r[ok]
    return np.column_stack((mount_x + r * np.cos(a), mount_y + r * np.sin(a)))


def arc_poses(v: float, w: float, times: np.ndarray) -> np.ndarray:
    """(T, 3) poses (x, y, theta) reached at ``times`` from the origin with constant (v, omega)."""
    t = np.asarray(times, dtype=np.float64)
    th = w * t
    if abs(w) < 1e-9:
        return np.column_stack((v * t, np.zeros_like(t), th))
    r = v / w
    return np.column_stack((r * np.sin(th), r * (1.0 - np.cos(th)), th))


#: Largest travel of any footprint point between two poses of a swept zone (m). Below the
#: smallest margin that makes sense (a few cm), so no point on the way falls between two poses.
SWEEP_STEP_M = 0.02


def _moved_signed_distance(pts: np.ndarray, footprint: Rect, poses: np.ndarray) -> np.ndarray:
    """(T, N) signed distance of each point from the footprint at each pose (x, y, theta)."""
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    dx = pts[None, :, 0] - poses[:, 0:1]
    dy = pts[None, :, 1] - poses[:, 1:2]
    return footprint.signed_distance(c * dx + s * dy, -s * dx + c * dy)


def moved_signed_distance(pts: np.ndarray, footprint: Rect, poses: np.ndarray) -> np.ndarray:
    """(T, N) signed distance of each (N, 2) point from the footprint moved to each (T, 3) pose."""
    return _moved_signed_distance(pts, footprint, poses)


def in_swept_zone(pts: np.ndarray, footprint: Rect, v: float, w: float, ahead_m: float, side_m: float,
                  step_m: float = SWEEP_STEP_M) -> np.ndarray:
    """Mask of the (N, 2) points in the zone of command (v, omega): the footprint moved along the
    arc until its fastest point has travelled ``ahead_m - side_m`` comes within ``side_m`` of
    the point, and nearer to it than the footprint is now. No motion: no point."""
    if not (ahead_m >= 0 and side_m >= 0):
        raise ZoneError(f"zone margins must be >= 0, got ahead {ahead_m}, side {side_m}")
    mask = np.zeros(len(pts), dtype=bool)
    corners = footprint.corners
    # a point (x, y) of the body moves at (v - omega y, omega x); the fastest is a corner
    speed = float(np.max(np.hypot(v - w * corners[:, 1], w * corners[:, 0])))
    if speed < 1e-9 or len(pts) == 0:
        return mask
    reach = max(ahead_m - side_m, 0.0)
    travel = reach if reach > 0 else step_m  # no reach: one step only tells which way it closes in
    radius = float(np.max(np.hypot(corners[:, 0], corners[:, 1])))
    near = np.nonzero(np.hypot(pts[:, 0], pts[:, 1]) <= radius + travel + side_m)[0]
    if len(near) == 0:
        return mask
    n = max(1, int(math.ceil(travel / step_m - 1e-9)))
    poses = arc_poses(v, w, (travel / speed) * np.arange(0, n + 1) / n)
    d = _moved_signed_distance(pts[near], footprint, poses)
    now, closest = d[0], d[1:].min(axis=0)
    mask[near] = ((closest if reach > 0 else now) <= side_m) & (closest < now - 1e-12)
    return mask


def time_to_collision(pts: np.ndarray, footprint: Rect, v: float, w: float, horizon_s: float, dt_s: float,
                      min_points: int = 1) -> float:
    """First time (s, a multiple of ``dt_s``) at which the footprint moved along the arc (v, omega)
    holds ``min_points`` of ``pts``; ``inf`` when none within ``horizon_s`` (or no motion)."""
    if not (horizon_s > 0 and dt_s > 0):
        raise ZoneError(f"horizon and step must be > 0, got {horizon_s}, {dt_s}")
    if (abs(v) < 1e-9 and abs(w) < 1e-9) or len(pts) == 0:
        return math.inf
    # only points the footprint can reach within the horizon matter
    reach = abs(v) * horizon_s + math.hypot(max(-footprint.x_min, footprint.x_max), max(-footprint.y_min, footprint.y_max))
    near = pts[np.hypot(pts[:, 0], pts[:, 1]) <= reach]
    # a point inside the footprint now is a contact, not a collision ahead: the stop zone judges
    # whether the command drives into it or away
    near = near[footprint.distance(near) > 0.0]
    if len(near) < min_points:
        return math.inf
    n = max(1, int(math.ceil(horizon_s / dt_s - 1e-9)))
    times = dt_s * np.arange(1, n + 1)
    poses = arc_poses(v, w, times)
    inside = _moved_signed_distance(near, footprint, poses) <= 0.0
    hits = np.nonzero(inside.sum(axis=1) >= min_points)[0]
    return math.inf if len(hits) == 0 else float(times[hits[0]])


@dataclasses.dataclass(frozen=True)
class Judgement:
    """What the monitor does with one command: ``scale`` 0 is a stop."""

    state: str          # clear, slowing, stopped
    zone: str           # none, slowdown, approach, stop
    scale: float
    closest_xy: tuple[float, float]
    closest_distance_m: float
    time_to_collision_s: float
    reason: str


def fastest_point_speed(footprint: Rect, v: float, w: float) -> float:
    """Speed (m/s) of the footprint's fastest point (a corner) under (v, omega)."""
    c = footprint.corners
    return float(np.max(np.hypot(v - w * c[:, 1], w * c[:, 0])))


def stop_reach_m(speed_mps: float, z: CollisionMonitorConfig, floor_speed_mps: float = 0.0,
                 late_s: float = 0.0) -> float:
    """The stop zone's reach for a command whose fastest footprint point moves at ``speed_mps``:
    ``stop_ahead_min_m`` plus what the robot travels in ``reaction_time_s`` at that speed (never
    below ``floor_speed_mps``, the duty-cycle dead band's, when it moves at all), at most
    ``stop_ahead_m`` (Nav2's velocity polygons, as one rule instead of a table). ``late_s``: the
    chain's measured lateness beyond what ``reaction_time_s`` holds (``reaction_latency_s``): the
    robot travels that much longer before the wheels stop, so both the reach and its cap grow by
    what it covers at that speed."""
    s = max(abs(speed_mps), floor_speed_mps) if abs(speed_mps) > 1e-9 else 0.0
    late = max(0.0, late_s)
    return min(z.stop_ahead_m + s * late, z.stop_ahead_min_m + s * (z.reaction_time_s + late))


def judge(pts: np.ndarray, footprint: Rect, v: float, w: float, z: CollisionMonitorConfig, *,
          closing: np.ndarray | None = None, floor_speed_mps: float = 0.0, half_axle_m: float = 0.0,
          late_s: float = 0.0) -> Judgement:
    """The scale for command (v, omega) given the scan points ``pts`` (base_link) and the zones of
    the ``collision_monitor`` section ``z``: stop zone (its reach from the command's speed,
    ``stop_reach_m``) -> 0; approach under ``stop_time_to_collision_s`` -> 0, under
    ``time_before_collision_s`` -> ttc / time_before_collision_s; slow-down zone ->
    ``slowdown_ratio``; the smallest wins. ``closing``: the predicted points of those closing in
    (``amrd.safety.closing``), judged in the stop and slow-down zones with ``pts``.

    ``floor_speed_mps`` (the duty-cycle dead band's ground speed, > 0) with ``half_axle_m``: a
    scale that would put the faster wheel (``|v| + |omega| half_axle_m``) under the dead band is
    raised to it (never above 1), since the wheels cannot run slower (the duty-cycle conversion
    speeds such a command up to the dead band): the command says what the wheels do. An
    approach so floored meets its obstacle sooner than ``time_before_collision_s`` (never sooner
    than ``stop_time_to_collision_s``, which stops): at the dead band's 0.138 m/s that is an
    obstacle within 0.14 m along the arc, which the stop zone's reach (0.16 m at that speed)
    already stops.

    ``late_s`` (the monitor's measured lateness of the chain beyond ``reaction_latency_s``, s): the
    command reaches the wheels that much later, so the stop zone reaches further (``stop_reach_m``)
    and the approach stops under ``stop_time_to_collision_s + late_s``: a collision sooner than
    that along the arc comes before a stop sent now takes hold."""
    if len(pts):
        d = footprint.distance(pts)
        i = int(np.argmin(d))
        closest, dmin = (float(pts[i, 0]), float(pts[i, 1])), float(d[i])
    else:
        closest, dmin = (math.nan, math.nan), math.inf
    moving = abs(v) > 1e-9 or abs(w) > 1e-9
    if not moving:
        return Judgement("clear", "none", 1.0, closest, dmin, math.inf, "")
    zone_pts = pts if closing is None or len(closing) == 0 else np.concatenate((pts, closing))
    n_pred = 0 if closing is None else len(closing)
    late = max(0.0, late_s)
    reach = stop_reach_m(fastest_point_speed(footprint, v, w), z, floor_speed_mps, late)
    in_stop = in_swept_zone(zone_pts, footprint, v, w, reach, z.stop_side_m)
    n_stop = int(in_stop.sum())
    if n_stop >= z.min_points:
        n_close = int(in_stop[len(pts):].sum()) if n_pred else 0
        why = f"{n_stop} scan points in the stop zone ({reach:.2f} m ahead), closest {dmin:.2f} m from the footprint"
        if n_close:
            why += f"; {n_close} of them where points closing in will be in {z.reaction_time_s + late:.2g} s"
        if late > 0.0:
            why += f" (the chain {late:.2f} s late)"
        return Judgement("stopped", "stop", 0.0, closest, dmin, 0.0, why)
    ttc = math.inf
    if z.approach:
        ttc = time_to_collision(pts, footprint, v, w, z.time_before_collision_s, z.simulation_time_step_s, z.min_points)
        if ttc < z.stop_time_to_collision_s + late:
            why = f"collision in {ttc:.2f} s along the commanded arc"
            if late > 0.0:
                why += f" (the chain {late:.2f} s late)"
            return Judgement("stopped", "approach", 0.0, closest, dmin, ttc, why)
    scale, zone, reason = 1.0, "none", ""
    if ttc < z.time_before_collision_s:
        scale, zone, reason = ttc / z.time_before_collision_s, "approach", f"collision in {ttc:.2f} s along the commanded arc"
    n_slow = int(in_swept_zone(zone_pts, footprint, v, w, z.slowdown_ahead_m, z.slowdown_side_m).sum())
    if n_slow >= z.min_points and z.slowdown_ratio < scale:
        scale, zone, reason = z.slowdown_ratio, "slowdown", f"{n_slow} scan points in the slow-down zone"
    wheel = abs(v) + abs(w) * half_axle_m
    if zone != "none" and floor_speed_mps > 0.0 and wheel * scale < floor_speed_mps:
        scale = min(1.0, floor_speed_mps / wheel)
        reason += f" (scaled to the duty-cycle dead band, {floor_speed_mps:.3f} m/s: the slowest the wheels run)"
    return Judgement("slowing" if zone != "none" else "clear", zone, scale, closest, dmin, ttc, reason)
