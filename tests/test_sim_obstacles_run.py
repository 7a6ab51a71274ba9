"""One shipped scenario through the whole simulated robot, in the suite (the others, over five
seeds each, are ``python -m bench scenarios``): a cart across the planned side of the seed room's
central obstacle. The robot must see it (LiDAR -> obstacle layer), replan round the other side
and arrive, without touching it. The result JSON is checked field by field."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_scenarios import SCENARIOS, run_scenario  # noqa: E402

pytestmark = pytest.mark.timeout(400)


def test_a_box_on_the_planned_side_is_driven_round():
    track = {}

    def inspect(sim, goal, res):
        h = sim.world.history.array()
        beside = (h[:, 1] > 1.5) & (h[:, 1] < 2.7)  # x beside the central obstacle (x 1.5..2.7, y 0.9..2.2)
        track["below"] = bool(beside.any() and (h[beside, 2] < 0.9).all())

    docs = asyncio.run(run_scenario(SCENARIOS / "seed_box_blocks_top.yaml", seed=1, time_scale=1.0, timeout_s=150.0,
                                    inspect=inspect))
    assert len(docs) == 1
    d = docs[0]
    print("\n", d)
    assert set(d) >= {"outcome", "reason", "reached", "drive_time_s", "path_length_m", "collisions", "contacts_total",
                      "min_clearance_static_m", "min_clearance_obstacles_m", "replans", "stops"}
    assert d["outcome"] == "succeeded" and d["reached"], d
    assert d["collisions"] == 0 and d["contacts_total"] == 0, d
    # the static plan runs above the obstacle, through the box: the robot went round below it
    # (a replan, or a first plan that already had the box in the obstacle layer)
    assert track["below"], d
    assert d["min_clearance_obstacles_m"] is not None and d["min_clearance_obstacles_m"] > 0.05, d
