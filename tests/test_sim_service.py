"""The sim_world service in a real daemon over a real zenoh session (loopback, scouting off):
it runs the physics on the Clock and publishes the ground truth on sim/truth."""

import asyncio
import itertools

import pytest

from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.daemon import Daemon
from amrd.messages.types import SimTruth
from amrd.simulation import sim_daemon

from conftest import LoopLag, wait_until


def sim_only_config(endpoint: str, **sim):
    return config_from_dict({
        "services": ["sim_world"],
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "mcu": {"i2c": {"backend": "sim"}},
        "sim": {"publish_truth_hz": 20.0, "start": {"x_m": 0.5, "y_m": 0.2, "theta_rad": 0.3}, **sim},
    })


async def test_sim_world_publishes_truth_and_health(endpoint):
    config = sim_only_config(endpoint, time_scale=2.0)  # sim time runs at twice the wall rate
    async with sim_daemon(config) as run, LoopLag() as lag:
        world, clock, daemon = run.world, run.clock, run.daemon
        sub = daemon.bus.subscribe("sim/truth", SimTruth, maxsize=64)
        first = await asyncio.wait_for(sub.get(), 5.0)
        assert (first.x, first.y, first.theta) == pytest.approx((0.5, 0.2, 0.3))
        assert first.v == 0.0 and not first.collision
        # the truth follows a teleport (kidnapped-robot tests)
        world.teleport((3.0, 3.0, -1.0))
        for _ in range(20):
            msg = await asyncio.wait_for(sub.get(), 5.0)
            if msg.x == pytest.approx(3.0):
                break
        assert (msg.x, msg.y, msg.theta) == pytest.approx((3.0, 3.0, -1.0))
        # ~20 Hz in sim time; the physics keeps pace with the clock, but for what the machine's
        # load made this loop late (in sim seconds at this time scale)
        stamps = [(await asyncio.wait_for(sub.get(), 5.0)).stamp for _ in range(10)]
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        late = clock.scale * max(lag.lateness_s, default=0.0)
        assert 0.03 < sum(gaps) / len(gaps) < 0.08 + late, (gaps, late)
        assert abs(world.time - clock.now()) < 0.2 + late, (world.time, clock.now(), late)
        counters = daemon.service("sim_world").health.counters
        await wait_until(lambda: "real_time_factor" in counters, 30, "the gauges (set once per wall second)")
        assert counters["collisions"] == 0 and counters["min_clearance_m"] > 0
        assert counters["time_scale"] == 2.0
        assert 1.5 < counters["real_time_factor"] < 2.5
        assert 0 <= counters["gauge_window_start_s"] < clock.now()
        # ticks per sim second (a count per wall second would read up to twice the rate here);
        # how many the loop runs is the machine's
        assert 0 < counters["physics_rate_hz"] <= 1.05 * config.sim.physics.rate_hz, counters
        sub.close()


async def test_sim_world_without_a_world_fails_with_a_clear_error(endpoint):
    config = sim_only_config(endpoint)
    daemon = Daemon(config, clock=Clock(), extras={})
    try:
        await daemon.start()
        for _ in range(50):
            h = daemon.health().get("sim_world", {})
            if "extras['world']" in str(h.get("last_error", "")):
                break
            await asyncio.sleep(0.05)
        assert "run it under `amrd sim`" in str(h.get("last_error", ""))
    finally:
        await daemon.stop()
