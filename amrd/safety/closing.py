"""Scan points that close in on the robot by their own motion (pure numpy and scipy, no I/O).

The zones judge where the scan points are now; a person walking at the robot's side at 1 m/s is
0.3 m nearer by the time the wheels have stopped (a revolution, the chain's latency, the motors'
lag: ``collision_monitor.reaction_time_s``), so a zone a few centimetres wide cannot react to
them. ``ClosingPoints`` compares each scan with the newest one at least ``closing_baseline_s``
older, both placed in the odometry frame (the robot's own motion taken out). The points near
the robot are cut into objects where consecutive points of the scan are more than
``closing_cluster_gap_m`` apart; an object no larger than ``closing_max_size_m`` (a person, a
cart; not a wall) is paired with the old scan's object whose centroid is nearest, and one whose
centroid moved between ``closing_min_speed_mps`` and ``closing_max_speed_mps``, by more than
``closing_min_shift_m`` (the range noise), and that came nearer to the footprint, is closing
in. Its points are predicted where they will be after the reaction time: moved along the
object's motion, but no further than its present distance from the footprint (touching it).
The monitor judges its stop and slow-down zones on those predicted points too, so a command
that drives toward where a person will be stops now (Nav2's collision monitor judges the present
scan only; its approach mode models the robot's motion, not the obstacle's).

Why whole objects and not point pairs: a point's nearest neighbour in the old scan only shows
the motion across the surface (the aperture problem), so a person walking past the robot would
seem to come at it. Walls are longer than ``closing_max_size_m`` and never paired; an object
that jumps farther than a person moves (a new object, an occlusion) is ignored, as is one that
moves away.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from ..config.collision_monitor import CollisionMonitorConfig
from ..geometry import inverse, transform_points
from .zones import Rect


def objects(pts: np.ndarray, gap_m: float, max_size_m: float, min_points: int = 3) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive ``pts`` (scan order) no more than ``gap_m`` apart,
    of at least ``min_points`` points and no larger (bounding box diagonal) than ``max_size_m``."""
    if len(pts) < min_points:
        return []
    step = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
    starts = np.concatenate(([0], np.nonzero(step > gap_m)[0] + 1))
    ends = np.concatenate((starts[1:], [len(pts)]))
    size = np.hypot(np.maximum.reduceat(pts[:, 0], starts) - np.minimum.reduceat(pts[:, 0], starts),
                    np.maximum.reduceat(pts[:, 1], starts) - np.minimum.reduceat(pts[:, 1], starts))
    keep = np.nonzero((ends - starts >= min_points) & (size <= max_size_m))[0]
    return [np.arange(starts[k], ends[k]) for k in keep]


class ClosingPoints:
    """Follows the objects near the robot from scan to scan and tells, for the newest scan, where
    the points of those closing in on the footprint will be after ``reaction_time_s``."""

    def __init__(self, footprint: Rect, zones: CollisionMonitorConfig) -> None:
        self.footprint = footprint
        self.s = zones
        # (stamp, [(centroid in the odometry frame, its points in that frame)])
        self._hist: collections.deque[tuple[float, list[tuple[np.ndarray, np.ndarray]]]] = collections.deque()
        self.closing = 0          # points closing in on the newest scan
        self.speed_mps = 0.0      # the fastest object closing in

    def reset(self) -> None:
        """Forget the scans (the odometry frame changed: a gap in the wheel speeds)."""
        self._hist.clear()
        self.closing, self.speed_mps = 0, 0.0

    def update(self, stamp: float, pts: np.ndarray, pose: tuple[float, float, float], age_s: float = 0.0) -> np.ndarray:
        """The scan at ``stamp`` (points in base_link, in scan order) taken with the robot at
        ``pose`` (odometry frame) and judged ``age_s`` after ``stamp``; returns the (M, 2)
        predicted base_link points of the objects closing in (M may be 0), where they will be
        ``reaction_time_s`` from now: the scan's age is added, since a person walked on while
        the scan reached the monitor (a late scan on a loaded machine)."""
        s = self.s
        h = self._hist
        if h and stamp <= h[-1][0]:
            self.reset()  # time went backwards (a restarted source): nothing to compare with
        # objects are cut from the whole scan, and only then kept when near: a wall cut at the
        # range limit would be a small object whose centroid slides as the robot drives
        objs = objects(pts, s.closing_cluster_gap_m, s.closing_max_size_m)
        dist = self.footprint.distance(pts) if len(pts) else np.zeros(0)
        objs = [i for i in objs if float(dist[i].min()) <= s.closing_range_m]
        world = transform_points(pose, pts) if len(pts) else np.zeros((0, 2))
        now = [(world[i].mean(axis=0), world[i]) for i in objs]
        ref = None
        for t, old in reversed(h):
            if stamp - t >= s.closing_baseline_s:
                ref = (t, old) if stamp - t <= s.closing_max_baseline_s else None
                break
        h.append((stamp, now))
        while len(h) > 1 and stamp - h[1][0] >= s.closing_baseline_s:
            h.popleft()  # the second one is already old enough to compare with
        self.closing, self.speed_mps = 0, 0.0
        if ref is None or not now or not ref[1]:
            return np.zeros((0, 2))
        dt = stamp - ref[0]
        old_centroids = np.array([c for c, _ in ref[1]])
        to_base = inverse(pose)
        c, sn = math.cos(pose[2]), math.sin(pose[2])
        out = []
        for (centroid, _), idx in zip(now, objs):
            d = np.hypot(old_centroids[:, 0] - centroid[0], old_centroids[:, 1] - centroid[1])
            j = int(np.argmin(d))
            shift, speed = float(d[j]), float(d[j]) / dt
            if shift < s.closing_min_shift_m or not (s.closing_min_speed_mps <= speed <= s.closing_max_speed_mps):
                continue
            d_now = float(dist[idx].min())
            d_old = float(self.footprint.distance(transform_points(to_base, ref[1][j][1])).min())
            if (d_old - d_now) / dt < 0.5 * s.closing_min_speed_mps:
                continue  # moving, but not at the robot (walking past, or away)
            move = centroid - old_centroids[j]
            unit = np.array([c * move[0] + sn * move[1], -sn * move[0] + c * move[1]]) / shift
            travel = min(speed * (s.reaction_time_s + max(0.0, age_s)), d_now)
            out.append(pts[idx] + unit * travel)
            self.closing += len(idx)
            self.speed_mps = max(self.speed_mps, speed)
        return np.concatenate(out) if out else np.zeros((0, 2))
