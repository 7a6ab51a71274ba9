"""Exact grid ray casting (Amanatides & Woo voxel traversal) against the true world map.

Used by the simulated LiDAR (the world answers the emulator's bearings with true ranges) and by
tests that need synthetic scans. One compiled kernel; a ray that leaves the map or exceeds
``max_range`` returns ``inf`` (no return), a ray starting inside an obstacle returns 0.
The map origin yaw must be 0 (true worlds are generated axis-aligned). Obstacles that are not in
the grid (a scenario's boxes, discs and people) are passed as shapes and hit exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..maps.grid import OccupancyGrid
from .obstacles import cast_shapes


@njit(cache=True, nogil=True, inline="always")
def _axis_start(d, cell, g):
    """One axis of the traversal for a ray of direction cosine ``d`` from grid coordinate ``g``
    in cell ``cell``: the cell step (+1, -1, 0), the ray length per cell crossed and the length
    to the first cell boundary (in cells; inf along an axis the ray does not move on)."""
    if d > 0.0:
        td = 1.0 / d
        return 1, td, (cell + 1.0 - g) * td
    if d < 0.0:
        td = -1.0 / d
        return -1, td, (g - cell) * td
    return 0, np.inf, np.inf


@njit(cache=True, nogil=True)
def _cast_rays_kernel(occ, ox, oy, res, xs, ys, angles, max_range, out):
    h, w = occ.shape
    max_t = max_range / res
    for i in range(angles.shape[0]):
        gx = (xs[i] - ox) / res
        gy = (ys[i] - oy) / res
        col = int(math.floor(gx))
        row = int(math.floor(gy))
        if row < 0 or row >= h or col < 0 or col >= w:
            out[i] = np.inf
            continue
        if occ[row, col]:
            out[i] = 0.0
            continue
        stepx, tdx, tmx = _axis_start(math.cos(angles[i]), col, gx)
        stepy, tdy, tmy = _axis_start(math.sin(angles[i]), row, gy)
        result = np.inf
        while True:
            if tmx < tmy:
                t = tmx
                col += stepx
                tmx += tdx
            else:
                t = tmy
                row += stepy
                tmy += tdy
            if t > max_t or row < 0 or row >= h or col < 0 or col >= w:
                break
            if occ[row, col]:
                result = t * res
                break
        out[i] = result


class RayCaster:
    """Casts rays in a fixed world. ``occupied_threshold``: cells with data >= it block rays
    (a true world's: ``sim.physics.obstacle_threshold``); unknown cells (-1) do not (outside the
    walls of a true world is unknown)."""

    def __init__(self, grid: OccupancyGrid, *, occupied_threshold: int) -> None:
        if grid.origin[2] != 0.0:
            raise ValueError("RayCaster needs an axis-aligned map (origin yaw 0)")
        self.grid = grid
        self.occ = np.ascontiguousarray(grid.data >= occupied_threshold, dtype=np.uint8)
        self.ox, self.oy = float(grid.origin[0]), float(grid.origin[1])
        self.res = float(grid.resolution)

    def cast(self, x, y, angles, max_range: float = 25.0, shapes: np.ndarray | None = None) -> np.ndarray:
        """Ranges (m) from (x, y) along world-frame ``angles``; x, y scalars or per-ray arrays.
        ``shapes``: obstacles that are not in the grid (``amrd.sim.obstacles`` rows), hit exactly."""
        a = np.ascontiguousarray(angles, dtype=np.float64).ravel()
        xs = np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), a.shape))
        ys = np.ascontiguousarray(np.broadcast_to(np.asarray(y, dtype=np.float64), a.shape))
        out = np.empty(a.shape, dtype=np.float64)
        _cast_rays_kernel(self.occ, self.ox, self.oy, self.res, xs, ys, a, float(max_range), out)
        if shapes is not None and shapes.shape[0]:
            cast_shapes(xs, ys, a, shapes, out)
            out[out > max_range] = np.inf
        return out

    def scan(self, pose, bearings, max_range: float = 25.0, shapes: np.ndarray | None = None) -> np.ndarray:
        """Ranges for bearings (laser frame, CCW) from a laser at ``pose`` = (x, y, theta)."""
        x, y, th = pose
        return self.cast(x, y, np.asarray(bearings, dtype=np.float64) + th, max_range, shapes)
