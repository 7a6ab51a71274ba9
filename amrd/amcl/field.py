"""The likelihood-field laser model's precomputation (Thrun et al., Probabilistic Robotics §6.4).

For every map cell: the exact Euclidean distance d to the nearest obstacle surface (see
``distance_field(surface=True)``), saturated at ``max_dist``, and the log-probability of a beam endpoint falling there,

    log p(z) = log( z_hit * exp(-d^2 / (2 sigma_hit^2)) + z_rand / range_max ),

the same unnormalised mixture ROS / Nav2 amcl evaluate per beam, but tabulated once so a beam
costs one float32 load. Endpoints off the map count as d = max_dist. The free cells are kept
as flat indices for drawing random particles (global localization, recovery). The parameters
are the ``amcl`` config section's ``laser_*`` fields; obstacle and free cells are the map's own
(``OccupancyGrid.occupied_mask`` / ``free_mask``, ROS map_server's thresholds).

With ``laser_sigma_hit_range_pct`` the hit model's sigma is a beam's own: the LiDAR's range noise
grows with the range (the RPLIDAR A3's datasheet: 1 % to 3 m, 2 % to 5 m, 2.5 % beyond), and it
moves an endpoint along its beam, so what it adds to the endpoint's distance from the surface is
that noise times the cosine of the beam's incidence on the surface (a wall seen head-on takes it
all, a wall seen at a grazing angle little of it):

    sigma_j = sqrt(sigma_hit^2 + (pct / 100 * r_j * cos(incidence_j))^2)

``laser_sigma_hit_m`` stands for the rest (the map's errors, its cells, the model). Such a beam
is weighed from the distance table and a table of the mixture over d / sigma
(``log_pz_of_u``), one more load a beam than the per-cell table.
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


#: intervals of the mixture's table over the normalised distance u = d / sigma, from 0 to
#: laser_likelihood_max_dist_m / laser_sigma_hit_m (10 at the defaults: 0.0024 a step, 0.5 mm of
#: distance at sigma_hit; rounded to the nearest entry, at most 0.003 nats a beam off, half a step at
#: the mixture's steepest)
LUT_SIZE = 4096

#: a beam's incidence on its surface is the growth of the distance field backed off along the beam
#: (a straight surface: cos(incidence) a metre), taken between two points this far and half a
#: metre farther back from the endpoint (in cells, and m): off the surface's kink, where the
#: symmetric field's slope is not the surface's, and far enough apart for its interpolation
_INCIDENCE_NEAR_CELLS = 2.0
_INCIDENCE_SPAN_M = 0.5
#: an endpoint farther than this from every surface (m) has no surface to take an incidence from
#: (a pose that does not fit it, a reading on something off the map): its full range noise
_INCIDENCE_MAX_DIST_M = 0.3


def log_pz_of_u(u, config: AmclConfig) -> np.ndarray:
    """log p(z) of an endpoint ``u`` of its own sigmas from the nearest surface: the mixture of
    ``log_pz`` with the distance normalised, log(z_hit exp(-u^2 / 2) + z_rand / range_max)."""
    c = config
    return np.log(c.laser_z_hit * np.exp(-0.5 * np.asarray(u, dtype=np.float64) ** 2) + c.laser_z_rand / c.laser_max_range_m)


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
        self.max_dist = float(max_dist)
        # the mixture over u = d / sigma, for beams with their own sigma (laser_sigma_hit_range_pct)
        self.log_pz_u = log_pz_of_u(np.linspace(0.0, max_dist / c.laser_sigma_hit_m, LUT_SIZE + 1), c)

    def beam_scales(self, pose, ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
        """Per beam (endpoints ``ex, ey`` in base_link), the factor that takes its endpoint's
        distance from the surface (m) to an index of ``log_pz_u``: LUT_SIZE / max_dist x
        sigma_hit / sigma_j, with sigma_j the beam's own (module docstring). Its incidence is
        seen from ``pose`` (the estimate: its particles see the surfaces at about the same
        angles), as the growth of the distance field backed off along the beam (the field is
        symmetric about a surface, so either side of it serves). The range is the endpoint's
        distance from base_link (the laser's mount 0.1 m off it on the seed robot: 2.5 mm of sigma). Empty when
        ``laser_sigma_hit_range_pct`` is 0: every beam has sigma_hit, the per-cell table serves."""
        c = self.config
        ex = np.asarray(ex, dtype=np.float64)
        ey = np.asarray(ey, dtype=np.float64)
        if c.laser_sigma_hit_range_pct <= 0.0 or ex.size == 0:
            return np.empty(0)
        r = np.hypot(ex, ey)
        x0, y0, ct, st = float(pose[0]), float(pose[1]), math.cos(float(pose[2])), math.sin(float(pose[2]))
        px, py = x0 + ct * ex - st * ey, y0 + st * ex + ct * ey  # the endpoints in the map
        near = np.minimum(_INCIDENCE_NEAR_CELLS * self.grid.resolution, r)
        far = np.minimum(near + _INCIDENCE_SPAN_M, r)
        with np.errstate(invalid="ignore", divide="ignore"):
            k_near, k_far = 1.0 - near / r, 1.0 - far / r  # along the beam from the robot to the endpoint
            grow = (self._distance_at(x0 + k_far * (px - x0), y0 + k_far * (py - y0))
                    - self._distance_at(x0 + k_near * (px - x0), y0 + k_near * (py - y0))) / (far - near)
        cos_inc = np.where((far > near) & np.isfinite(grow) & (self._distance_at(px, py) <= _INCIDENCE_MAX_DIST_M),
                           np.clip(grow, 0.0, 1.0), 1.0)
        noise = 0.01 * c.laser_sigma_hit_range_pct * r * cos_inc
        sigma = np.sqrt(c.laser_sigma_hit_m ** 2 + noise * noise)
        return np.ascontiguousarray(LUT_SIZE / self.max_dist * c.laser_sigma_hit_m / sigma)

    def _distance_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The distance field (m, saturated) at map points, bilinear between the cell centres;
        max_dist off the map."""
        dx, dy = np.asarray(x, dtype=np.float64) - self.origin_x, np.asarray(y, dtype=np.float64) - self.origin_y
        fx = (self.cos_yaw * dx + self.sin_yaw * dy) * self.inv_res - 0.5
        fy = (-self.sin_yaw * dx + self.cos_yaw * dy) * self.inv_res - 0.5
        h, w = self.distance.shape
        ok = np.isfinite(fx) & np.isfinite(fy) & (fx >= -0.5) & (fx <= w - 0.5) & (fy >= -0.5) & (fy <= h - 0.5)
        out = np.full(np.shape(fx), self.max_dist)
        if not ok.any():
            return out
        gx, gy = np.clip(fx[ok], 0.0, w - 1.0), np.clip(fy[ok], 0.0, h - 1.0)
        c0 = np.minimum(np.floor(gx).astype(np.int64), max(w - 2, 0))
        r0 = np.minimum(np.floor(gy).astype(np.int64), max(h - 2, 0))
        c1, r1 = np.minimum(c0 + 1, w - 1), np.minimum(r0 + 1, h - 1)
        tx, ty = gx - c0, gy - r0
        d = self.distance
        out[ok] = ((1 - ty) * ((1 - tx) * d[r0, c0] + tx * d[r0, c1])
                   + ty * ((1 - tx) * d[r1, c0] + tx * d[r1, c1]))
        return out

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
