"""Control laws: (pose, path, what the tracker says, obstacle distance) -> (v, omega).

The controller service holds one ``ControlLaw`` (``controller.law``), as Nav2's controller server
holds one controller plugin. The tracker (``amrd.control.tracker``) still decides which path point
is the target and when the goal is reached; a law decides how to drive.

* ``seed_p`` (``SeedP``): the seed's proportional controller (§5.6, eq. 5.4-5.6) towards the
  tracker's target -- the default and the final test's.
* ``rpp`` (``RegulatedPurePursuit``): Nav2's regulated pure pursuit. The carrot is where the path
  leaves the circle of radius ``lookahead`` around the robot (interpolated on the segment that
  crosses it, searching forward from the robot's projection on the path, so progress is monotone);
  curvature kappa = 2 y_c / L^2 of the carrot in the robot's frame; the linear speed
  ``desired_linear_speed_mps``, at most ``lookahead / min_lookahead_time_s`` (Nav2 scales the
  look-ahead with the speed, ``lookahead_time``; here the look-ahead is given -- T -- so the speed
  is bounded instead), is regulated down by the curvature (radius below
  ``min_radius_m``: v *= radius / min_radius_m), by the distance to the nearest obstacle of the
  obstacle layer (closer than ``cost_scaling_dist_m``: v *= gain * d / cost_scaling_dist_m), not
  below ``min_speed_mps``, and near the end of the path by the distance left (closer than
  ``approach_scaling_dist_m``: v *= d_left / approach_scaling_dist_m, not below
  ``min_approach_speed_mps``); omega = v * kappa. A carrot more than ``rotate_min_angle_rad`` off
  the heading is turned to in place first (``rotate_speed_radps``). Speed limits scale v and omega
  together (the arc is kept).

Pure numpy/floats, no I/O.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..config.nav import RppConfig
from .controller import ControlError, control_command


@dataclasses.dataclass(frozen=True)
class LawInput:
    pose: tuple[float, float, float]     # (x, y, theta) in the path's frame
    target: tuple[float, float]          # the tracker's target point
    distance_left_m: float               # along the path to its end
    obstacle_distance_m: float = math.inf  # nearest obstacle of the obstacle layer from base_link


@dataclasses.dataclass(frozen=True)
class LawOutput:
    v_mps: float
    omega_radps: float
    carrot: tuple[float, float]          # the point the law drove to (for plots and tracker/target)


class ControlLaw(abc.ABC):
    """One way of turning the tracked path into a body velocity."""

    name: ClassVar[str] = ""

    def reset(self, points: np.ndarray) -> None:  # noqa: B027 - a law without path state needs nothing here
        """A new path (N x 2, finite); the tracker has validated it."""

    @abc.abstractmethod
    def command(self, inp: LawInput) -> LawOutput:
        """(v, omega) for this cycle."""


def limit_arc(v: float, w: float, max_v: float, max_w: float) -> tuple[float, float]:
    """Both scaled by one factor so that |v| <= max_v and |omega| <= max_w (the arc is kept)."""
    s = 1.0
    if abs(v) > max_v:
        s = min(s, max_v / abs(v))
    if abs(w) > max_w:
        s = min(s, max_w / abs(w))
    return v * s, w * s


class SeedP(ControlLaw):
    name = "seed_p"

    def __init__(self, kv: float, kw: float, max_v: float, max_w: float) -> None:
        self.kv, self.kw, self.max_v, self.max_w = kv, kw, max_v, max_w

    def command(self, inp: LawInput) -> LawOutput:
        v, w = control_command(inp.pose, inp.target, self.kv, self.kw, self.max_v, self.max_w)
        return LawOutput(v, w, inp.target)


def path_carrot(points: np.ndarray, cum: np.ndarray, x: float, y: float, lookahead: float,
                seg0: int, window_m: float) -> tuple[tuple[float, float], int]:
    """(carrot, segment of the robot's projection): the robot is projected onto the segments from
    ``seg0`` forward (within ``window_m`` of path length), then the carrot is the first point
    from there on where the path leaves the circle of radius ``lookahead`` around (x, y),
    interpolated on the crossing segment; the path's end when it never leaves the circle."""
    last = len(points) - 1
    if last == 0:
        return (float(points[0, 0]), float(points[0, 1])), 0
    best_d2, best_seg, best_t = math.inf, seg0, 0.0
    limit = cum[seg0] + window_m
    for k in range(seg0, last):
        a, b = points[k], points[k + 1]
        dx, dy = b[0] - a[0], b[1] - a[1]
        L2 = dx * dx + dy * dy
        t = 0.0 if L2 == 0.0 else min(max(((x - a[0]) * dx + (y - a[1]) * dy) / L2, 0.0), 1.0)
        qx, qy = a[0] + t * dx, a[1] + t * dy
        d2 = (qx - x) ** 2 + (qy - y) ** 2
        if d2 < best_d2:
            best_d2, best_seg, best_t = d2, k, t
        if cum[k] > limit:
            break
    r2 = lookahead * lookahead
    # walk from the projection: the first segment whose far end is outside the circle
    k = best_seg
    start = points[k] + best_t * (points[k + 1] - points[k])
    while k < last:
        a = start if k == best_seg else points[k]
        b = points[k + 1]
        if (b[0] - x) ** 2 + (b[1] - y) ** 2 >= r2:
            # solve |a + s (b - a) - p|^2 = r^2 for the s in [0, 1] nearest b
            dx, dy = b[0] - a[0], b[1] - a[1]
            fx, fy = a[0] - x, a[1] - y
            qa = dx * dx + dy * dy
            qb = 2.0 * (fx * dx + fy * dy)
            qc = fx * fx + fy * fy - r2
            disc = qb * qb - 4.0 * qa * qc
            if qa == 0.0 or disc < 0.0:
                return (float(b[0]), float(b[1])), best_seg
            s = min(max((-qb + math.sqrt(disc)) / (2.0 * qa), 0.0), 1.0)
            return (float(a[0] + s * dx), float(a[1] + s * dy)), best_seg
        k += 1
    return (float(points[last, 0]), float(points[last, 1])), best_seg


class RegulatedPurePursuit(ControlLaw):
    name = "rpp"

    def __init__(self, params: RppConfig, max_v: float, max_w: float) -> None:
        """``params`` is the ``controller.rpp`` section with ``lookahead_m`` resolved (``make_law``;
        the section's fields are the one check of its values)."""
        if params.lookahead_m is None:
            raise ControlError("rpp lookahead_m must be resolved to a distance (make_law takes the tracker's T for None)")
        self.p = params
        self.lookahead_m: float = params.lookahead_m
        self.max_v, self.max_w = max_v, max_w
        self.points: np.ndarray | None = None
        self._cum = np.zeros(1)
        self._seg = 0

    def reset(self, points: np.ndarray) -> None:
        p = np.asarray(points, dtype=np.float64)
        self.points = p
        seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self._seg = 0

    def regulated_speed(self, kappa: float, obstacle_distance_m: float, distance_left_m: float) -> float:
        """Nav2's regulation of the desired speed: curvature, obstacle proximity, approach."""
        p = self.p
        # the carrot at least min_lookahead_time_s ahead: a short look-ahead at speed leaves less
        # time than the robot's lag (motor, localization, control period) and the path is overshot
        v = min(p.desired_linear_speed_mps, self.lookahead_m / p.min_lookahead_time_s)
        v_curv = v
        if abs(kappa) > 1e-9 and 1.0 / abs(kappa) < p.min_radius_m:
            v_curv = v * (1.0 / abs(kappa)) / p.min_radius_m
        v_cost = v
        if obstacle_distance_m < p.cost_scaling_dist_m:
            v_cost = v * p.cost_scaling_gain * max(obstacle_distance_m, 0.0) / p.cost_scaling_dist_m
        v = max(min(v_curv, v_cost), min(p.min_speed_mps, v))
        if distance_left_m < p.approach_scaling_dist_m:
            v = min(v, max(v * distance_left_m / p.approach_scaling_dist_m, p.min_approach_speed_mps))
        return v

    def command(self, inp: LawInput) -> LawOutput:
        if self.points is None:
            raise ControlError("rpp: no path (reset() was not called)")
        x, y, th = inp.pose
        if not all(math.isfinite(v) for v in (x, y, th)):
            raise ControlError(f"rpp: pose must be finite, got {inp.pose!r}")
        L = self.lookahead_m
        carrot, self._seg = path_carrot(self.points, self._cum, x, y, L, self._seg, 2.0 * L + 1.0)
        dx, dy = carrot[0] - x, carrot[1] - y
        c, s = math.cos(th), math.sin(th)
        xc, yc = c * dx + s * dy, -s * dx + c * dy
        d2 = xc * xc + yc * yc
        if d2 < 1e-12:
            return LawOutput(0.0, 0.0, carrot)
        angle = math.atan2(yc, xc)
        if self.p.rotate_to_heading and abs(angle) > self.p.rotate_min_angle_rad:
            w = math.copysign(min(self.p.rotate_speed_radps, self.max_w), angle)
            return LawOutput(0.0, w, carrot)
        kappa = 2.0 * yc / d2
        v = self.regulated_speed(kappa, inp.obstacle_distance_m, inp.distance_left_m)
        if xc < 0.0:  # the carrot is behind (only with rotate_to_heading off): never reverse
            v = self.p.min_speed_mps
        v, w = limit_arc(v, v * kappa, self.max_v, self.max_w)
        return LawOutput(v, w, carrot)


def make_law(controller_cfg, tracker_cfg) -> ControlLaw:
    """The law of ``controller.law`` with its parameters (``controller.rpp``; its lookahead_m
    None is the tracker's threshold T)."""
    c = controller_cfg
    if c.law == "seed_p":
        return SeedP(c.kv, c.kw, c.max_linear_speed_mps, c.max_angular_speed_radps)
    if c.law == "rpp":
        r = c.rpp
        params = r.replaced(lookahead_m=float(r.lookahead_m if r.lookahead_m is not None else tracker_cfg.threshold_m))
        return RegulatedPurePursuit(params, c.max_linear_speed_mps, c.max_angular_speed_radps)
    raise ControlError(f"unknown control law {c.law!r}; known: seed_p, rpp")


def nearest_obstacle_distance(cells_xy: np.ndarray, x: float, y: float) -> float:
    """Distance from (x, y) to the nearest of the occupied cell centres ``cells_xy`` (N x 2); inf for none."""
    if len(cells_xy) == 0:
        return math.inf
    return float(np.sqrt(np.min((cells_xy[:, 0] - x) ** 2 + (cells_xy[:, 1] - y) ** 2)))


def occupied_cells(data: np.ndarray, resolution: float, origin: tuple[float, float, float], threshold: int) -> np.ndarray:
    """Centres (N x 2, map frame) of the cells of an occupancy grid (ROS layout: row 0 at the
    origin) at or above ``threshold``."""
    rows, cols = np.nonzero(np.asarray(data) >= threshold)
    lx, ly = (cols + 0.5) * resolution, (rows + 0.5) * resolution
    x0, y0, yaw = origin
    c, s = math.cos(yaw), math.sin(yaw)
    return np.column_stack([x0 + c * lx - s * ly, y0 + s * lx + c * ly])
