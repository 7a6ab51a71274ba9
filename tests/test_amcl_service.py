"""The amcl service: request parsing, odometry association, and the whole service over a real zenoh
loopback session (map in, odom + scans in, amcl/pose, tf/map_odom, pose, particles and the two
queryables out)."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest
import structlog

from amrd.amcl import TOO_OLD, WAIT, OdomBuffer
from amrd.bus import Bus
from amrd.config import config_from_dict
from amrd.geometry import compose
from amrd.maps import load_map
from amrd.maps.convert import msg_to_grid
from amrd.messages import DecodeError, InitialPoseRequest, Refusal
from amrd.messages.types import (
    LaserScan,
    OccupancyGridMsg,
    ParticleCloud,
    Pose,
    Transform,
)
from amrd.service import HealthCounters, ServiceContext
from amrd.services.amcl import AmclService
from amrd.sim.raycast import RayCaster
from amrd.sim.synthetic import DriftingOdometry, NoisyLidar, drive_route

from conftest import SIM_OBSTACLE_THRESHOLD, free_tcp_port, wait_until

MAPS = Path(__file__).resolve().parents[1] / "etc" / "maps"
DEFAULT_COV = np.diag([0.0625, 0.0625, 0.04])


# --- pure parts -----------------------------------------------------------------------------------
def test_initial_pose_request_accepts_good_requests():
    req = InitialPoseRequest.from_wire({"x": 1, "y": 2.5, "theta": -0.3})
    assert (req.x, req.y, req.theta, req.cov) == (1.0, 2.5, -0.3, None)
    req = InitialPoseRequest.from_wire({"x": 1, "y": 2, "theta": 0, "cov": [0.1, 0, 0, 0, 0.1, 0, 0, 0, 0.05]})
    assert req.cov is not None and req.cov[8] == 0.05


@pytest.mark.parametrize("req,msg", [
    ({"x": 1, "y": 2}, "missing field 'theta'"),
    ({"x": "1", "y": 2, "theta": 0}, "x: expected a number, got str"),
    ({"x": True, "y": 2, "theta": 0}, "x: expected a number, got bool"),
    ({"x": 1, "y": float("nan"), "theta": 0}, "y: must be finite"),
    ({"x": 1, "y": 2, "theta": 0, "z": 0}, "unknown key"),
    ({"x": 1, "y": 2, "theta": 0, "cov": [1, 2]}, "cov must be 9 numbers"),
    ({"x": 1, "y": 2, "theta": 0, "cov": "big"}, "cov: expected a list of numbers"),
    ({"x": 1, "y": 2, "theta": 0, "cov": [[1, 2], [3]]}, "cov.0: expected a number"),
])
def test_initial_pose_request_names_what_is_wrong(req, msg):
    with pytest.raises(DecodeError, match=msg):
        InitialPoseRequest.from_wire(req)


def test_odom_buffer_interpolates_and_says_when_to_wait():
    buf = OdomBuffer(maxlen=4)
    assert buf.lookup(1.0) == WAIT
    buf.add(1.0, (0.0, 0.0, 3.0))
    buf.add(2.0, (1.0, 2.0, -3.0))  # crosses +-pi: interpolate the short way
    x, y, th = buf.lookup(1.5)
    assert (x, y) == pytest.approx((0.5, 1.0)) and abs(abs(th) - math.pi) < 1e-9
    assert buf.lookup(2.0) == (1.0, 2.0, -3.0)
    assert buf.lookup(2.0005) == (1.0, 2.0, -3.0)  # within the stamp tolerance
    assert buf.lookup(2.1) == WAIT
    assert not buf.add(1.5, (9.0, 9.0, 0.0))  # out of order: ignored
    for t in (3.0, 4.0, 5.0):
        buf.add(t, (t, 0.0, 0.0))
    assert len(buf) == 4 and buf.lookup(1.2) == TOO_OLD
    with pytest.raises(ValueError, match="finite"):
        buf.add(6.0, (float("inf"), 0.0, 0.0))
    with pytest.raises(ValueError, match="maxlen"):
        OdomBuffer(maxlen=1)


def test_odom_buffer_relative_poses_for_deskewing():
    buf = OdomBuffer()
    assert buf.relative_poses(0.0, np.array([0.0])) is None
    for k in range(5):  # 1 m/s forward along y (heading pi/2), turning at 0.5 rad/s
        t = 0.1 * k
        buf.add(t, (0.0, t, math.pi / 2 + 0.5 * t))
    rel = buf.relative_poses(0.2, np.array([0.2, 0.25, 0.4, 0.45, 0.9]))
    assert rel[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    # x, y interpolate linearly (the odometry samples are 10 cm apart along the map y axis)
    for i, t in enumerate([0.25, 0.4, 0.45]):
        dy_map = t - 0.2
        a = math.pi / 2 + 0.1  # heading at the reference stamp
        want = (math.cos(a) * 0 + math.sin(a) * dy_map, -math.sin(a) * 0 + math.cos(a) * dy_map, 0.5 * (t - 0.2))
        assert rel[i + 1] == pytest.approx(want, abs=1e-9)  # 0.45 is extrapolated at the last velocity
    assert rel[4, 2] == pytest.approx(0.5 * (0.4 + 0.25 - 0.2), abs=1e-9)  # capped at 0.25 s beyond the newest
    assert buf.relative_poses(5.0, np.array([5.0])) is None  # reference not covered yet


def test_msg_to_grid_refuses_a_broken_map():
    msg = OccupancyGridMsg(stamp=0.0, resolution=0.0, origin_x=0.0, origin_y=0.0, data=np.zeros((3, 3), np.int8))
    with pytest.raises(ValueError, match="resolution"):
        msg_to_grid(msg)


# --- the service over zenoh ----------------------------------------------------------------------
def _map_msg(grid, name="seed_room") -> OccupancyGridMsg:
    return OccupancyGridMsg(stamp=0.0, frame_id="map", resolution=grid.resolution, origin_x=grid.origin[0],
                            origin_y=grid.origin[1], origin_yaw=grid.origin[2], data=grid.data, name=name)


async def _filter_caught_up(svc, amcl_pose, scans_sent: int, timeout_s: float = 30.0) -> None:
    """Until AMCL has taken every scan sent (received, none pending, no update running) and its
    every pose has reached ``amcl_pose``: what a fixed pause hoped for, on a machine of any speed."""
    def counters() -> dict:
        return svc.health.counters

    await wait_until(lambda: counters().get("scans", 0) >= scans_sent and svc.pending_scan is None
                     and not svc._filter_lock.locked() and amcl_pose.received >= counters().get("updates", 0),
                     timeout_s, lambda: f"AMCL to take {scans_sent} scans: pending {svc.pending_scan is not None}, "
                                        f"poses received {amcl_pose.received}, counters {counters()}")


async def _drain(sub) -> list:
    """Every message received so far on a subscription."""
    out = []
    while sub.pending():
        out.append(await sub.get(timeout=1.0))
    return out


async def test_amcl_service_over_zenoh_loopback():
    from amrd.clock import Clock

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = config_from_dict({
        "bus": {"listen": [endpoint], "multicast_scouting": False},
        "amcl": {"seed": 5, "particles_publish_every": 2, "particles_publish_max": 200},
    })
    room = load_map(MAPS / "seed_room.yaml").grid
    daemon_bus = Bus(config)
    scope = daemon_bus.scoped("amcl")  # what the daemon hands a service; it undeclares after stop()
    client = None
    task = None
    svc = None
    try:
        client = Bus.client(endpoint)
        ctx = ServiceContext(name="amcl", config=config, bus=scope, clock=Clock(),
                             log=structlog.get_logger("amcl"), health=HealthCounters())
        svc = AmclService(ctx)
        await asyncio.wait_for(svc.start(), 60)
        task = asyncio.create_task(svc.run())
        amcl_pose = client.subscribe("amcl/pose", Pose, maxsize=1000)
        tf = client.subscribe("tf/map_odom", Transform, maxsize=1000)
        pose = client.subscribe("pose", Pose, maxsize=1000)
        particles = client.subscribe("amcl/particles", ParticleCloud, maxsize=100)
        await asyncio.sleep(0.3)  # let the subscriptions reach the daemon's session

        # before any map: a well-formed initial pose is refused with a reason
        reply = await client.query("amcl/initial_pose", {"x": 0.0, "y": 0.0, "theta": 0.0}, timeout=5)
        assert reply["ok"] is False and Refusal.from_wire(reply) == Refusal(error="no map yet", reason="amcl_error")
        # odometry before any estimate: no pose in map (the identity correction would put the
        # robot at the odometry origin, with a zero covariance a planner would trust)
        await wait_until(lambda: (client.publish("odom", Pose(stamp=999.0, frame_id="odom", x=0.0, y=0.0, theta=0.0)),
                              svc.health.counters.get("odom_before_estimate", 0) >= 1)[1], 20, "odom_before_estimate", 0.2)
        await asyncio.sleep(0.2)
        assert not pose.pending()

        async def publish_map(msg, key, n):
            await wait_until(lambda: (client.publish("map", msg), svc.health.counters.get(key, 0) >= n)[1], 20, key, 0.2)

        await publish_map(_map_msg(room), "maps", 1)
        assert svc.health.counters["field_build_ms"] > 0

        # malformed requests get ok: false naming the problem, never an exception
        for req, frag in [({"x": "a", "y": 0, "theta": 0}, "InitialPoseRequest.x"), ({"x": 0}, "missing"),
                          ({"x": 0, "y": 0, "theta": 0, "cov": [1]}, "cov")]:
            reply = await client.query("amcl/initial_pose", req, timeout=5)
            assert reply["ok"] is False and frag in reply["error"]
        reply = await client.query("amcl/global_localization", {"now": True}, timeout=5)
        assert reply["ok"] is False and "an empty request" in reply["error"] and reply["reason"] == "bad_request"

        rng = np.random.default_rng(9)
        odo = DriftingOdometry(rng)
        lidar = NoisyLidar(RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD), rng, beams=720, mount=(0.10, 0.0, 0.0))
        truth = drive_route([(1.0, 0.3), (3.3, 0.4), (3.8, 1.4), (3.8, 2.8)], (0.0, 0.0, 0.0))
        odom_at: dict[float, tuple] = {}
        truth_at: dict[float, np.ndarray] = {}

        async def drive(k0: int, k1: int):
            for k in range(k0, k1):
                stamp = 1000.0 + 0.1 * k
                if k > 0:
                    odo.step(tuple(truth[k - 1]), tuple(truth[k]))
                r, b = lidar.scan(tuple(truth[k]))
                # the scan first, its odometry just after (the scan matcher's order)
                client.publish("scan", LaserScan(stamp=stamp, angle=b, range=r, quality=np.full(r.size, 47, np.uint8),
                                                 time_offset=np.linspace(0.0, 0.02, r.size, dtype=np.float32)))
                await asyncio.sleep(0.005)
                client.publish("odom", Pose(stamp=stamp, frame_id="odom", x=odo.pose[0], y=odo.pose[1], theta=odo.pose[2]))
                odom_at[round(stamp, 3)] = odo.pose
                truth_at[round(stamp, 3)] = truth[k]
                await wait_until(lambda s=stamp: svc.odom.newest is not None and svc.odom.newest[0] >= s - 1e-9, 10, "odom")
                await asyncio.sleep(0.01)

        await drive(0, 60)
        await wait_until(lambda: svc.health.counters.get("updates", 0) >= 50, 20, "filter updates")
        poses = await _drain(amcl_pose)
        tfs = await _drain(tf)
        conts = await _drain(pose)
        clouds = await _drain(particles)
        assert len(poses) >= 50 and len(tfs) == len(poses)
        last = poses[-1]
        t = truth_at[round(last.stamp, 3)]
        assert last.frame_id == "map" and math.hypot(last.x - t[0], last.y - t[1]) < 0.05
        assert last.covariance.shape == (3, 3) and np.all(np.linalg.eigvalsh(last.covariance) >= -1e-12)
        # compose(T_map_odom, T_odom_base) is the AMCL pose, for every update
        for p, tr in zip(poses, tfs):
            assert (tr.parent, tr.child) == ("map", "odom") and tr.stamp == p.stamp
            c = compose(tr.xyt, odom_at[round(p.stamp, 3)])
            assert c == pytest.approx(p.xyt, abs=1e-9)
        # the continuous pose at odometry rate: latest correction applied to each odom message
        assert len(conts) >= 55 and all(m.frame_id == "map" for m in conts)
        ct = truth_at[round(conts[-1].stamp, 3)]
        assert math.hypot(conts[-1].x - ct[0], conts[-1].y - ct[1]) < 0.06
        assert clouds and all(c.poses.shape[0] <= 200 and c.weights.shape == (c.poses.shape[0],) for c in clouds)
        h = svc.health.counters
        assert h["localized"] is True and 500 <= h["particles"] <= 5000 and h["n_eff"] > 0
        assert {"w_slow", "w_fast", "update_ms", "beams"} <= set(h)
        assert h["scans_deskewed"] >= 50  # point times + odometry: the motion during a sweep is undone

        # kidnap the filter with a wrong initial pose, then ask for global localization
        reply = await client.query("amcl/initial_pose", {"x": 0.5, "y": 3.0, "theta": 2.0,
                                                         "cov": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]}, timeout=5)
        assert reply["ok"] is True and reply["_s"] == "amrd/Done"
        await drive(60, 64)
        await _filter_caught_up(svc, amcl_pose, 64)
        wrong = (await _drain(amcl_pose))[-1]
        assert math.hypot(wrong.x - 0.5, wrong.y - 3.0) < 0.5  # it believed the operator
        reply = await client.query("amcl/global_localization", {}, timeout=10)
        assert reply["ok"] is True, reply
        await drive(64, 100)
        await _filter_caught_up(svc, amcl_pose, 100)
        back = (await _drain(amcl_pose))[-1]
        bt = truth_at[round(back.stamp, 3)]
        assert math.hypot(back.x - bt[0], back.y - bt[1]) < 0.2

        # the same map again changes nothing; a changed map rebuilds the field
        await publish_map(_map_msg(room), "maps_unchanged", 1)
        changed = room.data.copy()
        changed[10:14, 10:14] = 100
        await publish_map(_map_msg(type(room)(changed, room.resolution, room.origin), "changed"), "maps", 2)
        assert svc.health.counters["map"] == "changed"
        # garbage on a subscribed topic is counted by the bus and skipped
        client.publish_bytes("scan", b"\x00garbage")
        await drive(100, 110)
        assert not task.done()
    finally:
        if task is not None:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
        if svc is not None:
            await svc.stop()
        scope.close()
        if client is not None:
            client.close()
        daemon_bus.close()


async def test_the_same_map_arriving_twice_at_once_is_built_once():
    """The map comes by subscription and by the map query at about the same moment: one field
    build, the second arrival counted as unchanged (two overlapping builds took 2.3 + 3.6 s on
    the hospital floor under load, against 0.83 s for one)."""
    from amrd.clock import Clock

    config = config_from_dict({"bus": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"], "multicast_scouting": False},
                               "amcl": {"seed": 5}})
    room = load_map(MAPS / "seed_room.yaml").grid
    daemon_bus = Bus(config)
    scope = daemon_bus.scoped("amcl")
    try:
        ctx = ServiceContext(name="amcl", config=config, bus=scope, clock=Clock(),
                             log=structlog.get_logger("amcl"), health=HealthCounters())
        svc = AmclService(ctx)
        await asyncio.wait_for(svc.start(), 60)
        builds = []
        build = svc.amcl.build_field
        svc.amcl.build_field = lambda grid: (builds.append(grid), build(grid))[1]  # type: ignore[method-assign]
        async with asyncio.timeout(60):
            await asyncio.gather(svc._use_map(_map_msg(room)), svc._use_map(_map_msg(room)))
        assert len(builds) == 1
        assert svc.health.counters["maps"] == 1 and svc.health.counters["maps_unchanged"] == 1
        await svc.stop()
    finally:
        scope.close()
        daemon_bus.close()
