"""GridPlanner end to end: map-frame paths, spacing, collision-free post-processing, the frame
alignment (eq. 5.3 with origin yaw) and every refusal reason."""

import math
import os

import numpy as np
import pytest

from amrd.config import AmrdConfig
from amrd.maps import OccupancyGrid, image_to_map, load_map
from amrd.planning import FREE, GridPlanner, PlanningError

from conftest import grid_planner

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")


@pytest.fixture(scope="module")
def room():
    return load_map(SEED_ROOM)


def assert_collision_free(planner: GridPlanner, points: np.ndarray, step_m: float = 0.005):
    g = planner.grid
    for a, b in zip(points[:-1], points[1:]):
        n = max(2, int(np.hypot(*(b - a)) / step_m) + 1)
        xs = np.linspace(a[0], b[0], n)
        ys = np.linspace(a[1], b[1], n)
        r, c = g.world_to_cell(xs, ys)
        assert np.all(g.in_bounds(r, c))
        # the exact start lies inside its (free or snapped) cell: skip the first half cell
        ok = planner.classes[r, c] == FREE
        assert ok[1:].all() or (a == points[0]).all(), f"segment {a} -> {b} leaves the free space"


def test_seed_room_path_goes_around_the_central_obstacle(room):
    cfg = AmrdConfig()
    p = GridPlanner.from_config(room.grid, cfg.planner, cfg.robot)
    res = p.plan((0.0, 0.0), (3.8, 2.8))
    pts = res.points
    assert tuple(pts[0]) == (0.0, 0.0) and tuple(pts[-1]) == pytest.approx((3.8, 2.8))
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    assert gaps.max() <= cfg.planner.path_spacing_m + 1e-9
    assert res.length_m == pytest.approx(gaps.sum())
    assert res.length_m > math.hypot(3.8, 2.8) + 0.1  # the straight line crosses the obstacle
    # the smoothed path is never longer than the optimal grid path
    assert res.length_m <= res.cost_cells * room.grid.resolution + 2 * room.grid.resolution
    assert_collision_free(p, pts[1:])
    # it passes the obstacle x [1.5, 2.7], y [0.9, 2.2] with at least the robot radius to spare
    box_d = [max(1.5 - x, 0, x - 2.7) ** 2 + max(0.9 - y, 0, y - 2.2) ** 2 for x, y in pts]
    assert math.sqrt(min(box_d)) >= cfg.robot.footprint.effective_radius_m - room.grid.resolution


def test_seed_square_from_the_pgm_bytes_and_rays_option(room):
    sq = grid_planner(room.grid, inflation="seed_square", boundary_cells=5, image=room.image, clearance_margin_m=0.0)
    res = sq.plan((0.0, 0.0), (3.8, 2.8))
    assert_collision_free(sq, res.points[1:])
    rays = grid_planner(room.grid, neighbours="rays", ray_count=16, ray_length_cells=10, heuristic="euclidean", inflation_radius_m=0.30, clearance_margin_m=0.0)
    res2 = rays.plan((0.0, 0.0), (3.8, 2.8))
    assert_collision_free(rays, res2.points[1:])
    assert rays.algorithm == "astar"


def test_unsmoothed_path_length_is_the_optimal_grid_cost(room):
    p = grid_planner(room.grid, smooth=False, inflation_radius_m=0.30, clearance_margin_m=0.0)
    res = p.plan((0.025, 0.025), (3.825, 2.825))  # cell centres: no partial-cell ends
    assert res.length_m == pytest.approx(res.cost_cells * room.grid.resolution)
    assert_collision_free(p, res.points)


def test_grid_cells_and_image_pixels_agree_with_eq_5_3(room):
    g = room.grid
    for r, c in [(0, 0), (g.height - 1, g.width - 1), (17, 90)]:
        x, y = g.cell_to_world(r, c)
        xi, yi = image_to_map(g.height - 1 - r, c, resolution=g.resolution, height=g.height, origin=g.origin)
        assert (float(x), float(y)) == pytest.approx((float(xi), float(yi)))


