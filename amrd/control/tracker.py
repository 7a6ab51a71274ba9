"""Path tracking (seed §5.4): which path point the controller drives to now.

``seed`` mode, the seed's rule: the target is the first path point not yet within T
(``threshold_m``) of the robot; points are passed in order (the index never goes back), so a path
that loops past itself is still followed in order. At the final point the robot stops once it is
within ``goal_tolerance_m`` (the seed used T itself there: set both equal to reproduce it) and the
tracker reports ``reached`` -- the path-ready bit PRB goes to 0.

``lookahead`` mode, smoother: the robot is projected onto the path (searching forward from the
last projection only, so progress is monotone) and the target is the point ``lookahead_m`` further
along the path (a pure-pursuit carrot). The carrot slides continuously instead of jumping from
point to point, so the heading error -- and omega -- has no steps.

Pure Python/numpy, no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from ..config.nav import TrackerConfig


class TrackerError(ValueError):
    """A malformed path or pose given to the tracker."""


@dataclasses.dataclass(frozen=True)
class TrackerOutput:
    index: int                  # index of the path point targeted (lookahead: the next point after the carrot)
    target: tuple[float, float]
    final: bool                 # the target is the final path point
    reached: bool               # within goal_tolerance_m of the final point: stop, PRB = 0
    distance_left_m: float      # along the path from the robot to the end


class PathTracker:
    def __init__(self, config: TrackerConfig) -> None:
        """``config``: the ``tracker`` section (every parameter, its default and its check are
        defined there once; a test varies one with ``config.replaced(...)``)."""
        self.threshold_m = float(config.threshold_m)
        self.mode = config.mode
        self.lookahead_m = float(config.lookahead_m)
        self.goal_tolerance_m = float(config.goal_tolerance_m)
        self.clear()

    def clear(self) -> None:
        self.points: np.ndarray | None = None
        self.index = 0
        self.reached = False
        self._seg = 0          # lookahead: segment of the last projection
        self._s = 0.0          # lookahead: arc length of the last projection

    @property
    def active(self) -> bool:
        return self.points is not None and not self.reached

    def set_path(self, points) -> None:
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 1:
            raise TrackerError(f"path must be an (N, 2) array with N >= 1, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise TrackerError("path points must be finite")
        self.clear()
        self.points = p.copy()
        seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
        self._seglen = seg
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])

    def update(self, x: float, y: float) -> TrackerOutput | None:
        """The target for a robot at (x, y); None without a path."""
        if self.points is None:
            return None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise TrackerError(f"robot position must be finite, got ({x}, {y})")
        p = self.points
        last = len(p) - 1
        if not self.reached:
            out = self._update_seed(x, y) if self.mode == "seed" else self._update_lookahead(x, y)
            # stop only once the final point is the target (the path is not cut short when it
            # passes near its own end earlier)
            if not (out.final and math.hypot(p[last, 0] - x, p[last, 1] - y) < self.goal_tolerance_m):
                return out
            self.reached = True
            self.index = last
        return TrackerOutput(last, (float(p[last, 0]), float(p[last, 1])), True, True, 0.0)

    def _update_seed(self, x: float, y: float) -> TrackerOutput:
        p = self.points
        assert p is not None  # update() returned before calling this without a path
        last = len(p) - 1
        while self.index < last and math.hypot(p[self.index, 0] - x, p[self.index, 1] - y) < self.threshold_m:
            self.index += 1
        i = self.index
        d = math.hypot(p[i, 0] - x, p[i, 1] - y)
        left = d + float(self._cum[last] - self._cum[i])
        return TrackerOutput(i, (float(p[i, 0]), float(p[i, 1])), i == last, False, left)

    def _update_lookahead(self, x: float, y: float) -> TrackerOutput:
        p = self.points
        assert p is not None  # update() returned before calling this without a path
        last = len(p) - 1
        total = float(self._cum[last])
        if last == 0:
            return TrackerOutput(0, (float(p[0, 0]), float(p[0, 1])), True, False, math.hypot(p[0, 0] - x, p[0, 1] - y))
        # project onto the segments from the last one forward, within a window of the path
        best_d2, best_seg, best_s = math.inf, self._seg, self._s
        window_end = self._s + 2.0 * self.lookahead_m + self.threshold_m
        k = self._seg
        while k < last:
            a, b = p[k], p[k + 1]
            L = self._seglen[k]
            t = 0.0 if L == 0.0 else ((x - a[0]) * (b[0] - a[0]) + (y - a[1]) * (b[1] - a[1])) / (L * L)
            t = min(max(t, 0.0), 1.0)
            s = float(self._cum[k] + t * L)
            if s >= self._s - 1e-12:
                qx, qy = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
                d2 = (qx - x) ** 2 + (qy - y) ** 2
                if d2 < best_d2:
                    best_d2, best_seg, best_s = d2, k, s
            if self._cum[k] > window_end:
                break
            k += 1
        self._seg, self._s = best_seg, best_s
        s_goal = min(best_s + self.lookahead_m, total)
        j = int(np.searchsorted(self._cum, s_goal, side="right")) - 1
        j = min(max(j, 0), last - 1)
        L = self._seglen[j]
        t = 0.0 if L == 0.0 else (s_goal - self._cum[j]) / L
        tx = float(p[j, 0] + t * (p[j + 1, 0] - p[j, 0]))
        ty = float(p[j, 1] + t * (p[j + 1, 1] - p[j, 1]))
        final = s_goal >= total - 1e-9
        self.index = last if final else j + 1
        left = math.sqrt(best_d2) + (total - best_s)
        return TrackerOutput(self.index, (tx, ty), final, False, left)
