"""The seed's final test (§6.2, Table 6.3) replayed without the daemon: the planner's path in the
seed room, the seed tracker, the controller and its duty cycles, and the simulator's physics (motor
lag, seeded wheel noise, footprint collisions), on the true pose. A few seconds instead of minutes;
it isolates what the tracker and the controller do with T from localization.

It guards the trend of the seed's Table 6.3: the measured-ideal RMSE rises with T and the travel
time falls. Raising each wheel to dc_min on its own (instead of both together) broke the first:
the robot ran parallel to the path, offset by a T-dependent amount, and T = 0.35 and 0.45 came out
equal (0.131 m both, here).
"""

from __future__ import annotations

import math
import os
from itertools import pairwise

import numpy as np
import pytest

from amrd.config import config_from_dict
from amrd.control import LawInput, PathTracker, duty_cycles, make_law, wheel_speeds
from amrd.control.laws import nearest_obstacle_distance, occupied_cells
from amrd.experiment import metrics as M
from amrd.maps import load_map
from amrd.planning import GridPlanner
from amrd.sim.physics import PhysicsParams, RobotPhysics

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_MI_RMSE = {0.15: 0.079, 0.25: 0.119, 0.35: 0.135, 0.45: 0.167}
SEED_TRAVEL_S = {0.15: 37.6, 0.25: 26.6, 0.35: 19.4, 0.45: 16.9}
GOAL = (3.8, 2.8)


def replay(cfg, grid, points, T, seed=1, max_s=120.0):
    """Drive the path at T with ``cfg.controller.law``; (reached, collisions, M-I RMSE, travel
    time). The obstacle layer the RPP law reads is the room's walls (what the scans would mark)."""
    robot, dc, c = cfg.robot, cfg.robot.duty_cycle, cfg.controller
    phys = RobotPhysics(grid, PhysicsParams.from_config(cfg), (0.0, 0.0, 0.0), seed=seed, obstacle_threshold=SIM_OBSTACLE_THRESHOLD)
    tracker = PathTracker(cfg.tracker.replaced(threshold_m=T, goal_tolerance_m=T))  # the seed stopped within T of the final point
    tracker.set_path(points)
    law = make_law(c, cfg.tracker.replaced(threshold_m=T))
    law.reset(points)
    walls = occupied_cells(grid.data, grid.resolution, grid.origin, 65)
    dt = 1.0 / c.rate_hz
    truth, moving = [phys.state.pose[:2]], []
    for k in range(int(max_s / dt)):
        x, y, th = phys.state.pose
        out = tracker.update(x, y)
        if out.reached:
            break
        cmd = law.command(LawInput((x, y, th), out.target, out.distance_left_m, nearest_obstacle_distance(walls, x, y)))
        wr, wl = wheel_speeds(cmd.v_mps, cmd.omega_radps, robot.wheel_radius_m, robot.axle_length_m)
        dcr, dcl = duty_cycles(wr, wl, robot.wheel_radius_m, dc.m, dc.q, dc.dc_min_pct, dc.dc_max_pct,
                               speed_limit_mps=c.max_linear_speed_mps)
        if dcr or dcl:
            moving.append(k * dt)
        phys.step(dcr, dcl, dt)
        truth.append(phys.state.pose[:2])
    rmse = M.path_rmse(np.array(truth), points, 0.05)
    return tracker.reached, phys.collision_events, rmse, moving[-1] - moving[0]


@pytest.fixture(scope="module")
def final_test():
    cfg = config_from_dict({"sim": {}, "mcu": {"i2c": {"backend": "sim"}}})
    grid = load_map(os.path.join(REPO, "etc", "maps", "seed_room.yaml")).grid
    points = GridPlanner.from_config(grid, cfg.planner, cfg.robot).plan((0.0, 0.0), GOAL).points
    return {T: replay(cfg, grid, points, T) for T in SEED_MI_RMSE}


def test_every_threshold_reaches_the_goal_without_collision(final_test):
    for T, (reached, collisions, _rmse, _time) in final_test.items():
        assert reached, f"T = {T}: not reached"
        assert collisions == 0, f"T = {T}: {collisions} collision(s)"


def test_measured_ideal_rmse_rises_with_T_and_stays_below_the_seed(final_test):
    rmse = [final_test[T][2] for T in sorted(final_test)]
    # a step of at least 5 mm between neighbours: not a tie decided by noise
    assert all(b - a >= 0.005 for a, b in pairwise(rmse)), rmse
    for T, r in zip(sorted(final_test), rmse):
        assert r < SEED_MI_RMSE[T], (T, r)


def test_travel_time_falls_with_T(final_test):
    times = [final_test[T][3] for T in sorted(final_test)]
    assert all(b < a for a, b in pairwise(times)), times
    assert math.isfinite(times[0]) and times[0] < 120.0


@pytest.fixture(scope="module")
def final_test_rpp():
    cfg = config_from_dict({"sim": {}, "mcu": {"i2c": {"backend": "sim"}}, "controller": {"law": "rpp"}})
    grid = load_map(os.path.join(REPO, "etc", "maps", "seed_room.yaml")).grid
    points = GridPlanner.from_config(grid, cfg.planner, cfg.robot).plan((0.0, 0.0), GOAL).points
    return {T: replay(cfg, grid, points, T) for T in SEED_MI_RMSE}


def test_regulated_pure_pursuit_beats_the_seed_on_rmse_and_travel_time_at_every_T(final_test_rpp):
    """Issue 12's target for the second law, on the true pose (the daemon's run: amrd experiment --controller rpp)."""
    for T, (reached, collisions, rmse, travel_s) in final_test_rpp.items():
        assert reached and collisions == 0, (T, reached, collisions)
        assert rmse < SEED_MI_RMSE[T], (T, rmse)
        assert travel_s < SEED_TRAVEL_S[T], (T, travel_s)
