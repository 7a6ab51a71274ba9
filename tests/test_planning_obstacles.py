"""The static map plus the obstacle layer (``amrd.planning.obstacles``): stamping across
resolutions, only unmapped obstacles counting, and the path-ahead check."""

import numpy as np
import pytest

from amrd.config import AmrdConfig
from amrd.maps import OccupancyGrid
from amrd.planning.obstacles import MappedObstacles, obstacle_points, path_blocked, stamp_obstacles

PLANNER = AmrdConfig().planner  # the classification and the occupied threshold of the shipped config


def room():
    data = np.zeros((40, 60), dtype=np.int8)  # 0.05 m cells, x [0, 3], y [0, 2]
    data[:, 0] = data[:, -1] = data[0, :] = data[-1, :] = 100
    return OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))


def test_a_coarse_layer_cell_covers_every_map_cell_under_it():
    static = room()
    lay = OccupancyGrid(np.full((10, 10), -1, dtype=np.int8), 0.2, (1.0, 0.5, 0.0))
    lay.data[2, 3] = 100   # x [1.6, 1.8], y [0.9, 1.1]
    lay.data[5, 5] = 40    # below the occupied threshold: not an obstacle
    lay.data[6, 6] = 0     # seen free: changes nothing (the layer only adds)
    out = stamp_obstacles(static, lay, occupied_pct=PLANNER.obstacle_occupied_pct)
    added = (out.data == 100) & (static.data != 100)
    rows, cols = np.nonzero(added)
    assert added.sum() == 16  # 4 x 4 map cells of 0.05 m under one 0.2 m cell
    xs, ys = static.cell_to_world(rows, cols)
    assert xs.min() > 1.6 and xs.max() < 1.8 and ys.min() > 0.9 and ys.max() < 1.1
    assert np.array_equal(out.data[~added], static.data[~added]) and out.data is not static.data


def test_only_unmapped_obstacles_are_stamped():
    static = room()
    mapped = MappedObstacles(static, tolerance_m=0.15, free_threshold_byte=PLANNER.free_threshold_byte,
                             unknown_is_free=PLANNER.unknown_is_free)
    pts = np.array([[0.1, 1.0],     # 0.1 m from the left wall (the wall seen with a pose error)
                    [1.5, 1.0],     # in the open: new
                    [5.0, 1.0]])    # outside the map
    assert mapped.unmapped(pts).tolist() == [[1.5, 1.0]]
    lay = OccupancyGrid(np.zeros((40, 60), dtype=np.int8), 0.05, (0.0, 0.0, 0.0))
    lay.data[20, 2] = lay.data[20, 30] = 100
    out = stamp_obstacles(static, lay, occupied_pct=PLANNER.obstacle_occupied_pct, mapped=mapped)
    assert out.data[20, 30] == 100 and out.data[20, 2] == 0
    with pytest.raises(ValueError, match="tolerance_m"):
        MappedObstacles(static, tolerance_m=float("nan"), free_threshold_byte=250, unknown_is_free=False)


FOOTPRINT = (0.38, 0.15, 0.23)  # front, rear, half width (the seed robot)


def test_path_blocked_is_the_footprint_along_the_path_ahead():
    path = np.column_stack([np.linspace(0.0, 3.0, 13), np.zeros(13)])  # 0.25 m spacing along x
    obs = np.array([[2.0, 0.2]])  # 0.2 m left of the path: inside the 0.23 m half width
    kw = {"footprint": FOOTPRINT, "margin_m": 0.05}
    assert path_blocked(path, 0, obs, lookahead_m=1.0, robot_xy=(0.0, 0.0), **kw) is None  # beyond the look-ahead
    idx, along = path_blocked(path, 0, obs, lookahead_m=2.5, robot_xy=(0.0, 0.0), **kw)
    assert idx == 7 and along == pytest.approx(1.75)  # x = 1.75: the front (0.38 + 0.05) reaches x = 2.18
    # alongside at the planner's clearance (0.44 m off the path) is not blocked
    assert path_blocked(path, 0, np.array([[2.0, 0.44]]), lookahead_m=2.5, **kw) is None
    assert path_blocked(path, 10, obs, lookahead_m=2.5, **kw) is None  # already past it
    assert path_blocked(path, 0, np.zeros((0, 2)), lookahead_m=2.5, **kw) is None
    # what is behind the robot does not block it; at a later pose the rear counts
    assert path_blocked(path, 4, np.array([[0.9, 0.0]]), lookahead_m=2.5, robot_xy=(1.0, 0.0), **kw) is None
    # the heading follows the path: on a path turning up, a point left of the old heading is ahead
    bend = np.array([[0.0, 0.0], [0.25, 0.0], [0.5, 0.0], [0.5, 0.25], [0.5, 0.5], [0.5, 0.75]])
    hit = path_blocked(bend, 0, np.array([[0.5, 1.1]]), lookahead_m=2.0, **kw)
    assert hit is not None and hit[0] == 5  # (0.5, 0.75) heading up: its front reaches y 1.18
    # the distance counts from the robot to the path point it is at
    idx, along = path_blocked(path, 4, obs, lookahead_m=2.5, robot_xy=(1.0, -0.3), **kw)
    assert idx == 7 and along == pytest.approx(0.3 + 0.75)


def test_obstacle_points_are_the_occupied_cell_centres():
    lay = OccupancyGrid(np.zeros((3, 3), dtype=np.int8), 0.1, (1.0, 2.0, 0.0))
    lay.data[1, 2] = 100
    np.testing.assert_allclose(obstacle_points(lay, occupied_pct=PLANNER.obstacle_occupied_pct), [[1.25, 2.15]])
    assert obstacle_points(OccupancyGrid(np.zeros((3, 3), dtype=np.int8), 0.1), occupied_pct=PLANNER.obstacle_occupied_pct).shape == (0, 2)
