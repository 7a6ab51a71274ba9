"""Synthetic drives for evaluating a localizer: true trajectory, drifting odometry, noisy scans.

Used by the AMCL tests. The odometry stands in for the scan matcher used as
virtual odometry (seed §4.2): locally accurate, with a scale error and a slow heading drift
that accumulate. Scans come from exact ray casting in the true world with RPLIDAR A3-like
noise (range-proportional, 1 % below 3 m, 2 % to 5 m, 2.5 % beyond) and random dropouts.
Pure numpy; no I/O.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..geometry import compose, wrap_angle
from .raycast import RayCaster

Pose2 = tuple[float, float, float]


def drive_route(waypoints: list[tuple[float, float]], start: Pose2, *, speed_mps: float = 0.3,
                max_turn_radps: float = 1.0, rate_hz: float = 10.0, reach_m: float = 0.05,
                max_steps: int = 100000) -> np.ndarray:
    """Unicycle truth following the waypoints (turn towards the next one, slow down while the
    heading error is large). Returns (T, 3) poses at ``rate_hz``, the start included."""
    dt = 1.0 / rate_hz
    x, y, th = start
    out = [(x, y, th)]
    for wx, wy in waypoints:
        for _ in range(max_steps):
            dx, dy = wx - x, wy - y
            dist = math.hypot(dx, dy)
            if dist < reach_m:
                break
            err = wrap_angle(math.atan2(dy, dx) - th)
            omega = max(-max_turn_radps, min(max_turn_radps, 2.5 * err))
            v = min(speed_mps, dist / dt) * max(0.0, math.cos(err)) ** 4
            th = wrap_angle(th + omega * dt)
            x += v * dt * math.cos(th)
            y += v * dt * math.sin(th)
            out.append((x, y, th))
    return np.asarray(out)


@dataclasses.dataclass
class DriftingOdometry:
    """Integrates the true increments with a scale error, a heading drift per metre and noise."""

    rng: np.random.Generator
    scale_error: float = 0.02  # odometry sees 2 % more distance than driven
    heading_drift_rad_per_m: float = math.radians(1.0)
    trans_noise: float = 0.01  # relative std dev per step
    rot_noise_rad: float = math.radians(0.1)  # std dev per step
    pose: Pose2 = (0.0, 0.0, 0.0)

    def step(self, true_prev: Pose2, true_now: Pose2) -> Pose2:
        c, s = math.cos(true_prev[2]), math.sin(true_prev[2])
        dx, dy = true_now[0] - true_prev[0], true_now[1] - true_prev[1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        dth = wrap_angle(true_now[2] - true_prev[2])
        d = math.hypot(lx, ly)
        k = (1.0 + self.scale_error) * (1.0 + self.trans_noise * self.rng.standard_normal())
        dth_odom = dth + self.heading_drift_rad_per_m * d + self.rot_noise_rad * self.rng.standard_normal()
        self.pose = compose(self.pose, (k * lx, k * ly, dth_odom))
        return self.pose


@dataclasses.dataclass
class NoisyLidar:
    """A3-like scans from exact ray casting; valid points only, bearings sorted CCW."""

    caster: RayCaster
    rng: np.random.Generator
    beams: int = 720
    mount: Pose2 = (0.10, 0.0, 0.0)
    range_min: float = 0.2
    range_max: float = 25.0
    dropout: float = 0.05
    noise_scale: float = 1.0  # multiplies the A3 accuracy figures

    def __post_init__(self) -> None:
        self.bearings = -math.pi + (np.arange(self.beams) + 0.5) * (2.0 * math.pi / self.beams)

    def scan(self, base_pose: Pose2) -> tuple[np.ndarray, np.ndarray]:
        lp = compose(base_pose, self.mount)
        r = self.caster.scan(lp, self.bearings, self.range_max)
        rel = np.where(r < 3.0, 0.01, np.where(r < 5.0, 0.02, 0.025)) * self.noise_scale
        noisy = r * (1.0 + rel * self.rng.standard_normal(r.shape))
        keep = np.isfinite(noisy) & (noisy >= self.range_min) & (noisy < self.range_max)
        keep &= self.rng.random(r.shape) >= self.dropout
        return noisy[keep].astype(np.float32), self.bearings[keep].astype(np.float32)


def pose_errors(est: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (m) and absolute heading error (rad) per row."""
    e = np.asarray(est, dtype=np.float64)
    t = np.asarray(truth, dtype=np.float64)
    pos = np.hypot(e[:, 0] - t[:, 0], e[:, 1] - t[:, 1])
    dth = np.abs(np.mod(e[:, 2] - t[:, 2] + np.pi, 2 * np.pi) - np.pi)
    return pos, dth

