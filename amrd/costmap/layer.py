"""The obstacle layer: a rolling occupancy grid around the robot built from the scans, as Nav2's
``ObstacleLayer`` in a rolling-window local costmap (pure numerics: arrays in, arrays out).

- The grid is ``size_m`` square at ``resolution_m``, on the map frame's lattice (cell edges at
  multiples of the resolution), and is re-centred on the robot before each update: cells that
  scroll in are unknown (-1), cells that stay keep what was seen.
- Each beam clears the cells it passes through (Bresenham line from the laser to the endpoint,
  the endpoint's cell excluded) up to ``raytrace_max_range_m``, then marks its endpoint's cell
  occupied (100) when its range is at most ``obstacle_max_range_m``; a longer reading only clears
  (Nav2's ``obstacle_max_range`` / ``raytrace_max_range``). All beams clear first and mark after,
  so a beam never erases what another one just saw.
- The robot's own footprint is cleared last (``footprint_clearing``): the body is never an
  obstacle to itself, and a person who walked through it leaves no ghost.

Values are ROS occupancy: -1 unknown (never seen), 0 free, 100 occupied; published as
``OccupancyGridMsg`` (``costmap/obstacles``, map frame). One compiled kernel does the clearing,
the marking and the footprint for a whole scan, from its angles and ranges.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ..maps.grid import OccupancyGrid
from ..maps.lines import line_start, line_step

if TYPE_CHECKING:
    from ..config.costmap import CostmapConfig
    from ..config.robot import Footprint

UNKNOWN = -1
FREE = 0
OCCUPIED = 100


@njit(cache=True, nogil=True)
def _scan_kernel(grid, res, ox, oy, lx, ly, lth, angles, ranges, obstacle_max, raytrace_max,
                 fx, fy, fth, front, rear, half_width, clear_footprint):
    """One scan from a laser at (lx, ly, lth) (map frame; ``angles`` in the laser frame): clear
    along every beam (Bresenham) up to min(range, raytrace_max), its end cell excluded when it
    is a marking beam's endpoint; then mark the endpoints of the beams with range <=
    obstacle_max; then clear the footprint at (fx, fy, fth). The grid's cell (0, 0) has its
    corner at (ox, oy). Returns the number of marked endpoints."""
    h, w = grid.shape
    n = angles.shape[0]
    gx = (lx - ox) / res
    gy = (ly - oy) / res
    c0 = int(math.floor(gx))
    r0 = int(math.floor(gy))
    if r0 < 0 or r0 >= h or c0 < 0 or c0 >= w:
        return 0
    for i in range(n):
        rng = ranges[i]
        if not (rng >= 0.0) or not math.isfinite(rng):
            continue
        a = angles[i] + lth
        da = math.cos(a)
        db = math.sin(a)
        reach = min(rng, raytrace_max)
        c1 = int(math.floor(gx + da * reach / res))
        r1 = int(math.floor(gy + db * reach / res))
        keep_last = rng <= obstacle_max and rng <= raytrace_max
        c = c0
        r = r0
        dr, dc, step_r, step_c, err = line_start(r0, c0, r1, c1)
        while True:
            at_end = c == c1 and r == r1
            if at_end and keep_last:
                break
            grid[r, c] = 0
            if at_end:
                break
            r, c, err = line_step(r, c, err, dr, dc, step_r, step_c)
            if r < 0 or r >= h or c < 0 or c >= w:
                break  # the laser is inside the grid: a beam that left it stays out
    marked = 0
    for i in range(n):
        rng = ranges[i]
        if not (rng >= 0.0) or not (rng <= obstacle_max):
            continue
        a = angles[i] + lth
        c = int(math.floor(gx + math.cos(a) * rng / res))
        r = int(math.floor(gy + math.sin(a) * rng / res))
        if 0 <= r < h and 0 <= c < w:
            grid[r, c] = 100
            marked += 1
    if clear_footprint:
        co = math.cos(fth)
        si = math.sin(fth)
        reach = math.sqrt(max(front, rear) ** 2 + half_width ** 2)
        cmin = max(0, int(math.floor((fx - reach - ox) / res)))
        cmax = min(w - 1, int(math.floor((fx + reach - ox) / res)))
        rmin = max(0, int(math.floor((fy - reach - oy) / res)))
        rmax = min(h - 1, int(math.floor((fy + reach - oy) / res)))
        for r in range(rmin, rmax + 1):
            y = oy + (r + 0.5) * res - fy
            for c in range(cmin, cmax + 1):
                x = ox + (c + 0.5) * res - fx
                u = co * x + si * y
                v = -si * x + co * y
                if -rear <= u <= front and -half_width <= v <= half_width:
                    grid[r, c] = 0
    return marked


class ObstacleLayer:
    """A rolling obstacle grid (see the module docstring), cleared under the robot's rectangular
    footprint about base_link."""

    def __init__(self, config: CostmapConfig, footprint: Footprint) -> None:
        """``config``: the ``costmap`` section (every parameter, its default and its check are
        defined there once; a test varies one with ``config.replaced(...)``); ``footprint``:
        ``robot.footprint``."""
        self.resolution = float(config.resolution_m)
        self.cells = int(round(config.size_m / config.resolution_m))
        self.obstacle_max_range = float(config.obstacle_max_range_m)
        self.raytrace_max_range = float(config.raytrace_max_range_m)
        self.front, self.rear, self.half_width = float(footprint.front_m), float(footprint.rear_m), float(footprint.half_width_m)
        self.footprint_clearing = bool(config.footprint_clearing)
        self.data = np.full((self.cells, self.cells), UNKNOWN, dtype=np.int8)
        self._i0 = 0  # lattice index of column 0 / row 0 (origin = index * resolution)
        self._j0 = 0
        self._placed = False

    @property
    def origin(self) -> tuple[float, float]:
        return (self._i0 * self.resolution, self._j0 * self.resolution)

    def recenter(self, x: float, y: float) -> None:
        """Scroll the window so that (x, y) is in its central cell; what stays in it is kept."""
        n = self.cells
        i0 = int(math.floor(x / self.resolution)) - n // 2
        j0 = int(math.floor(y / self.resolution)) - n // 2
        if not self._placed:
            self._i0, self._j0, self._placed = i0, j0, True
            return
        di, dj = i0 - self._i0, j0 - self._j0
        if di == 0 and dj == 0:
            return
        new = np.full_like(self.data, UNKNOWN)
        if abs(di) < n and abs(dj) < n:
            # new[r, c] = old[r + dj, c + di]
            new[max(0, -dj): n - max(0, dj), max(0, -di): n - max(0, di)] = \
                self.data[max(0, dj): n - max(0, -dj), max(0, di): n - max(0, -di)]
        self.data = new
        self._i0, self._j0 = i0, j0

    def update_scan(self, robot_pose: Sequence[float], laser_mount: Sequence[float], angles: np.ndarray,
                    ranges: np.ndarray) -> int:
        """One ``LaserScan`` (laser frame, CCW ``angles`` in rad, ``ranges`` in m; NaN, inf and
        negative ranges are skipped) taken at ``robot_pose`` (map frame) with the laser at
        ``laser_mount`` on base_link. Returns the number of endpoints marked."""
        x, y, th = (float(v) for v in robot_pose)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(th)):
            raise ValueError(f"obstacle layer: robot pose must be finite, got {tuple(robot_pose)!r}")
        a = np.ascontiguousarray(angles, dtype=np.float64)
        r = np.ascontiguousarray(ranges, dtype=np.float64)
        if a.shape != r.shape or a.ndim != 1:
            raise ValueError(f"obstacle layer: angles {a.shape} and ranges {r.shape} must be 1-D of one length")
        mx, my, mth = (float(v) for v in laser_mount)
        c, s = math.cos(th), math.sin(th)
        self.recenter(x, y)
        ox, oy = self.origin
        return int(_scan_kernel(self.data, self.resolution, ox, oy, x + c * mx - s * my, y + s * mx + c * my, th + mth,
                                a, r, self.obstacle_max_range, self.raytrace_max_range, x, y, th,
                                self.front, self.rear, self.half_width, self.footprint_clearing))

    def to_grid(self) -> OccupancyGrid:
        """A copy as an ``OccupancyGrid`` in the map frame."""
        ox, oy = self.origin
        return OccupancyGrid(self.data.copy(), self.resolution, (ox, oy, 0.0))

    def clear(self) -> None:
        self.data.fill(UNKNOWN)
        self._placed = False

    def warm_up(self) -> None:
        """Compile the kernel now (numba caches it on disk)."""
        saved, placed, ij = self.data.copy(), self._placed, (self._i0, self._j0)
        self.update_scan((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), np.array([0.0]), np.array([1.0]))
        self.data, self._placed, (self._i0, self._j0) = saved, placed, ij


def warm_up() -> None:
    """Compile the layer's kernel (``amrd warmup``; the costmap service does it in ``start()``)."""
    from ..config import AmrdConfig

    cfg = AmrdConfig()
    ObstacleLayer(cfg.costmap.replaced(size_m=1.0), cfg.robot.footprint).warm_up()