def test_rotated_origin_yaw_rotates_the_path():
    data = np.zeros((40, 60), dtype=np.int8)
    data[10:30, 25:30] = 100
    plain = grid_planner(OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0)), inflation_radius_m=0.2, clearance_margin_m=0.0)
    yaw = 0.6
    rot = grid_planner(OccupancyGrid(data, 0.1, (1.0, -2.0, yaw)), inflation_radius_m=0.2, clearance_margin_m=0.0)
    a, b = (0.55, 2.05), (5.45, 2.05)

    def to_rot(p):
        cs, sn = math.cos(yaw), math.sin(yaw)
        return (1.0 + cs * p[0] - sn * p[1], -2.0 + sn * p[0] + cs * p[1])

    r1 = plain.plan(a, b)
    r2 = rot.plan(to_rot(a), to_rot(b))
    assert r1.cost_cells == pytest.approx(r2.cost_cells)
    want = np.array([to_rot(p) for p in r1.points])
    assert np.allclose(r2.points, want, atol=1e-6)


# --- refusals --------------------------------------------------------------------------------------
def enclosed_map():
    data = np.zeros((50, 50), dtype=np.int8)
    data[30:45, 30] = data[30:45, 44] = 100
    data[30, 30:45] = data[44, 30:45] = 100
    return OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))


@pytest.mark.parametrize("goal,reason,words", [
    ((7.0, 1.0), "outside_map", "outside the map"),
    ((-0.01, 1.0), "outside_map", "outside the map"),
    ((3.05, 3.75), "goal_blocked", "inside an obstacle"),
    ((3.25, 3.75), "goal_blocked", "inflation"),
    ((float("nan"), 1.0), "not_a_number", "finite"),
    ((1.0, float("inf")), "not_a_number", "finite"),
    (("a", 1.0), "not_a_number", "two numbers"),
    ((1.0,), "not_a_number", "two numbers"),
    ((3.75, 3.75), "no_path", "no collision-free path"),
])
def test_every_refusal_reason(goal, reason, words):
    p = grid_planner(enclosed_map(), inflation_radius_m=0.25, clearance_margin_m=0.0)
    with pytest.raises(PlanningError) as exc:
        p.plan((1.0, 1.0), goal)
    assert exc.value.reason == reason
    assert words in str(exc.value)


def test_goal_snapped_to_the_nearest_free_cell_within_the_radius():
    grid = enclosed_map()
    strict = grid_planner(grid, inflation_radius_m=0.25, clearance_margin_m=0.0)
    with pytest.raises(PlanningError, match="inflation"):
        strict.plan((1.0, 1.0), (2.85, 1.0 + 2.0))  # beside the box's left wall, inside its inflation
    snap = grid_planner(grid, inflation_radius_m=0.25, goal_snap_radius_m=0.5, clearance_margin_m=0.0)
    res = snap.plan((1.0, 1.0), (2.85, 3.0))
    assert res.goal_snapped
    gx, gy = res.goal_xy
    assert math.hypot(gx - 2.85, gy - 3.0) <= 0.5
    r, c = grid.world_to_cell(gx, gy)
    assert snap.classes[int(r), int(c)] == FREE
    # too far from any free cell: still refused, and the message says how far it looked
    far = grid_planner(grid, inflation_radius_m=0.25, goal_snap_radius_m=0.05, clearance_margin_m=0.0)
    with pytest.raises(PlanningError, match="no free cell within 0.05 m"):
        far.plan((1.0, 1.0), (3.05, 3.75))


def test_start_in_the_inflation_is_snapped_out_but_not_from_deep_inside():
    grid = enclosed_map()
    p = grid_planner(grid, inflation_radius_m=0.25, clearance_margin_m=0.0)
    res = p.plan((2.85, 3.0), (1.0, 1.0))  # the robot brushed the wall
    assert res.start_snapped and tuple(res.points[0]) == (2.85, 3.0)
    with pytest.raises(PlanningError) as exc:
        p.plan((-1.0, 1.0), (1.0, 1.0))
    assert exc.value.reason == "start_outside_map"
    data = np.zeros((50, 50), dtype=np.int8)
    data[:, 20:35] = 100
    thick = grid_planner(OccupancyGrid(data, 0.1), inflation_radius_m=0.25, clearance_margin_m=0.0)
    with pytest.raises(PlanningError) as exc:
        thick.plan((2.75, 2.5), (1.0, 1.0))
    assert exc.value.reason == "start_blocked"


def test_unknown_space_refused_unless_configured():
    data = np.zeros((30, 30), dtype=np.int8)
    data[:, 15:] = -1
    with pytest.raises(PlanningError, match="unknown space"):
        grid_planner(OccupancyGrid(data, 0.1), inflation_radius_m=0.1, clearance_margin_m=0.0).plan((0.5, 0.5), (2.5, 0.5))
    res = grid_planner(OccupancyGrid(data, 0.1), inflation_radius_m=0.1, unknown_is_free=True, clearance_margin_m=0.0).plan((0.5, 0.5), (2.5, 0.5))
    assert res.length_m == pytest.approx(2.0, abs=0.11)


