"""Odometry history for associating a scan with the odometry pose of its stamp.

The scan matcher publishes ``odom`` at scan rate, usually just after the scan itself, so a
scan often arrives before the odometry pose of its stamp: ``lookup`` then answers ``WAIT``.
Between two stored poses the pose is interpolated (linear in x, y; shortest way in theta).
``relative_poses`` gives the motion during a revolution for de-skewing the scan: the pose at
each point's time relative to the pose at the scan stamp (extrapolated at the last odometry
velocity beyond the newest pose, since the odometry of a scan's end arrives with the next scan).
Each pose may carry its accumulated covariance (the odometry's 3x3, ``covariance_at``: the
one of the newest pose at or before a stamp, so that a step's covariance is never taken from
beyond it).
"""

from __future__ import annotations

import bisect
import collections
import math

import numpy as np

from ..geometry import wrap_angle

Pose2 = tuple[float, float, float]

WAIT = "wait"  # the stamp is newer than the newest odometry: try again after the next one
TOO_OLD = "too_old"  # the stamp is older than the whole history: the scan cannot be used


class OdomBuffer:
    def __init__(self, maxlen: int = 256, tolerance_s: float = 1e-3) -> None:
        if maxlen < 2:
            raise ValueError(f"odometry buffer needs maxlen >= 2, got {maxlen}")
        self.tolerance_s = float(tolerance_s)
        self._stamps: collections.deque[float] = collections.deque(maxlen=maxlen)
        self._poses: collections.deque[Pose2] = collections.deque(maxlen=maxlen)
        self._covs: collections.deque[np.ndarray | None] = collections.deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._stamps)

    def clear(self) -> None:
        self._stamps.clear()
        self._poses.clear()
        self._covs.clear()

    def add(self, stamp: float, pose: Pose2, covariance: np.ndarray | None = None) -> bool:
        """Append a pose (and its accumulated covariance, 3x3, or None); returns False (and ignores
        it) if it is not newer than the newest."""
        if not (math.isfinite(stamp) and all(math.isfinite(v) for v in pose)):
            raise ValueError(f"odometry stamp and pose must be finite, got {stamp!r}, {pose!r}")
        cov = None
        if covariance is not None:
            cov = np.array(covariance, dtype=np.float64)
            if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
                raise ValueError(f"odometry covariance must be 3x3 finite numbers, got {covariance!r}")
        if self._stamps and stamp <= self._stamps[-1]:
            return False
        self._stamps.append(float(stamp))
        self._poses.append((float(pose[0]), float(pose[1]), float(pose[2])))
        self._covs.append(cov)
        return True

    def covariance_at(self, stamp: float) -> np.ndarray | None:
        """The accumulated covariance of the newest pose at or before ``stamp`` (within the
        tolerance), None when there is none or it carried none."""
        if not self._stamps or stamp < self._stamps[0] - self.tolerance_s:
            return None
        i = bisect.bisect_right(list(self._stamps), stamp + self.tolerance_s) - 1
        return self._covs[max(i, 0)]

    @property
    def newest(self) -> tuple[float, Pose2] | None:
        return (self._stamps[-1], self._poses[-1]) if self._stamps else None

    def lookup(self, stamp: float) -> Pose2 | str:
        """The odometry pose at ``stamp``, or ``WAIT`` / ``TOO_OLD``."""
        if not self._stamps:
            return WAIT
        tol = self.tolerance_s
        if stamp > self._stamps[-1] + tol:
            return WAIT
        if stamp >= self._stamps[-1] - tol:
            return self._poses[-1]
        if stamp < self._stamps[0] - tol:
            return TOO_OLD
        if stamp <= self._stamps[0] + tol:
            return self._poses[0]
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)  # stamps[i-1] < stamp <= stamps[i]
        t0, t1 = stamps[i - 1], stamps[i]
        p0, p1 = self._poses[i - 1], self._poses[i]
        a = (stamp - t0) / (t1 - t0)
        return (p0[0] + a * (p1[0] - p0[0]), p0[1] + a * (p1[1] - p0[1]),
                wrap_angle(p0[2] + a * wrap_angle(p1[2] - p0[2])))

    def relative_poses(self, t_ref: float, times: np.ndarray, max_extrapolation_s: float = 0.25) -> np.ndarray | None:
        """(N, 3) poses at ``times`` expressed in the frame of the pose at ``t_ref``; None with
        fewer than two stored poses or when ``t_ref`` is not covered (see ``lookup``)."""
        ref = self.lookup(t_ref)
        if isinstance(ref, str) or len(self._stamps) < 2:
            return None
        st = np.fromiter(self._stamps, dtype=np.float64, count=len(self._stamps))
        ps = np.array(self._poses, dtype=np.float64)
        th = np.unwrap(ps[:, 2])
        t = np.clip(np.asarray(times, dtype=np.float64), st[0], st[-1] + max_extrapolation_s)
        x = np.interp(t, st, ps[:, 0])
        y = np.interp(t, st, ps[:, 1])
        a = np.interp(t, st, th)
        late = t > st[-1]
        if np.any(late):  # constant velocity of the last odometry step
            dt = st[-1] - st[-2]
            k = (t[late] - st[-1]) / dt
            x[late] = ps[-1, 0] + k * (ps[-1, 0] - ps[-2, 0])
            y[late] = ps[-1, 1] + k * (ps[-1, 1] - ps[-2, 1])
            a[late] = th[-1] + k * (th[-1] - th[-2])
        rx, ry, rt = ref
        c, s = math.cos(rt), math.sin(rt)
        dx, dy = x - rx, y - ry
        out = np.empty((t.size, 3))
        out[:, 0] = c * dx + s * dy
        out[:, 1] = -s * dx + c * dy
        out[:, 2] = np.mod(a - rt + np.pi, 2 * np.pi) - np.pi
        return out
