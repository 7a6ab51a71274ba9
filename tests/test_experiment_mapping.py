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
