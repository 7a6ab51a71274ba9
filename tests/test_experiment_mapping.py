"""The mapping phase (seed §4.1) end to end: a route through the simulated seed room with the scan
matcher in mapping mode, the map saved through ``map/save`` and compared with the true map."""

from __future__ import annotations

import asyncio
import math
import os

import pytest

from amrd.experiment import mapping as MP
from amrd.experiment.runner import load_base_config
from amrd.maps.io import load_map


@pytest.mark.parametrize("route", [MP.SEED_ROOM_ROUTE, MP.SHORT_ROUTE])
def test_route_clears_every_obstacle_of_the_true_map(route):
    """The robot turns in place on the route, so every route point keeps the footprint's
    circumscribed radius plus a margin from every obstacle cell's edge."""
    import numpy as np

    from amrd.experiment.metrics import resample_polyline
    from amrd.experiment.runner import resolve

    base = load_base_config("etc/sim.yaml")
    fp = base.robot.footprint
    r_circ = math.hypot(max(fp.front_m, fp.rear_m), fp.half_width_m)
    grid = load_map(resolve(base.sim.map_file)).grid
    occ = np.argwhere(grid.data >= 50)
    ox, oy = grid.cell_to_world(occ[:, 0], occ[:, 1])
    pts = resample_polyline(np.vstack([[0.0, 0.0], np.array(route)]), 0.05)
    d = np.sqrt((pts[:, None, 0] - ox[None, :]) ** 2 + (pts[:, None, 1] - oy[None, :]) ** 2).min(axis=1)
    assert d.min() - grid.resolution / 2 > r_circ + 0.03


def test_route_command_turns_in_place_then_drives():
    opts = MP.MappingOptions()
    v, w = MP.route_command((0.0, 0.0, 0.0), (0.0, 1.0), opts)   # 90 deg to the left: turn in place
    assert v == 0.0 and w == pytest.approx(opts.max_turn_radps)
    v, w = MP.route_command((0.0, 0.0, 0.0), (2.0, 0.1), opts)   # nearly ahead: drive, capped
    assert v == pytest.approx(opts.max_speed_mps, rel=0.05) and abs(w) < 0.2


@pytest.mark.timeout(120)
async def test_mapping_phase_builds_a_map_that_matches_the_true_one(tmp_path):
    base = load_base_config("etc/sim.yaml")
    opts = MP.MappingOptions(out=str(tmp_path), name="built", seed=2, time_scale=1.0, route=MP.SHORT_ROUTE,
                             max_speed_mps=0.3, timeout_s=80.0)
    res = await asyncio.wait_for(MP.run_mapping(base, opts), timeout=110.0)
    assert os.path.exists(res["yaml"]) and os.path.exists(os.path.join(tmp_path, "built.pgm"))
    assert res["collisions"] == 0
    assert res["recall"] >= 0.9, res
    assert res["precision"] >= 0.8, res
    built = load_map(res["yaml"]).grid
    assert math.isclose(built.resolution, base.slam.resolution_m)


def _hospital():
    from amrd.config import AmrdConfig

    return load_map("etc/maps/hospital_floor.yaml").grid, AmrdConfig()


def test_planned_tour_on_the_hospital_floor_is_closed_long_enough_and_keeps_the_footprint_clear():
    """The tour is planned on the true map: it ends at its start, is at least as long as asked
    (at most a quarter more), and every point of it keeps the footprint's circumscribed radius
    plus the clearance from every obstacle cell (the follower turns in place at its corners)."""
    import numpy as np
    from scipy import ndimage

    grid, cfg = _hospital()
    start = (14.0, 18.0)
    route = MP.plan_route(grid, start, 120.0, 2, cfg.robot, cfg.planner, clearance_m=0.15)
    pts = np.vstack([start, route])
    assert np.allclose(route[-1], start)
    length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
    assert 120.0 <= length <= 1.25 * 120.0
    fp = cfg.robot.footprint
    r_circ = math.hypot(max(fp.front_m, fp.rear_m), fp.half_width_m)
    from amrd.experiment.metrics import resample_polyline

    dense = resample_polyline(pts, 0.05)
    clearance = ndimage.distance_transform_edt(grid.data < 50) * grid.resolution
    r = np.floor((dense[:, 1] - grid.origin[1]) / grid.resolution).astype(int)
    c = np.floor((dense[:, 0] - grid.origin[0]) / grid.resolution).astype(int)
    assert clearance[r, c].min() > r_circ + 0.15 - grid.resolution
    # the same seed plans the same tour; another seed another one
    assert np.array_equal(route, MP.plan_route(grid, start, 120.0, 2, cfg.robot, cfg.planner, clearance_m=0.15))
    assert not np.array_equal(route, MP.plan_route(grid, start, 120.0, 3, cfg.robot, cfg.planner, clearance_m=0.15))


