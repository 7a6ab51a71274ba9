"""scan_matcher over a real zenoh loopback session: virtual odometry, mapping, map/save."""

import asyncio
import math
import os

import msgpack
import numpy as np
import pytest

from amrd.clock import Clock
from amrd.maps import load_map
from amrd.messages.types import LaserScan, McuFeedback, OccupancyGridMsg, Pose
from amrd.services.scan_matcher import ScanMatcherService
from amrd.sim.raycast import RayCaster

from conftest import SIM_OBSTACLE_THRESHOLD
from test_mapserver_service import buses, running

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")


def slam_buses(slam):
    return buses({"slam": {"size_cells": 512, **slam}, "robot": {"laser": {"x_m": 0.1, "y_m": 0.0, "theta_rad": 0.0}}})


_RNG = np.random.default_rng(21)


def scan_msg(caster, base_pose, stamp, n=1000):
    """The laser is 0.1 m ahead of base_link; ranges from the laser's true pose, 1 cm noise."""
    lp = (base_pose[0] + 0.1 * math.cos(base_pose[2]), base_pose[1] + 0.1 * math.sin(base_pose[2]), base_pose[2])
    bear = np.linspace(-math.pi, math.pi, n, endpoint=False)
    r = caster.scan(lp, bear) + _RNG.normal(0.0, 0.01, n)
    ok = np.isfinite(r)
    k = int(ok.sum())
    return LaserScan(stamp=stamp, angle=bear[ok].astype(np.float32), range=r[ok].astype(np.float32),
                     quality=np.full(k, 47, np.uint8), time_offset=np.zeros(k, np.float32), scan_time=1 / 15)


async def wait_for(pred, timeout=10.0):
    async def loop():
        while not pred():
            await asyncio.sleep(0.02)
    await asyncio.wait_for(loop(), timeout)


