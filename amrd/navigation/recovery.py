"""Recovery behaviours (Nav2's behaviour server: spin, back up), pure numerics.

When the collision monitor holds a goal's commands (a wall just ahead of a robot that arrived
facing it, the path leading off behind it), the navigator does not only wait and replan the same
path: it first turns in place toward the path's heading, or, when the turn would sweep into
something, backs up a bounded distance, and then replans. Each behaviour is judged before it
starts and at every command with the collision monitor's own geometry
(``amrd.safety.zones.judge``: the commanded sweep, only points the motion closes in on count), so
a behaviour the monitor would stop is never tried; the monitor downstream still has the last word.

A ``RecoveryBehaviour`` is a small plugin: ``command(pose, points)`` gives the next (v, omega) or
``None`` when it is done, ``refusal(points)`` says why it must not start (``""``: it may). The
navigator picks the first that may start with ``choose_recovery``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from ..config.collision_monitor import CollisionMonitorConfig
from ..geometry import wrap_angle
from ..safety.zones import SWEEP_STEP_M, Rect, judge, moved_signed_distance


def monitor_passes(points: np.ndarray, footprint: Rect, v: float, w: float, zones: CollisionMonitorConfig) -> tuple[bool, str]:
    """Whether the collision monitor would let command (v, omega) through with these scan points
    (base_link), and its reason when it would not."""
    j = judge(points, footprint, v, w, zones)
    return j.state != "stopped", j.reason


class RecoveryBehaviour(ABC):
    """One recovery behaviour, started at a pose (x, y, theta in ``map``)."""

    name = ""

    def __init__(self, start_pose: tuple[float, float, float]):
        self.start_pose = start_pose

    @abstractmethod
    def velocity(self) -> tuple[float, float]:
        """The body velocity (v, omega) this behaviour commands."""

    @abstractmethod
    def done(self, pose: tuple[float, float, float]) -> bool:
        """The behaviour has reached what it set out to do at ``pose``."""

    def refusal(self, points: np.ndarray, footprint: Rect, zones: CollisionMonitorConfig) -> str:
        """Why the behaviour must not move now ("" when the monitor would pass its command)."""
        v, w = self.velocity()
        ok, why = monitor_passes(points, footprint, v, w, zones)
        return "" if ok else f"{self.name}: {why}"

    def command(self, pose: tuple[float, float, float], points: np.ndarray, footprint: Rect,
                zones: CollisionMonitorConfig) -> tuple[float, float] | str | None:
        """The next (v, omega); ``None`` when done; a string (why) when it must stop short."""
        if self.done(pose):
            return None
        why = self.refusal(points, footprint, zones)
        return why if why else self.velocity()


class Spin(RecoveryBehaviour):
    """Turn in place to ``heading`` (map frame) at ``speed_radps`` in the direction ``sign``. Before
    it starts, the whole turn is judged, not only the stretch the monitor's zone reaches: a turn
    whose footprint would come within ``clearance_m`` of a point it closes in on, anywhere on the
    way to the heading, is refused (the monitor would stop it half-way, against the wall)."""

    name = "spin"

    def __init__(self, start_pose, heading: float, sign: float, speed_radps: float, tolerance_rad: float,
                 clearance_m: float = 0.0):
        super().__init__(start_pose)
        self.heading, self.sign = heading, 1.0 if sign >= 0 else -1.0
        self.speed_radps, self.tolerance_rad = speed_radps, tolerance_rad
        self.clearance_m = clearance_m
        self.turned = 0.0
        self._last = start_pose[2]

    def turn_rad(self) -> float:
        """The angle (>= 0) left to turn from the last heading seen (``done``), in the spin's direction."""
        err = wrap_angle(self.heading - self._last)
        return (err if self.sign > 0 else -err) % (2 * math.pi)

    def refusal(self, points: np.ndarray, footprint: Rect, zones: CollisionMonitorConfig) -> str:
        why = super().refusal(points, footprint, zones)
        if why or self.clearance_m <= 0 or len(points) == 0:
            return why
        c = footprint.corners
        radius = float(np.max(np.hypot(c[:, 0], c[:, 1])))
        near = points[np.hypot(points[:, 0], points[:, 1]) <= radius + self.clearance_m]
        turn = max(self.turn_rad() - self.tolerance_rad, 0.0)
        if len(near) == 0 or turn <= 0:
            return ""
        n = max(1, int(math.ceil(turn * radius / SWEEP_STEP_M)))
        angles = self.sign * turn * np.arange(0, n + 1) / n
        poses = np.column_stack((np.zeros(n + 1), np.zeros(n + 1), angles))
        d = moved_signed_distance(near, footprint, poses)
        closest = d[1:].min(axis=0)
        hit = (closest < self.clearance_m) & (closest < d[0] - 1e-12)
        if int(hit.sum()) < zones.min_points:
            return ""
        return (f"{self.name}: the turn of {math.degrees(turn):.0f} deg passes {float(closest[hit].min()):.3f} m from "
                f"{int(hit.sum())} scan points (clearance {self.clearance_m:g} m)")

    def velocity(self) -> tuple[float, float]:
        return 0.0, self.sign * self.speed_radps

    def done(self, pose) -> bool:
        self.turned += abs(wrap_angle(pose[2] - self._last))
        self._last = pose[2]
        # within the tolerance, or gone past it (a late pose), or more than a full turn
        err = wrap_angle(self.heading - pose[2])
        return abs(err) <= self.tolerance_rad or err * self.sign < 0 and abs(err) < math.pi / 2 or self.turned > 2 * math.pi


