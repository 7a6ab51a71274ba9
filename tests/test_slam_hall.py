"""An open hall: far walls only (nearest return 6 m), 1-degree beams, no odometry. Far walls
seen with 1-degree beams are dots 0.1-0.4 m apart in the first scans' map; the matcher must not
call itself lost there (a lost scan is not inserted, so the map would stay dots) and must not
run its recovery search."""

import math

import numpy as np

from amrd.config.slam import SlamConfig
from amrd.maps.grid import OccupancyGrid
from amrd.sim.raycast import RayCaster
from amrd.slam import LOST, ScanMatcher

from conftest import SIM_OBSTACLE_THRESHOLD

RES = 0.05
HALL_SIDE_M = 30.0


def hall_world(side_m):
    """A square hall, 0.15 m walls, 0.5 m pillars every 8 m along two walls."""
    n = int(side_m / RES)
    data = np.zeros((n, n), np.int8)
    data[:3, :] = data[-3:, :] = data[:, :3] = data[:, -3:] = 100
    for c in np.arange(4.0, side_m - 3.0, 8.0):
        k = int(c / RES)
        data[3:13, k:k + 10] = 100
        data[-13:-3, k:k + 10] = 100
    return OccupancyGrid(data, RES, (0.0, 0.0, 0.0))


def route(corners, step_m=0.08, turn_scans=15):
    """Straight legs between the corners at step_m per scan, turns in place at the corners."""
    path = []
    for (ax, ay), (bx, by) in zip(corners, corners[1:]):
        length, th = math.hypot(bx - ax, by - ay), math.atan2(by - ay, bx - ax)
        if path:
            th0 = path[-1][2]
            path += [(ax, ay, th0 + math.remainder(th - th0, math.tau) * k / turn_scans) for k in range(1, turn_scans + 1)]
        path += [(ax + (bx - ax) * k * step_m / length, ay + (by - ay) * k * step_m / length, th)
                 for k in range(int(length / step_m))]
    return path


def test_an_open_hall_is_mapped_without_losing_track():
    side = HALL_SIDE_M
    caster = RayCaster(hall_world(side), occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    lo, hi = 6.6, side - 6.6  # nearest return 6 m (pillars included)
    path = route([(lo, lo), (hi, lo), (hi, 0.5 * side)])  # along one wall, turn, towards the hall's middle
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    rng = np.random.default_rng(3)
    m = ScanMatcher(SlamConfig().replaced(size_cells=1024), initial_pose=path[0])
    nearest, worst, searched = np.inf, 0.0, 0
    for i, p in enumerate(path):
        r = caster.scan(p, bear, 25.0)
        nearest = min(nearest, float(np.nanmin(r)))
        r = r + rng.normal(0.0, 0.01, r.size)
        ok = np.isfinite(r)
        res = m.process(0.1 * i, r[ok], bear[ok])
        assert res.status != LOST, i
        searched += res.recovery_tried
        worst = max(worst, math.hypot(res.pose[0] - p[0], res.pose[1] - p[1]))
    assert nearest > 5.9  # the hall the issue describes: nothing nearer than 6 m
    assert searched == 0 and m.lost_scans == 0  # the cost stays that of a plain match
    assert worst < 0.15  # 25 m without odometry or loop closure
    assert abs(math.remainder(res.pose[2] - p[2], math.tau)) < math.radians(1.0)
