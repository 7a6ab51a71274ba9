"""The obstacle layer on hand-made scans: marking at the endpoints, clearing along the beams,
the range limits, the footprint kept clear, the rolling window."""

import math

import numpy as np
import pytest

from amrd.config import AmrdConfig
from amrd.costmap import FREE, OCCUPIED, UNKNOWN, ObstacleLayer
from amrd.maps.io import load_map
from amrd.sim.raycast import RayCaster

from conftest import SIM_OBSTACLE_THRESHOLD

MOUNT = (0.10, 0.0, 0.0)
BEARINGS = np.linspace(-math.pi, math.pi, 1600, endpoint=False)


def obstacle_layer(**changes) -> ObstacleLayer:
    """The layer of the shipped ``costmap`` section and footprint, with ``changes`` to the section
    (validated)."""
    cfg = AmrdConfig()
    return ObstacleLayer(cfg.costmap.replaced(**changes), cfg.robot.footprint)


def cell(layer, x, y):
    ox, oy = layer.origin
    return layer.data[int(math.floor((y - oy) / layer.resolution)), int(math.floor((x - ox) / layer.resolution))]


def wall_scan(distance_m, n=1600, fov=math.pi / 3):
    """A straight wall ``distance_m`` ahead of the laser, seen over ``fov``."""
    a = np.linspace(-fov / 2, fov / 2, n)
    return a, distance_m / np.cos(a)


def test_endpoints_are_marked_and_the_beams_cleared():
    layer = obstacle_layer()
    a, r = wall_scan(2.02)  # the wall at x = 2.12, inside a cell (not on an edge)
    marked = layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r)
    assert marked == 1600
    assert cell(layer, 2.12, 0.0) == OCCUPIED and cell(layer, 2.12, 0.8) == OCCUPIED
    for x in (0.5, 1.0, 1.5, 2.0):
        assert cell(layer, x, 0.0) == FREE, x
    assert cell(layer, 2.5, 0.0) == UNKNOWN  # behind the wall: never seen
    assert cell(layer, -1.0, 0.0) == UNKNOWN  # outside the field of view


def test_an_obstacle_that_moved_away_is_cleared_by_the_next_scan():
    layer = obstacle_layer()
    a, r = wall_scan(1.52, fov=0.3)
    layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r)
    assert cell(layer, 1.62, 0.0) == OCCUPIED
    a, r = wall_scan(3.02, fov=0.3)  # the person walked on: the beams now reach the far wall
    layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r)
    assert cell(layer, 1.62, 0.0) == FREE and cell(layer, 3.12, 0.0) == OCCUPIED


def test_readings_beyond_the_obstacle_range_only_clear_and_clearing_stops_at_the_raytrace_range():
    layer = obstacle_layer(size_m=12.0, obstacle_max_range_m=2.5, raytrace_max_range_m=4.0)
    a, r = wall_scan(3.02, fov=0.2)
    assert layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r) == 0
    assert cell(layer, 3.12, 0.0) == FREE and cell(layer, 2.9, 0.0) == FREE  # too far to mark: cleared
    a, r = wall_scan(5.02, fov=0.2)
    layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r)
    assert cell(layer, 3.9, 0.0) == FREE and cell(layer, 4.5, 0.0) == UNKNOWN


def test_the_footprint_is_kept_clear():
    layer = obstacle_layer()
    # a reading inside the body (a cable, a hand on the robot) and a mark left from before
    a = np.array([0.0, math.pi / 2])
    r = np.array([0.22, 0.17])
    layer.update_scan((1.0, 1.0, 0.0), MOUNT, a, r)
    assert cell(layer, 1.0 + 0.10 + 0.22, 1.0) == FREE
    assert cell(layer, 1.1, 1.0 + 0.17) == FREE
    assert (layer.data == OCCUPIED).sum() == 0
    off = obstacle_layer(footprint_clearing=False)
    off.update_scan((1.0, 1.0, 0.0), MOUNT, a, r)
    assert (off.data == OCCUPIED).sum() == 2


def test_the_window_rolls_with_the_robot_and_keeps_what_it_saw():
    layer = obstacle_layer(size_m=4.0, resolution_m=0.05)
    a, r = wall_scan(1.02, fov=0.2)
    layer.update_scan((0.0, 0.0, 0.0), MOUNT, a, r)
    assert cell(layer, 1.12, 0.0) == OCCUPIED
    layer.update_scan((1.5, 0.3, 0.0), MOUNT, np.zeros(0), np.zeros(0))  # moved: nothing new seen
    ox, oy = layer.origin
    assert ox <= 1.5 - 1.95 and ox + 4.0 >= 1.5 + 1.95
    assert math.isclose(ox / 0.05, round(ox / 0.05), abs_tol=1e-9)  # on the map frame's lattice
    assert cell(layer, 1.12, 0.0) == OCCUPIED  # kept across the shift
    assert cell(layer, 3.4, 0.3) == UNKNOWN  # scrolled in
    layer.update_scan((10.0, 10.0, 0.0), MOUNT, np.zeros(0), np.zeros(0))  # far away: all new
    assert (layer.data == OCCUPIED).sum() == 0


def test_a_room_scan_marks_its_walls_at_the_right_cells():
    grid = load_map("etc/maps/seed_room.yaml").grid
    pose = (0.5, 0.4, 0.3)
    laser = (pose[0] + 0.10 * math.cos(pose[2]), pose[1] + 0.10 * math.sin(pose[2]), pose[2])
    r = RayCaster(grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD).scan(laser, BEARINGS, 25.0)
    layer = obstacle_layer()
    layer.update_scan(pose, MOUNT, BEARINGS, r)
    occ = layer.to_grid()
    rows, cols = np.nonzero(occ.data == OCCUPIED)
    x, y = occ.cell_to_world(rows, cols)
    mr, mc = grid.world_to_cell(x, y)
    # every marked cell is within one cell of a wall of the true map
    near = np.zeros(len(x), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= grid.data[np.clip(mr + dr, 0, grid.height - 1), np.clip(mc + dc, 0, grid.width - 1)] >= 50
    assert len(x) > 300 and near.all()
    # and what is free is free in the true map
    rows, cols = np.nonzero(occ.data == FREE)
    x, y = occ.cell_to_world(rows, cols)
    mr, mc = grid.world_to_cell(x, y)
    assert np.mean(grid.data[mr, mc] < 50) > 0.995


def test_bad_input_is_refused_with_what_was_wrong():
    layer = obstacle_layer()
    with pytest.raises(ValueError, match="robot pose must be finite"):
        layer.update_scan((math.nan, 0.0, 0.0), MOUNT, np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="angles .* and ranges .* must be 1-D of one length"):
        layer.update_scan((0.0, 0.0, 0.0), MOUNT, np.zeros(2), np.ones(3))
    # NaN, inf and negative ranges are skipped
    assert layer.update_scan((0.0, 0.0, 0.0), MOUNT, np.zeros(3), np.array([np.nan, np.inf, -1.0])) == 0
