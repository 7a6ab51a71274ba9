"""The occupancy grid used by every map consumer, and the seed's frame alignment (§5.3, eq. 5.3).

``data[row, col]``: row 0 is the bottom row of the map image (the row at the YAML origin), as in
ROS ``nav_msgs/OccupancyGrid``; int8 values -1 unknown, 0..100 occupied percent.

Image frame (seed Fig. 5.3): pixel (r, c) counted from the top-left corner of the PGM. The map
frame is the image frame rotated by pi about x (y flips), scaled by the resolution R and
translated so the lower-left pixel corner sits at the YAML origin (X0, Y0), then rotated by the
origin yaw psi about that corner (ROS map_server semantics):

    [x]   [X0]            [cos psi  -sin psi] [R * c          ]
    [y] = [Y0]  +         [sin psi   cos psi] [R * (Ys - r)   ]      (corner of pixel r, c)

With psi = 0 this is exactly the seed's eq. 5.3: x = X0 + R c, y = Y0 + R Ys - R r.
Pixel centres are at (r + 0.5, c + 0.5).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

UNKNOWN = -1
FREE = 0
OCCUPIED = 100
#: ROS map_server's occupied_thresh (0.65) and free_thresh (0.196) in percent: a cell at or above
#: OCCUPIED_PCT is an obstacle, a known cell below FREE_PCT is free.
OCCUPIED_PCT = 65
FREE_PCT = 20


def image_to_map(rows, cols, *, resolution: float, height: int, origin: tuple[float, float, float], center: bool = True):
    """Image pixel coordinates (row from the top, column from the left) -> map (x, y) in metres.

    ``center=True`` gives the centre of the pixel; ``False`` its top-left corner (the seed's
    eq. 5.3 maps corners). Works on scalars or arrays; fractional pixels are allowed.
    """
    r = np.asarray(rows, dtype=np.float64)
    c = np.asarray(cols, dtype=np.float64)
    if center:
        r = r + 0.5
        c = c + 0.5
    lx = resolution * c
    ly = resolution * (height - r)
    x0, y0, yaw = origin
    cs, sn = math.cos(yaw), math.sin(yaw)
    x = x0 + cs * lx - sn * ly
    y = y0 + sn * lx + cs * ly
    return x, y


def map_to_image(x, y, *, resolution: float, height: int, origin: tuple[float, float, float]):
    """Map (x, y) -> fractional image coordinates (row, col); floor() gives the pixel index."""
    x0, y0, yaw = origin
    dx = np.asarray(x, dtype=np.float64) - x0
    dy = np.asarray(y, dtype=np.float64) - y0
    cs, sn = math.cos(yaw), math.sin(yaw)
    lx = cs * dx + sn * dy
    ly = -sn * dx + cs * dy
    col = lx / resolution
    row = height - ly / resolution
    return row, col


@dataclasses.dataclass
class OccupancyGrid:
    data: np.ndarray  # int8 (H, W), row 0 at the origin
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.data = np.ascontiguousarray(self.data, dtype=np.int8)
        if self.data.ndim != 2 or self.data.shape[0] < 1 or self.data.shape[1] < 1:
            raise ValueError(f"occupancy grid must be a non-empty 2-D array, got shape {self.data.shape}")
        if not (self.resolution > 0 and math.isfinite(self.resolution)):
            raise ValueError(f"resolution must be a finite number > 0, got {self.resolution!r}")
        if not all(math.isfinite(v) for v in self.origin):
            raise ValueError(f"origin must be finite, got {self.origin!r}")
        self.origin = tuple(float(v) for v in self.origin)  # type: ignore[assignment]

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    # --- world <-> cell ---------------------------------------------------------------------
    def world_to_cell_f(self, x, y):
        """Fractional (row, col) of world points; cell (i, j) spans [i, i+1) x [j, j+1)."""
        x0, y0, yaw = self.origin
        dx = np.asarray(x, dtype=np.float64) - x0
        dy = np.asarray(y, dtype=np.float64) - y0
        if yaw != 0.0:
            cs, sn = math.cos(yaw), math.sin(yaw)
            dx, dy = cs * dx + sn * dy, -sn * dx + cs * dy
        return dy / self.resolution, dx / self.resolution

    def world_to_cell(self, x, y):
        r, c = self.world_to_cell_f(x, y)
        return np.floor(r).astype(np.int64), np.floor(c).astype(np.int64)

    def cell_to_world(self, row, col):
        """Centre of cell (row, col) in the map frame."""
        lx = (np.asarray(col, dtype=np.float64) + 0.5) * self.resolution
        ly = (np.asarray(row, dtype=np.float64) + 0.5) * self.resolution
        x0, y0, yaw = self.origin
        if yaw != 0.0:
            cs, sn = math.cos(yaw), math.sin(yaw)
            lx, ly = cs * lx - sn * ly, sn * lx + cs * ly
        return x0 + lx, y0 + ly

    def in_bounds(self, row, col):
        row = np.asarray(row)
        col = np.asarray(col)
        return (row >= 0) & (row < self.height) & (col >= 0) & (col < self.width)

    def contains_world(self, x: float, y: float) -> bool:
        r, c = self.world_to_cell(x, y)
        return bool(self.in_bounds(r, c))

    # --- views ------------------------------------------------------------------------------
    def occupied_mask(self, threshold: int = OCCUPIED_PCT) -> np.ndarray:
        return self.data >= threshold

    def free_mask(self, threshold: int = FREE_PCT) -> np.ndarray:
        return (self.data >= 0) & (self.data < threshold)

    def unknown_mask(self) -> np.ndarray:
        return self.data < 0

    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the map area (axis-aligned box of the rotated map)."""
        xs, ys = self.cell_to_world(np.array([-0.5, -0.5, self.height - 0.5, self.height - 0.5]),
                                    np.array([-0.5, self.width - 0.5, -0.5, self.width - 0.5]))
        return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())
