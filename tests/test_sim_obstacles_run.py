"""One shipped scenario through the whole simulated robot, in the suite (the others, over five
seeds each, are ``python -m bench scenarios``): a person walking back and forth across the path
right of the seed room's central obstacle. The robot must see the person (LiDAR -> collision
monitor and obstacle layer), slow or stop while they cross, and arrive without driving into them
(a person walking into the stopped robot is counted, but not against the robot). The result JSON
is checked field by field.

The other scenarios (the box and its replan round the other side among them) run in the bench
only: one whole-robot drive of about a minute is what the suite can afford."""

from __future__ import annotations

import asyncio
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_scenarios import SCENARIOS, run_scenario  # noqa: E402

pytestmark = pytest.mark.timeout(400)


def test_a_person_crossing_the_path_is_waited_for_and_the_robot_arrives():
    track = {}

    def inspect(sim, goal, res):
        h = sim.world.history.array()
        track["samples"] = len(h)

    docs = asyncio.run(run_scenario(SCENARIOS / "seed_person_crossing.yaml", seed=1, time_scale=1.0, timeout_s=150.0,
                                    inspect=inspect))
    assert len(docs) == 1
    d = docs[0]
    print("\n", d)
    assert set(d) >= {"outcome", "reason", "reached", "drive_time_s", "path_length_m", "collisions", "contacts_total",
                      "min_clearance_static_m", "min_clearance_obstacles_m", "replans", "stops"}
    assert d["outcome"] == "succeeded" and d["reached"], d
    assert d["collisions"] == 0, d
    assert track["samples"] > 0
    # the person crossed where the robot drives: the robot came near them and was stopped or
    # slowed for them rather than passing at a distance
    assert d["min_clearance_obstacles_m"] is not None and d["min_clearance_obstacles_m"] < 1.0, d
