"""The static map plus the obstacle layer, for planning and for checking a path ahead.

The obstacle layer (``costmap/obstacles``) is a rolling grid around the robot with its own
resolution and origin; the planner plans on the static map's grid. ``stamp_obstacles`` marks
every static cell that an occupied layer cell covers as occupied (a layer cell coarser than the
map covers several map cells: each is sampled), so the combined map goes through the one
inflation and search the static map does. Unknown layer cells (-1: not seen yet) change nothing:
the layer only adds what the LiDAR saw.

Only what the static map does not already hold counts: a layer point within ``mapped_tolerance_m``
of a mapped obstacle (or of unknown space) is the wall the map already has, seen through a pose
estimate a few centimetres off. Stamping those too would thicken every wall by the localization
error and could close a door the static plan fits through. ``MappedObstacles`` is that test,
built once per map.

``path_blocked`` answers the navigator's question "is the path ahead free?" (``path_blockers``
also names the obstacle points in the way): the first path pose
(the point, heading along the path) where the robot's rectangular footprint, grown by a margin,
would hold an occupied layer cell, looking at most ``lookahead_m`` along the path from a given
index -- the footprint, not the planner's circumscribed inflation, so a robot passing alongside
an obstacle at the planned clearance is not "blocked". Pure numpy: no I/O, no bus.
"""

from __future__ import annotations

import math

import numpy as np

from ..maps.distance import squared_distance_transform
from ..maps.grid import OccupancyGrid
from . import inflation as infl


def obstacle_points(layer: OccupancyGrid, *, occupied_pct: int, step_m: float | None = None) -> np.ndarray:
    """(N, 2) map-frame points covering the cells of ``layer`` at or above ``occupied_pct``
    (``planner.obstacle_occupied_pct``): the cell centres, or a lattice of ``step_m`` inside each
    cell when the cell is larger than that."""
    rows, cols = np.nonzero(layer.data >= occupied_pct)
    if len(rows) == 0:
        return np.zeros((0, 2))
    n = 1 if step_m is None or step_m <= 0 else max(1, int(math.ceil(layer.resolution / step_m - 1e-9)))
    offs = (np.arange(n, dtype=np.float64) + 0.5) / n - 0.5  # fractions of a cell about its centre
    dr, dc = np.meshgrid(offs, offs, indexing="ij")
    r = rows[:, None].astype(np.float64) + dr.ravel()[None, :]
    c = cols[:, None].astype(np.float64) + dc.ravel()[None, :]
    x, y = layer.cell_to_world(r.ravel(), c.ravel())
    return np.column_stack([x, y])


class MappedObstacles:
    """Which map-frame points lie within ``tolerance_m`` of an obstacle or unknown cell of the
    static map (the planner's classification: ``free_threshold_byte``, ``unknown_is_free``)."""

    def __init__(self, static: OccupancyGrid, *, tolerance_m: float, free_threshold_byte: int, unknown_is_free: bool) -> None:
        if not (tolerance_m >= 0 and math.isfinite(tolerance_m)):
            raise ValueError(f"tolerance_m must be a finite number >= 0, got {tolerance_m!r}")
        self.grid = static
        cls = infl.classify_grid(static.data, free_threshold_byte=free_threshold_byte, unknown_is_free=unknown_is_free)
        cells = tolerance_m / static.resolution
        d2 = squared_distance_transform(cls != infl.FREE, max_cells=int(math.ceil(cells)))
        self.near = d2 <= cells * cells + 1e-9

    def unmapped(self, points: np.ndarray) -> np.ndarray:
        """The points that are neither near a mapped obstacle nor outside the static map."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if len(pts) == 0:
            return pts
        r, c = self.grid.world_to_cell(pts[:, 0], pts[:, 1])
        ok = self.grid.in_bounds(r, c)
        keep = np.zeros(len(pts), dtype=bool)
        keep[ok] = ~self.near[r[ok], c[ok]]
        return pts[keep]


def mapped_obstacles(static: OccupancyGrid, planner_cfg) -> MappedObstacles:
    """``MappedObstacles`` of a map with the planner section's classification and tolerance."""
    return MappedObstacles(static, tolerance_m=planner_cfg.mapped_obstacle_tolerance_m,
                           free_threshold_byte=planner_cfg.free_threshold_byte, unknown_is_free=planner_cfg.unknown_is_free)