async def test_odometry_mode_publishes_base_link_in_odom_at_scan_rate():
    caster = RayCaster(load_map(SEED_ROOM).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    async with slam_buses({"mode": "odometry"}) as (config, bus, client):
        async with running(ScanMatcherService, config, bus, Clock(), start_timeout_s=60) as svc:
            odom = client.subscribe("odom", Pose, maxsize=100)
            await asyncio.sleep(0.5)  # let the subscriptions meet
            truth = [(0.02 * k, 0.0, 0.03 * k) for k in range(20)]
            for k, p in enumerate(truth):
                client.publish("scan", scan_msg(caster, p, 100.0 + k / 15))
                await wait_for(lambda: svc.health.counters["scans"] >= k + 1)
            got = []
            while len(got) < len(truth):
                got.append(await odom.get(timeout=5))
            last = got[-1]
            assert last.frame_id == "odom" and last.child_frame_id == "base_link"
            assert last.stamp == pytest.approx(100.0 + 19 / 15)
            assert math.hypot(last.x - truth[-1][0], last.y - truth[-1][1]) < 0.03
            assert abs(last.theta - truth[-1][2]) < math.radians(1.0)
            # the odometry's accumulated covariance: what the map does not bound (here, a room:
            # every direction constrained, nothing held at the prediction)
            assert np.all(np.isfinite(last.covariance)) and np.all(np.linalg.eigvalsh(last.covariance) >= -1e-12)
            h = svc.health.counters
            assert h["scans"] == 20 and h["state"] == "tracking" and h["lost_scans"] == 0 and h["match_ms"] > 0
            # a scan in the wrong frame is refused and counted, the service goes on
            bad = scan_msg(caster, truth[-1], 200.0)
            bad.frame_id = "base_link"
            client.publish("scan", bad)
            await wait_for(lambda: svc.health.counters["scan_errors"] == 1)
            assert "frame" in svc.health.last_error
            # map/save in odometry mode: refused, saying why
            reply = await client.query("map/save", {"name": "x"}, timeout=5.0)
            assert reply["ok"] is False and "not in mapping mode (slam.mode: odometry)" in reply["error"]


async def test_mapping_mode_publishes_the_map_and_saves_it(tmp_path):
    caster = RayCaster(load_map(SEED_ROOM).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    async with slam_buses({"mode": "mapping", "map_publish_period_s": 0.3, "map_dir": str(tmp_path)}) as (config, bus, client):
        async with running(ScanMatcherService, config, bus, Clock(), start_timeout_s=60) as svc:
            maps = client.subscribe("slam/map", OccupancyGridMsg, maxsize=2)
            poses = client.subscribe("slam/pose", Pose, maxsize=100)
            await asyncio.sleep(0.5)
            reply = await client.query("map/save", {"name": "early"}, timeout=5)
            assert reply["ok"] is False and "no map" in reply["error"]
            for k in range(15):
                client.publish("scan", scan_msg(caster, (0.04 * k, 0.02 * k, 0.0), 10.0 + k / 15))
                await wait_for(lambda: svc.health.counters["scans"] >= k + 1)
            p = await poses.get(timeout=5)
            assert p.frame_id == "map"
            msg = await maps.get(timeout=5)
            assert msg.frame_id == "map" and msg.resolution == pytest.approx(0.05)
            assert (msg.data == 100).any() and (msg.data == 0).any() and (msg.data == -1).any()
            for bad in ({}, {"name": ""}, {"name": "../escape"}, {"name": 3}):
                reply = await client.query("map/save", bad, timeout=5)
                assert reply["ok"] is False and "name" in reply["error"], bad
            reply = await client.query("map/save", {"name": "lab"}, timeout=5)
            assert reply["ok"] is True, reply
            assert reply["yaml"] == str(tmp_path / "lab.yaml") and (tmp_path / "lab.pgm").exists()
            loaded = load_map(reply["yaml"]).grid
            assert loaded.shape == (reply["height"], reply["width"])
            r, c = loaded.world_to_cell(0.3, 0.0)
            assert loaded.data[r, c] == 0  # driven through: free
            assert svc.health.counters["maps_saved"] == 1 and svc.health.counters["maps_published"] >= 1


def wheel_feedback(stamp, v, w, r=0.08, d=0.39):
    """Message 12 as the uart_reader publishes it: wheel speeds (rad/s) for body (v, omega)."""
    return McuFeedback(stamp=stamp, frames={"omega_wheels": {"omega_right": (v + 0.5 * d * w) / r, "omega_left": (v - 0.5 * d * w) / r}})


async def test_wheel_odometry_is_the_prediction_of_the_live_matcher():
    """A robot at rest that starts turning in place at 3 rad/s (0.2 rad between scans, from a
    standstill: the constant-velocity model predicts no turn). The wheel speeds reach the
    matcher as its odometry (every sample integrated, every scan with an odometry pose): no
    recovery, and the pose follows."""
    caster = RayCaster(load_map(SEED_ROOM).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    async with slam_buses({"mode": "odometry", "use_wheel_odometry": True}) as (config, bus, client):
        async with running(ScanMatcherService, config, bus, Clock(), start_timeout_s=60) as svc:
            await asyncio.sleep(0.5)
            t0, w, sent, th = 50.0, 3.0, 0, 0.0
            truth = []
            for k in range(18):
                stamp = t0 + k / 15
                turning = k >= 6
                th = (stamp - (t0 + 5 / 15)) * w if turning else 0.0
                # the feedback up to the scan's stamp (50 Hz), then the scan
                while t0 - 0.2 + sent / 50 <= stamp + 1e-9:
                    ts = t0 - 0.2 + sent / 50
                    client.publish("mcu/feedback",
                                   wheel_feedback(ts, 0.0, w if ts >= t0 + 5 / 15 else 0.0))
                    sent += 1
                await wait_for(lambda: svc.odom_sub.received >= sent)
                truth.append((0.0, 0.0, th))
                client.publish("scan", scan_msg(caster, truth[-1], stamp))
                await wait_for(lambda: svc.health.counters["scans"] >= k + 1)
            h = svc.health.counters
            assert h["odom_samples"] == sent and h["odom_missing"] == 0 and h["odom_errors"] == 0
            # how the odometry is judged: a turn in place travels no baseline, nothing learned yet
            assert h["odom_baselines"] == 0 and h["odom_held_m"] == 0.0
            assert h["odom_hold_condition"] == svc.config.slam.degenerate_condition
            assert h["recoveries"] == 0 and h["lost_scans"] == 0
            assert svc.matcher.last_odom is not None and abs(svc.matcher.last_odom[2] - truth[-1][2]) < 0.02
            x, y, theta = svc.matcher.pose
            assert math.hypot(x, y) < 0.03 and abs(math.remainder(theta - truth[-1][2], math.tau)) < math.radians(1.0)
            # garbage in the feedback is counted and named by the subscription; the service goes on
            client.publish_bytes("mcu/feedback", msgpack.packb({"_s": "amrd/McuFeedback", "_v": 2, "stamp": stamp + 0.01,
                                                                "frames": {"omega_wheels": {"omega_right": float("nan"), "omega_left": 0.0}}}))
            # in before the scan (two keys: no order between them)
            await wait_for(lambda: svc.odom_sub.errors >= 1)
            assert "omega_wheels.omega_right" in svc.odom_sub.last_error and svc.odom_sub.received == sent
            # the feed stops: the next scans (0.5 s later) have no odometry and use the motion model
            client.publish("scan", scan_msg(caster, truth[-1], stamp + 0.5))
            await wait_for(lambda: svc.health.counters["scans"] == 19)
            assert h["odom_errors"] == 0
            assert h["odom_missing"] == 1 and svc.matcher.last_odom is None