def test_planned_tour_refuses_a_start_with_nowhere_to_go():
    from amrd.experiment.setup import ExperimentError

    grid, cfg = _hospital()
    with pytest.raises(ExperimentError, match="no point of the true map is reachable"):
        MP.plan_route(grid, (1.0, 1.0), 50.0, 1, cfg.robot, cfg.planner, max_tries=50)  # outside the building


def test_seen_surfaces_are_the_walls_a_laser_hits_from_the_path():
    """From the middle of a corridor the laser sees its two walls near it, never the back of a wall
    or a room with no door in view; the recall restricted to them counts only them."""
    import numpy as np

    from amrd.config.sim import SimLidarConfig
    from amrd.experiment.metrics import map_match

    grid, _ = _hospital()
    poses = np.array([[14.0, 30.0, math.pi / 2], [14.0, 31.0, math.pi / 2]])
    seen = MP.seen_surfaces(grid, poses, SimLidarConfig(), 50)
    assert seen.shape == grid.data.shape and seen.dtype == bool
    assert np.all(grid.data[seen] >= 50)
    res = grid.resolution
    row = int(30.0 / res)
    # the corridor's walls at x 12.7 and 15.3 (their faces' cells) are seen at y = 30 m
    assert seen[row, int(12.65 / res)] and seen[row, int(15.32 / res)]
    # the far side of the left wall (x 12.55) is not
    assert not seen[row, int(12.52 / res)]
    # a built map holding exactly the seen cells: recall 1 against them, far below 1 against all
    built = np.where(seen, 100, -1).astype(np.int8)
    got = map_match(grid.data, res, grid.origin, built, res, grid.origin, true_mask=seen)
    everything = map_match(grid.data, res, grid.origin, built, res, grid.origin)
    assert got.recall == pytest.approx(1.0) and got.true_cells == int(seen.sum())
    assert everything.recall < 0.2 and got.precision == pytest.approx(1.0)
    with pytest.raises(ValueError, match="true_mask"):
        map_match(grid.data, res, grid.origin, built, res, grid.origin, true_mask=seen[:10])


@pytest.mark.timeout(240)
async def test_mapping_phase_on_the_hospital_floor_holds_its_pose_along_the_corridors(tmp_path):
    """A 45 m tour planned on the hospital floor (a corridor crossing, 12 m up a 2.6 m corridor and
    back), driven on slam/pose with the shipped mapping defaults (the wheel odometry as the
    prediction, weighted as mapping_odometry_prior_weight_translation): the pose stays within
    0.3 m of the truth and the map holds the walls seen. Without the wheel odometry the match slid
    along the corridor (14 m off); with it at the offline weight it fell 0.45-1.0 m short."""
    base = load_base_config("etc/sim.yaml")
    base.sim.map_file = "etc/maps/hospital_floor.yaml"
    base.sim.start.x_m, base.sim.start.y_m, base.sim.start.theta_rad = 14.0, 18.0, 0.0
    opts = MP.MappingOptions(out=str(tmp_path), name="hospital", seed=1, time_scale=2.0, route=None, route_length_m=40.0,
                             route_seed=2, turn_in_place_rad=MP.PLANNED_TURN_IN_PLACE_RAD, max_speed_mps=MP.PLANNED_MAX_SPEED_MPS)
    res = await asyncio.wait_for(MP.run_mapping(base, opts), timeout=220.0)
    assert res["route_m"] > 40.0 and res["collisions"] == 0
    assert res["scan_matcher"]["odom_samples"] > 0 and res["scan_matcher"]["lost_scans"] == 0
    assert res["pose_error_max_m"] < 0.3, res
    assert res["seen_recall"] >= 0.85, res
    assert res["precision"] >= 0.65, res