class BackUp(RecoveryBehaviour):
    """Drive straight backwards ``distance_m`` at ``speed_mps``."""

    name = "backup"

    def __init__(self, start_pose, distance_m: float, speed_mps: float):
        super().__init__(start_pose)
        self.distance_m, self.speed_mps = distance_m, speed_mps

    def velocity(self) -> tuple[float, float]:
        return -self.speed_mps, 0.0

    def done(self, pose) -> bool:
        return math.hypot(pose[0] - self.start_pose[0], pose[1] - self.start_pose[1]) >= self.distance_m


def path_heading(pose_xy: tuple[float, float], path: np.ndarray, lookahead_m: float) -> float | None:
    """Heading (map frame) from the robot to the first path point at least ``lookahead_m`` away
    (the last point when none is); ``None`` for an empty path or one the robot stands on."""
    if path is None or len(path) == 0:
        return None
    d = np.hypot(path[:, 0] - pose_xy[0], path[:, 1] - pose_xy[1])
    far = np.nonzero(d >= lookahead_m)[0]
    i = int(far[0]) if len(far) else len(path) - 1
    if d[i] < 1e-6:
        return None
    return math.atan2(path[i, 1] - pose_xy[1], path[i, 0] - pose_xy[0])


def choose_recovery(pose: tuple[float, float, float], heading: float | None, points: np.ndarray, footprint: Rect,
                    zones: CollisionMonitorConfig, *, spin_speed_radps: float, heading_tolerance_rad: float,
                    backup_distance_m: float, backup_speed_mps: float, spin_clearance_m: float = 0.0,
                    allow_backup: bool = True) -> tuple[RecoveryBehaviour | None, str]:
    """The first recovery the monitor would let move: a spin toward ``heading`` the short way,
    else the long way (each turn clear by ``spin_clearance_m`` all the way), else backing up
    (when ``allow_backup``); ``(None, why)`` when none may (front and rear taken)."""
    refusals = []
    if heading is not None:
        err = wrap_angle(heading - pose[2])
        if abs(err) > heading_tolerance_rad:
            for sign in (math.copysign(1.0, err), -math.copysign(1.0, err)):
                spin = Spin(pose, heading, sign, spin_speed_radps, heading_tolerance_rad, spin_clearance_m)
                why = spin.refusal(points, footprint, zones)
                if not why:
                    return spin, ""
                refusals.append(f"{'left' if sign > 0 else 'right'} {why}")
    if not allow_backup:
        return None, "; ".join(refusals) or "no turn needed"
    backup = BackUp(pose, backup_distance_m, backup_speed_mps)
    why = backup.refusal(points, footprint, zones)
    if not why:
        return backup, ""
    refusals.append(why)
    return None, "; ".join(refusals)
