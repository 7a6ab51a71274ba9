"""SE(2) helpers: poses are (x, y, theta) with theta in radians, counter-clockwise.

``compose(a, b)`` is a ∘ b: b expressed in a's frame, mapped to a's parent frame. With
T_map_odom and T_odom_base, ``compose(T_map_odom, T_odom_base)`` is T_map_base (seed Fig. 4.2).
Pure numpy / math, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    w = math.fmod(a + math.pi, TWO_PI)
    if w <= 0.0:
        w += TWO_PI
    return w - math.pi


def wrap_angles(a: np.ndarray) -> np.ndarray:
    """Vectorised ``wrap_angle`` to (-pi, pi]."""
    w = np.mod(np.asarray(a, dtype=np.float64) + np.pi, TWO_PI)
    w = np.where(w <= 0.0, w + TWO_PI, w)
    return w - np.pi


def compose(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    ax, ay, at = a
    bx, by, bt = b
    c, s = math.cos(at), math.sin(at)
    return (ax + c * bx - s * by, ay + s * bx + c * by, wrap_angle(at + bt))


def inverse(a: tuple[float, float, float]) -> tuple[float, float, float]:
    ax, ay, at = a
    c, s = math.cos(at), math.sin(at)
    return (-c * ax - s * ay, s * ax - c * ay, wrap_angle(-at))


def between(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float, float]:
    """Relative pose of b seen from a: a^-1 ∘ b."""
    return compose(inverse(a), b)


def transform_points(pose: tuple[float, float, float], pts: np.ndarray) -> np.ndarray:
    """Map Nx2 points from the pose's frame to its parent frame."""
    x, y, t = pose
    c, s = math.cos(t), math.sin(t)
    p = np.asarray(pts, dtype=np.float64)
    out = np.empty_like(p)
    out[:, 0] = x + c * p[:, 0] - s * p[:, 1]
    out[:, 1] = y + s * p[:, 0] + c * p[:, 1]
    return out
