"""Footprint, zones and time to collision for the collision monitor (pure numpy, no I/O).

Everything is in ``base_link``: x forward, y left, metres. The footprint is the seed robot's
rectangle ``x in [-rear, front], y in [-half_width, half_width]`` (``robot.footprint``).

Zones (Nav2 collision_monitor's stop and slow-down polygons, shaped by the command): the
footprint extended by ``ahead`` in the direction of travel (the front for v > 0, the rear for
v < 0) and by ``side`` on both sides; turning in place, the footprint grown by ``side`` all round.
A zone acts when at least ``min_points`` scan points lie inside it.

Approach (Nav2's ``approach`` action): the footprint is moved along the commanded arc (constant v
and omega) in steps of ``dt`` up to ``horizon``; the time to collision is the first step at which
``min_points`` points are inside it (``inf`` when none within the horizon).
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


def footprint_rect(front_m: float, rear_m: float, half_width_m: float) -> Rect:
    for name, v in (("front_m", front_m), ("rear_m", rear_m), ("half_width_m", half_width_m)):
        if not (math.isfinite(v) and v > 0):
            raise ZoneError(f"footprint {name} must be a finite number > 0, got {v!r}")
    return Rect(-float(rear_m), float(front_m), -float(half_width_m), float(half_width_m))


def zone_rect(footprint: Rect, v: float, ahead_m: float, side_m: float) -> Rect:
    """The footprint extended by ``ahead_m`` towards the motion (sign of v) and ``side_m`` sideways."""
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
    if len(near) < min_points:
        return math.inf
    n = max(1, int(math.ceil(horizon_s / dt_s - 1e-9)))
    times = dt_s * np.arange(1, n + 1)
    poses = arc_poses(v, w, times)
    # each point in the robot's frame at each pose: R(-theta) (p - t)
    c, s = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
    dx = near[None, :, 0] - poses[:, 0:1]
    dy = near[None, :, 1] - poses[:, 1:2]
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    inside = (lx >= footprint.x_min) & (lx <= footprint.x_max) & (ly >= footprint.y_min) & (ly <= footprint.y_max)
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


def judge(pts: np.ndarray, footprint: Rect, v: float, w: float, z: CollisionMonitorConfig) -> Judgement:
    """The scale for command (v, omega) given the scan points ``pts`` (base_link) and the zones of
    the ``collision_monitor`` section ``z``: stop zone ->
    0; approach under ``stop_time_to_collision_s`` -> 0, under ``time_before_collision_s`` ->
    ttc / time_before_collision_s; slow-down zone -> ``slowdown_ratio``; the smallest wins."""
    if len(pts):
        d = footprint.distance(pts)
        i = int(np.argmin(d))
        closest, dmin = (float(pts[i, 0]), float(pts[i, 1])), float(d[i])
    else:
        closest, dmin = (math.nan, math.nan), math.inf
    moving = abs(v) > 1e-9 or abs(w) > 1e-9
    if not moving:
        return Judgement("clear", "none", 1.0, closest, dmin, math.inf, "")
    stop = zone_rect(footprint, v, z.stop_ahead_m, z.stop_side_m)
    n_stop = int(stop.contains(pts).sum()) if len(pts) else 0
    if n_stop >= z.min_points:
        return Judgement("stopped", "stop", 0.0, closest, dmin, 0.0,
                         f"{n_stop} scan points in the stop zone, closest {dmin:.2f} m from the footprint")
    ttc = math.inf
    if z.approach:
        ttc = time_to_collision(pts, footprint, v, w, z.time_before_collision_s, z.simulation_time_step_s, z.min_points)
        if ttc < z.stop_time_to_collision_s:
            return Judgement("stopped", "approach", 0.0, closest, dmin, ttc, f"collision in {ttc:.2f} s along the commanded arc")
    scale, zone, reason = 1.0, "none", ""
    if ttc < z.time_before_collision_s:
        scale, zone, reason = ttc / z.time_before_collision_s, "approach", f"collision in {ttc:.2f} s along the commanded arc"
    slow = zone_rect(footprint, v, z.slowdown_ahead_m, z.slowdown_side_m)
    n_slow = int(slow.contains(pts).sum()) if len(pts) else 0
    if n_slow >= z.min_points and z.slowdown_ratio < scale:
        scale, zone, reason = z.slowdown_ratio, "slowdown", f"{n_slow} scan points in the slow-down zone"
    return Judgement("clear" if scale >= 1.0 else "slowing", zone, scale, closest, dmin, ttc, reason)
