"""What blocks the path ahead: the same obstacle still, or another one (pure numerics).

The navigator's "no way round" clock must tell a person who walked off the path from a box that
stays. Both make the way ahead open and close again: a person walks on and the next one crosses
(five people in a room block the robot every few seconds, each for a moment), and the edge of
a box flickers in the obstacle layer (its cells marked by one scan, cleared along a grazing beam
by the next). Restarting the clock at every opening would let a robot creep on and wait forever
at a box; never restarting it fails a robot that waited for each of several passers-by in turn.

The obstacle layer says which: a static edge that comes back is marked in the same cells (within
the layer's resolution and the pose's jitter between two scans), a person who moved on is marked
where they are now. ``BlockerClock`` keeps the layer points that blocked the path when its clock
started; the points blocking it now, none of them within ``moved_m`` of those, are another
obstacle (or the same one moved off its place): the clock restarts, with the new points as its
reference. A person standing still in the way, a box, a flickering edge keep at least one point
where it was, so their clock runs on to the timeout.

``RecedingEdge`` tells, from the same points, someone walking away ahead along the path (the
robot follows them) from something that stays or comes at the robot (it waits).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree


def moved_off(reference: np.ndarray, now: np.ndarray, moved_m: float) -> bool:
    """True when no point of ``now`` (N, 2) lies within ``moved_m`` of a point of ``reference``
    (M, 2): what blocks the path now is not what blocked it then. False when either is empty (no
    evidence either way)."""
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, 2)
    cur = np.asarray(now, dtype=np.float64).reshape(-1, 2)
    if len(ref) == 0 or len(cur) == 0:
        return False
    d, _ = cKDTree(ref).query(cur, k=1, distance_upper_bound=moved_m)
    return not bool(np.any(np.isfinite(d)))


@dataclass
class BlockerClock:
    """A clock that runs while the same obstacle keeps the path blocked.

    ``start(now, points)`` starts it (if it is not running) with the blocking points as the
    reference; ``observe(now, points)`` is called with the points blocking the path whenever the
    path is found blocked: True when they moved off the reference (the clock then restarts at
    ``now`` with them); ``elapsed(now)`` is the time since the clock (re)started, 0 when stopped."""

    moved_m: float
    since: float | None = None
    reference: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    restarts: int = 0

    @property
    def running(self) -> bool:
        return self.since is not None

    def start(self, now: float, points: np.ndarray) -> None:
        if self.since is None:
            self.since = now
            self.reference = np.asarray(points, dtype=np.float64).reshape(-1, 2).copy()

    def stop(self) -> None:
        self.since, self.reference = None, np.zeros((0, 2))

    def observe(self, now: float, points: np.ndarray) -> bool:
        if self.since is None:
            return False
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(self.reference) == 0:
            self.reference = pts.copy()  # started with nothing on the path ahead (e.g. beyond the look-ahead)
            return False
        if not moved_off(self.reference, pts, self.moved_m):
            return False
        self.since, self.reference = now, pts.copy()
        self.restarts += 1
        return True

    def elapsed(self, now: float) -> float:
        return 0.0 if self.since is None else max(0.0, now - self.since)



def near_edge(point_xy: np.ndarray, heading_rad: float, blockers: np.ndarray) -> np.ndarray:
    """The point of ``blockers`` (K, 2) nearest along the path: the least projection on the path's
    direction ``heading_rad`` at ``point_xy`` (the first blocked pose), where the robot would meet it."""
    pts = np.asarray(blockers, dtype=np.float64).reshape(-1, 2)
    along = (pts - np.asarray(point_xy, dtype=np.float64)) @ np.array([math.cos(heading_rad), math.sin(heading_rad)])
    return pts[int(np.argmin(along))].copy()


@dataclass
class RecedingEdge:
    """How fast the near edge of what blocks the path walks away along it.

    Someone walking ahead the way the robot goes, faster than it would drive, blocks the
    look-ahead without being in the robot's way: the gap grows. ``observe(now, edge_xy,
    heading_rad)`` takes the near edge of the blockers (``near_edge``) whenever the path is found
    blocked and returns its speed along the path's direction over the last ``window_s`` (None until
    it has been followed that long). An edge that jumps farther than anyone walks
    (``max_speed_mps``) is another obstacle become the nearest: its history starts over.
    ``clear()`` when the path is clear."""

    window_s: float
    max_speed_mps: float = 2.5
    history: collections.deque = field(default_factory=collections.deque)

    def clear(self) -> None:
        self.history.clear()

    def observe(self, now: float, edge_xy: np.ndarray, heading_rad: float) -> float | None:
        h = self.history
        x, y = float(edge_xy[0]), float(edge_xy[1])
        if h:
            t0, x0, y0 = h[-1]
            if math.hypot(x - x0, y - y0) > self.max_speed_mps * max(0.0, now - t0) + 0.1:
                h.clear()
        h.append((now, x, y))
        while len(h) > 1 and h[1][0] <= now - self.window_s:
            h.popleft()  # the oldest kept is the newest at least window_s old
        t0, x0, y0 = h[0]
        if now - t0 < self.window_s:
            return None
        return ((x - x0) * math.cos(heading_rad) + (y - y0) * math.sin(heading_rad)) / (now - t0)