def test_explored_cells_recorded_for_the_debug_image(room):
    p = grid_planner(room.grid, inflation_radius_m=0.30, clearance_margin_m=0.0)
    res = p.plan((0.0, 0.0), (3.8, 2.8), record=True)
    assert res.explored is not None and res.explored.shape == room.grid.shape
    assert res.explored.sum() > 20
    assert p.plan((0.0, 0.0), (3.8, 2.8)).explored is None


def test_constructor_errors():
    g = enclosed_map()
    with pytest.raises(ValueError, match="image shape"):
        grid_planner(g, image=np.zeros((3, 3), dtype=np.uint8))
    with pytest.raises(TypeError):
        grid_planner(np.zeros((3, 3)))


def _clearance_to_box(pts, box=(1.5, 2.7, 0.9, 2.2)):
    x0, x1, y0, y1 = box
    return min(math.hypot(max(x0 - x, 0, x - x1), max(y0 - y, 0, y - y1)) for x, y in pts)


def test_preferred_clearance_keeps_off_the_obstacle_where_there_is_room(room):
    tight = grid_planner(room.grid, inflation_radius_m=0.30, clearance_margin_m=0.0)
    roomy = grid_planner(room.grid, inflation_radius_m=0.30, clearance_margin_m=0.15)
    a = tight.plan((0.0, 0.0), (3.8, 2.8))
    b = roomy.plan((0.0, 0.0), (3.8, 2.8))
    assert a.clearance == "minimum" and b.clearance == "preferred"
    assert _clearance_to_box(a.points) < 0.30 + 0.06
    assert _clearance_to_box(b.points) >= 0.45 - 0.06  # a cell of rounding
    assert b.length_m >= a.length_m  # the price: a slightly longer path
    assert_collision_free(roomy, b.points[1:])


def test_preferred_clearance_falls_back_through_a_narrow_door():
    data = np.zeros((60, 60), dtype=np.int8)
    data[:, 30] = 100
    data[27:34, 30] = 0  # a 0.7 m door: open for the 0.3 m radius, closed for 0.3 + 0.15
    grid = OccupancyGrid(data, 0.1)
    p = grid_planner(grid, inflation_radius_m=0.3, clearance_margin_m=0.15)
    res = p.plan((1.5, 3.0), (4.5, 3.05))
    assert res.clearance == "minimum"
    assert_collision_free(p, res.points[1:])
    # with the door wide open the margin holds
    data[20:41, 30] = 0
    res = grid_planner(OccupancyGrid(data, 0.1), inflation_radius_m=0.3, clearance_margin_m=0.15).plan((1.5, 3.0), (4.5, 3.05))
    assert res.clearance == "preferred"


def test_preferred_clearance_joins_a_goal_close_to_a_wall():
    data = np.zeros((50, 50), dtype=np.int8)
    data[:, 49] = 100  # a wall at x = 4.9 m
    p = grid_planner(OccupancyGrid(data, 0.1), inflation_radius_m=0.3, clearance_margin_m=0.2)
    goal = (4.45, 2.55)  # 0.4 m from the wall: free, but inside the margin
    res = p.plan((0.55, 2.55), goal)
    assert res.clearance == "preferred" and not res.goal_snapped
    assert tuple(res.points[-1]) == pytest.approx(goal)
    assert_collision_free(p, res.points[1:])
    assert res.length_m == pytest.approx(3.9, abs=0.01)  # straight along the row: the join is on the line


def test_preferred_clearance_not_taken_when_the_detour_is_too_long():
    data = np.zeros((80, 120), dtype=np.int8)
    data[40, :] = 100  # a wall across the map with a narrow door near the start and a wide one far away
    data[40, 10:17] = 0    # 0.7 m: only the bare inflation passes
    data[40, 100:115] = 0  # 1.5 m: roomy
    grid = OccupancyGrid(data, 0.1)
    a, b = (1.35, 2.0), (1.35, 6.0)
    strict = grid_planner(grid, inflation_radius_m=0.3, clearance_margin_m=0.15, clearance_max_detour=0.25).plan(a, b)
    assert strict.clearance == "minimum" and strict.length_m < 4.5  # through the narrow door
    lax = grid_planner(grid, inflation_radius_m=0.3, clearance_margin_m=0.15, clearance_max_detour=10.0).plan(a, b)
    assert lax.clearance == "preferred" and lax.length_m > 15.0  # the long way round, through the wide door
