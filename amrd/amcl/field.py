"""The likelihood-field laser model's precomputation (Thrun et al., Probabilistic Robotics §6.4).

For every map cell: the exact Euclidean distance d to the nearest obstacle surface (see
``distance_field(surface=True)``), saturated at ``max_dist``, and the log-probability of a beam endpoint falling there,

    log p(z) = log( z_hit * exp(-d^2 / (2 sigma_hit^2)) + z_rand / range_max ),

the same unnormalised mixture ROS / Nav2 amcl evaluate per beam, but tabulated once so a beam
costs one float32 load. Endpoints off the map count as d = max_dist. The free cells are kept
as flat indices for drawing random particles (global localization, recovery). The parameters
are the ``amcl`` config section's ``laser_*`` fields; obstacle and free cells are the map's own
(``OccupancyGrid.occupied_mask`` / ``free_mask``, ROS map_server's thresholds).
"""

from __future__ import annotations

import math

import numpy as np

from ..config.amcl import AmclConfig
from ..maps.distance import (
    DistanceError,
    distances_into,
    obstacle_mask,
    tabulate_distances,
)
from ..maps.grid import OccupancyGrid


def log_pz(dist, config: AmclConfig) -> np.ndarray:
    """log p(z) of a beam endpoint ``dist`` metres from the nearest surface (saturated at
    ``laser_likelihood_max_dist_m``): the mixture above, with the section's ``laser_*`` weights."""
    c = config
    d = np.minimum(np.asarray(dist, dtype=np.float64), c.laser_likelihood_max_dist_m)
    return np.log(c.laser_z_hit * np.exp(-0.5 * (d / c.laser_sigma_hit_m) ** 2) + c.laser_z_rand / c.laser_max_range_m)


def _tables(occupied: np.ndarray, resolution: float, max_dist: float | None, config: AmclConfig | None,
            surface: bool):
    try:
        occ = obstacle_mask(occupied, "occupied mask")
    except DistanceError as exc:
        raise ValueError(str(exc)) from None
    if max_dist is None:  # exact and unsaturated: no tables, sqrt per cell
        if surface:
            raise ValueError("a surface distance field needs max_dist")
        dist = np.empty(occ.shape, dtype=np.float32)
        distances_into(occ, -1, False, float(resolution), dist)
        return dist, None
    max_cells = int(math.ceil(max_dist / resolution)) + 1
    d2 = np.arange(max_cells * max_cells + 1, dtype=np.float64)
    lut_dist = np.sqrt(d2) * resolution
    if surface:
        lut_dist = np.maximum(lut_dist - 0.5 * resolution, 0.0)
    np.minimum(lut_dist, max_dist, out=lut_dist)
    columns = [lut_dist] if config is None else [lut_dist, log_pz(lut_dist, config)]
    lut = np.ascontiguousarray(np.stack(columns, axis=1), dtype=np.float32)  # (T, 1 or 2)
    # one block, so the distance and log-p tables are each a contiguous H x W view
    tables = np.empty((lut.shape[1],) + occ.shape, dtype=np.float32)
    tables[:] = lut[0][:, None, None]  # the obstacle cells, when no surface pass overwrites them
    tabulate_distances(occ, max_cells, lut, tables)  # the cells outside walls
    if surface and occ.any():
        # inside the walls: distance to the free side, so the field is symmetric about the surface
        tabulate_distances(np.ascontiguousarray(occ ^ 1), max_cells, lut, tables)
    return tables[0], (tables[1] if config is not None else None)


def distance_field(occupied: np.ndarray, resolution: float, max_dist: float | None = None, *,
                   surface: bool = False) -> np.ndarray:
    """Exact Euclidean distance (m) from every cell centre to the nearest occupied cell centre.

    ``occupied``: bool/uint8 H x W. Saturates at ``max_dist``; with ``max_dist=None`` it is the
    plain exact transform (+inf everywhere on a map without any obstacle). float32, 0 on obstacles.

    ``surface=True`` gives the distance to the obstacle *surface* instead: half a cell less for
    cells outside the obstacles, and for the obstacle cells their distance to the free side less
    half a cell. A beam ends on the boundary of the cell it hits; centre-to-centre distances
    would put the minimum half a cell inside the wall and pull every pose towards the nearest
    wall (about 2 cm at 0.05 m cells), the symmetric field does not.
    """
    return _tables(occupied, resolution, max_dist, None, surface)[0]


class LikelihoodField:
    """Precomputed tables of one map for the measurement kernel."""

    def __init__(self, grid: OccupancyGrid, config: AmclConfig | None = None) -> None:
        """``config``: the ``amcl`` section (its ``laser_*`` likelihood parameters)."""
        self.grid = grid
        self.config = c = config if config is not None else AmclConfig()
        max_dist = c.laser_likelihood_max_dist_m
        self.distance, self.log_pz = _tables(grid.occupied_mask(), grid.resolution, max_dist, c, True)
        self.log_pz_outside = float(log_pz(max_dist, c))
        self.free = np.ascontiguousarray(grid.free_mask(), dtype=np.uint8)
        # flat indices, not coordinates: 4 bytes per free cell (14 MB on a 2048^2 floor plan)
        self.free_idx = np.flatnonzero(self.free.ravel()).astype(np.int32)
        ox, oy, yaw = grid.origin
        self.origin_x, self.origin_y = float(ox), float(oy)
        self.cos_yaw, self.sin_yaw = math.cos(yaw), math.sin(yaw)
        self.inv_res = 1.0 / grid.resolution

    @property
    def n_free(self) -> int:
        return int(self.free_idx.shape[0])

    def random_free_poses(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n poses uniform over the free cells (uniform inside each cell), uniform heading."""
        cells = self.free_idx[rng.integers(0, self.n_free, n)].astype(np.int64)
        w = self.grid.width
        lx = (cells % w + rng.random(n)) * self.grid.resolution
        ly = (cells // w + rng.random(n)) * self.grid.resolution
        out = np.empty((n, 3))
        out[:, 0] = self.origin_x + self.cos_yaw * lx - self.sin_yaw * ly
        out[:, 1] = self.origin_y + self.sin_yaw * lx + self.cos_yaw * ly
        out[:, 2] = rng.uniform(-np.pi, np.pi, n)
        return out

    def is_free(self, x: float, y: float) -> bool:
        r, c = self.grid.world_to_cell(x, y)
        return bool(self.grid.in_bounds(r, c)) and bool(self.free[int(r), int(c)])