def stamp_obstacles(static: OccupancyGrid, layer: OccupancyGrid, *, occupied_pct: int,
                    mapped: MappedObstacles | None = None) -> OccupancyGrid:
    """A copy of ``static`` with every cell under an occupied ``layer`` cell set to 100 (only the
    unmapped ones when ``mapped`` is given)."""
    pts = obstacle_points(layer, occupied_pct=occupied_pct, step_m=static.resolution)
    if mapped is not None:
        pts = mapped.unmapped(pts)
    data = static.data.copy()
    if len(pts):
        r, c = static.world_to_cell(pts[:, 0], pts[:, 1])
        ok = static.in_bounds(r, c)
        data[r[ok], c[ok]] = 100
    return OccupancyGrid(data, static.resolution, static.origin)


def path_blocked(points: np.ndarray, start_index: int, obstacles_xy: np.ndarray, *, footprint: tuple[float, float, float],
                 margin_m: float, lookahead_m: float, robot_xy: tuple[float, float] | None = None) -> tuple[int, float] | None:
    """``path_blockers`` without the points: the first blocked path point and its distance, or None."""
    return path_blockers(points, start_index, obstacles_xy, footprint=footprint, margin_m=margin_m, lookahead_m=lookahead_m,
                         robot_xy=robot_xy)[0]


def path_blockers(points: np.ndarray, start_index: int, obstacles_xy: np.ndarray, *, footprint: tuple[float, float, float],
                  margin_m: float, lookahead_m: float,
                  robot_xy: tuple[float, float] | None = None) -> tuple[tuple[int, float] | None, np.ndarray]:
    """The first point of ``points[start_index:]`` (within ``lookahead_m`` of path length, counted
    from ``robot_xy`` when given) where the robot's rectangle ``footprint`` = (front, rear,
    half_width) about base_link, grown by ``margin_m`` and heading along the path, would hold an
    obstacle point, as ``(index, distance along the path to it in m)``; None when the stretch is
    free. At the first point only the part ahead of base_link counts (what is behind the robot
    does not block it from going on); and, second, the (K, 2) obstacle points that any of those
    footprints holds (what blocks the stretch: empty when it is free)."""
    none = (None, np.zeros((0, 2)))
    p = np.asarray(points, dtype=np.float64)
    obstacles_xy = np.asarray(obstacles_xy, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0 or len(obstacles_xy) == 0:
        return none
    front, rear, half = (float(v) + margin_m for v in footprint)
    i0 = min(max(int(start_index), 0), len(p) - 1)
    ahead = p[i0:]
    d = np.diff(ahead, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1]) if len(ahead) > 1 else np.zeros(0)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    if robot_xy is not None:
        along = along + math.hypot(ahead[0, 0] - robot_xy[0], ahead[0, 1] - robot_xy[1])
    keep = along <= lookahead_m
    if not keep.any():
        return none
    # the heading at each point: along the segment leaving it (the last one: the segment into it)
    if len(d):
        heading = np.arctan2(np.append(d[:, 1], d[-1, 1]), np.append(d[:, 0], d[-1, 0]))
    else:
        heading = np.zeros(1)
    ahead, along, heading = ahead[keep], along[keep], heading[keep]
    reach = max(front, rear, half) * math.sqrt(2.0)
    lo, hi = ahead.min(axis=0) - reach, ahead.max(axis=0) + reach
    obs = obstacles_xy[np.all((obstacles_xy >= lo) & (obstacles_xy <= hi), axis=1)]
    if len(obs) == 0:
        return none
    dx = obs[None, :, 0] - ahead[:, None, 0]
    dy = obs[None, :, 1] - ahead[:, None, 1]
    c, s_ = np.cos(heading)[:, None], np.sin(heading)[:, None]
    u = c * dx + s_ * dy           # forward in the pose's frame
    v = -s_ * dx + c * dy          # left
    back = np.full((len(ahead), 1), -rear)
    back[0] = 0.0
    inside = (u <= front) & (u >= back) & (np.abs(v) <= half)
    hit = np.nonzero(inside.any(axis=1))[0]
    if len(hit) == 0:
        return none
    k = int(hit[0])
    return (i0 + k, float(along[k])), obs[inside.any(axis=0)]
