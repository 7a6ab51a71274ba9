"""The costmap service in the simulated world: real emulated LiDAR -> pty -> RPLIDAR driver ->
``scan`` on a real zenoh session -> costmap -> ``costmap/obstacles``. A box not on the map
stands 1.5 m ahead of the robot for 3 s: the layer marks it, then clears it once it is gone.
The pose the layer needs (amcl's ``pose``) is the truth at each scan's stamp, published by the
test from a client session, so that only the layer is under test."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import load_config
from amrd.messages.types import LaserScan, OccupancyGridMsg, Pose
from amrd.sim.world import resolve_data_path
from amrd.simulation import sim_daemon

from conftest import free_tcp_port

BOX = {"type": "box", "x": 1.6, "y": 0.0, "length": 0.2, "width": 0.6, "vanish_s": 4.0}


def box_cells(msg: OccupancyGridMsg) -> int:
    """Occupied cells of the layer inside the box's extent (+ one cell)."""
    ys, xs = np.nonzero(msg.data >= 100)
    x = msg.origin_x + (xs + 0.5) * msg.resolution
    y = msg.origin_y + (ys + 0.5) * msg.resolution
    return int(np.sum((np.abs(x - 1.6) <= 0.15) & (np.abs(y) <= 0.35)))


async def test_the_layer_marks_a_box_the_lidar_sees_and_clears_it_when_it_is_gone():
    port = free_tcp_port()
    cfg = load_config(resolve_data_path("etc/sim.yaml"))
    cfg.services = ["sim_world", "lidar", "costmap"]
    cfg.bus.listen = [f"tcp/127.0.0.1:{port}"]
    cfg.logging.level = "warning"
    cfg.costmap.publish_rate_hz = 10.0
    cfg.sim.obstacles = [BOX]  # validated on assignment, like a config file
    async with sim_daemon(cfg, clock=Clock()) as run:
        world, daemon = run.world, run.daemon
        client = None
        try:
            client = Bus.client(f"tcp/127.0.0.1:{port}")
            scans = client.subscribe("scan", LaserScan, maxsize=8)
            layers = client.subscribe("costmap/obstacles", OccupancyGridMsg, maxsize=64)

            async def localization():  # the truth at each scan's stamp, as amcl would publish it
                async for scan in scans:
                    x, y, th = world.pose_at(scan.stamp)
                    client.publish("pose", Pose(stamp=scan.stamp, frame_id="map", x=x, y=y, theta=th))

            loc = asyncio.ensure_future(localization())
            await layers.get(timeout=20.0)  # the chain runs (the LiDAR spun up, the layer is published)
            world.start_scenario()  # from now on: the box for 4 s, then gone
            t0 = world.obstacles.t0
            seen_box = gone = None
            try:
                async with asyncio.timeout(30.0):
                    async for msg in layers:
                        rel = msg.stamp - t0
                        if rel < 3.5 and box_cells(msg) >= 5:
                            seen_box = msg
                        if rel > 5.0:
                            gone = msg
                            break
            finally:
                loc.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await loc
            assert seen_box is not None, "the box was never marked"
            assert gone is not None and box_cells(gone) == 0, "the box stayed in the layer after it vanished"
            assert gone.frame_id == "map" and gone.name == "obstacles" and gone.resolution == cfg.costmap.resolution_m
            # what was behind the box is seen now: free up to the raytrace range (the wall at x = 4.5
            # is 4.4 m from the laser, beyond obstacle_max_range_m: it only clears)
            row = int((0.0 - gone.origin_y) / gone.resolution)
            cols = ((np.arange(1.8, 3.9, 0.05) - gone.origin_x) / gone.resolution).astype(int)
            assert np.all(gone.data[row, cols] == 0)
            h = daemon.health()["costmap"]["counters"]
            assert h["updates"] >= 30 and h["scans_without_pose"] <= 2
            assert 0 < h["update_ms"] < 50
        finally:
            if client is not None:
                client.close()


async def test_the_service_is_degraded_while_no_scan_or_no_pose_arrives():
    """Real sessions, no world: without input the costmap says what is missing; a scan with its
    pose recovers it (an update); scans that stop while the pose goes on degrade it again."""
    from amrd.services.costmap import CostmapService

    from conftest import wait_until
    from test_mapserver_service import buses, running

    clock = Clock()
    bearings = np.linspace(-np.pi, np.pi, 360, endpoint=False).astype(np.float32)

    def scan(stamp: float) -> LaserScan:
        return LaserScan(stamp=stamp, angle=bearings, range=np.full(bearings.size, 3.0, np.float32),
                         quality=np.full(bearings.size, 47, np.uint8), time_offset=np.zeros(bearings.size, np.float32))

    async with buses() as (config, bus, client), running(CostmapService, config, bus, clock) as svc:
        h = svc.health

        def counters() -> str:
            return f"degraded {h.degraded_reason!r}, counters {h.counters}"

        async def until(pred, what: str) -> None:  # a wall bound far from the normal 2-3 s
            try:
                await wait_until(pred, 30.0, what)
            except AssertionError as exc:
                raise AssertionError(f"{exc}: {counters()}") from None

        # nothing arrives: each receive loop degrades after its silence (2 s of the event loop)
        await until(lambda: h.degraded_reason in ("no scans received", "no pose received"), "a degraded health without input")
        assert h.counters["updates"] == 0, counters()

        async def feed(with_scans: bool) -> None:  # the pose at 20 Hz, a scan at every other pose
            k = 0
            while True:
                t = clock.now()
                client.publish("pose", Pose(stamp=t, frame_id="map", x=0.0, y=0.0, theta=0.0))
                if with_scans and k % 2:
                    client.publish("scan", scan(t - 0.02))  # between two poses: interpolated
                k += 1
                await asyncio.sleep(0.05)

        task = asyncio.ensure_future(feed(with_scans=True))
        try:
            await until(lambda: h.counters["updates"] >= 3 and h.degraded_reason == "", "recovery by updates")
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        updates = h.counters["updates"]
        task = asyncio.ensure_future(feed(with_scans=False))
        try:
            await until(lambda: h.degraded_reason == "no scans received", "degraded on scans stopping")
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        assert h.counters["updates"] == updates and h.counters["bad_frames"] == 0, counters()
