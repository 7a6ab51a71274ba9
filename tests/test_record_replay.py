"""Record a simulated drive with ``amrd record`` (a separate process on real zenoh), read it back
with ``mcap`` and ``rosbags``, then replay its scans with ``amrd replay`` into a second daemon that
runs only the scan matcher on a ``RecordedClock``: the same virtual-odometry trajectory."""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal

import numpy as np
import pytest

from amrd.config.core import TopicQos
from amrd.messages import decode_any
from amrd.messages.types import LaserScan, Pose
from amrd.record.mcap_file import read_bus_messages

from conftest import free_tcp_port, stop_process, until_matched, wait_until
from test_e2e_sim import sim_args
from test_record_mcap import _recorded, _recorder, _wait_ready, json_decoded, mcap_decoded, per_topic, rosbags_decoded

DRIVE_S = 10.0


async def _record_sim_drive(out):
    """The sim daemon on a bus the recorder joined before any service started (so the recording
    holds every scan the scan matcher saw), driving towards a goal for DRIVE_S seconds. Returns
    what the test's own subscription of every topic saw, per topic, and the recorder's stderr."""
    from amrd.bus import Bus
    from amrd.cli import sim as sim_cli
    from amrd.simulation import NotLocalized, drive_to_goal, sim_daemon

    args = sim_args(goal=[1.2, 0.4], timeout=DRIVE_S, localization_timeout=20.0)
    config = sim_cli.build_config(args)
    # the recording must hold every message: nothing dropped on a congested link on the way
    config.bus.qos = {"**": TopicQos(congestion="block")}
    endpoint = config.bus.listen[0]
    bus = Bus(config)
    seen: list[tuple[str, bytes]] = []
    everything = bus.subscribe("**", None, maxsize=100000)

    async def watch() -> None:
        async for topic, payload in everything.items():
            seen.append((topic, payload))

    watcher = asyncio.ensure_future(watch())
    # a status line a second on stdout: few enough that its pipe never fills while unread
    p = _recorder(endpoint, out, "--chunk-period-s", "0.5", "--status-period-s", "1.0")
    try:
        await asyncio.to_thread(_wait_ready, p, 60.0)
        # the recorder's subscription known to the daemon's session before its first message
        await until_matched(bus, "scan", remote_only=True)
        async with sim_daemon(config, bus=bus) as run:
            with contextlib.suppress(asyncio.TimeoutError, NotLocalized):
                await asyncio.wait_for(drive_to_goal(run, args.goal, timeout_s=DRIVE_S, localize_timeout_s=20.0),
                                       DRIVE_S + 25)
        await wait_until(lambda: not everything.pending(), 30, "the test's own subscription drained")
        # every message of the bus written by the recorder before it is stopped
        await asyncio.to_thread(_recorded, p, len(seen), 60.0)
        p.send_signal(signal.SIGINT)
        _, err = await asyncio.to_thread(p.communicate, timeout=30)
        assert p.returncode == 0, err
    finally:
        stop_process(p, 5)
        everything.close()
        await asyncio.gather(watcher, return_exceptions=True)
        bus.close()
    return config, per_topic(seen), err


async def _replay_into_scan_matcher(config, path, start_s: float, n_expected: int, last_stamp: float):
    from amrd.bus import Bus
    from amrd.config import AmrdConfig
    from amrd.daemon import Daemon
    from amrd.record.clock import RecordedClock

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = AmrdConfig.model_validate({"services": ["scan_matcher"], "robot": config.robot.model_dump(),
                                     "slam": config.slam.model_dump(),
                                     "bus": {"listen": [endpoint], "multicast_scouting": False}})
    clock = RecordedClock()
    bus = Bus(cfg)
    clock.follow(bus)
    odom = bus.subscribe("odom", Pose, maxsize=100000)
    scans = bus.subscribe("scan", LaserScan, maxsize=100000)
    daemon = Daemon(cfg, clock=clock, bus=bus)
    ages: list[float] = []  # the daemon's (recorded) clock minus each replayed scan's stamp, on arrival

    async def watch_ages() -> None:
        async for scan in bus.subscribe("scan", LaserScan, maxsize=1000):
            ages.append(clock.now() - scan.stamp)

    watcher = asyncio.ensure_future(watch_ages())
    try:
        await daemon.start()
        proc = await asyncio.create_subprocess_exec(
            __import__("sys").executable, "-m", "amrd", "replay", str(path), "--connect", endpoint, "--topics", "scan",
            "--start", f"{start_s:.6f}",
            stderr=asyncio.subprocess.PIPE)
        _, err = await asyncio.wait_for(proc.communicate(), 120)
        assert proc.returncode == 0, err.decode()
        # every replayed scan in, and the matcher's pose of the last one (a matcher behind drops
        # the oldest scans, never the newest)
        await wait_until(lambda: scans.received >= n_expected, 60, lambda: f"{n_expected} scans ({scans.stats()})")
        await wait_until(lambda: odom.latest() is not None and odom.latest().stamp >= last_stamp, 60,
                         lambda: f"the pose of the last scan ({last_stamp}; latest {odom.latest()})")
        out = []
        while odom.pending():
            out.append(await odom.get(timeout=1))
        n_scans = scans.received
        assert clock.ticks > 0
        lag = float(np.median(ages))
    finally:
        watcher.cancel()
        await daemon.stop()
        await clock.close()
        bus.close()
    return out, n_scans, lag


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_record_a_simulated_drive_read_it_with_mcap_and_rosbags_and_replay_it(tmp_path):
    out = tmp_path / "drive.mcap"
    config, seen, rec_err = await _record_sim_drive(out)
    recorded = per_topic((r.topic, r.payload) for r in read_bus_messages(out))

    # every bus message is in the file: per topic, a contiguous run of what crossed the bus, and
    # the whole of it for the topics that started after the recorder (the daemon's every topic)
    assert set(recorded) == set(seen), set(seen) ^ set(recorded)
    for topic, payloads in seen.items():
        assert recorded[topic] == payloads, f"{topic}: {len(recorded[topic])} recorded, {len(payloads)} on the bus"
    for topic in ("scan", "odom", "amcl/pose", "amcl/particles", "tf/map_odom", "map", "pose", "cmd/wheels"):
        assert recorded.get(topic), f"nothing recorded on {topic}"
    assert "dropped 0" in rec_err

    # timestamps increase on every channel; the stamps of the sensor-rate topics strictly
    by_topic_times: dict[str, list[tuple[int, int]]] = {}
    for r in read_bus_messages(out):
        by_topic_times.setdefault(r.topic, []).append((r.log_time_ns, r.publish_time_ns))
    for topic, times in by_topic_times.items():
        logs = [lt for lt, _ in times]
        assert logs == sorted(logs), topic
    # the publishers' own stamps (publish_time) as they were: they advance along each sensor-rate
    # topic; a stamp may come a little before the previous one (the LiDAR driver's revolution
    # start jitters with the load, AMCL's pose carries its scan's stamp), never by more than a scan
    for topic in ("scan", "odom", "amcl/pose", "pose"):
        pubs = np.array([pt for _, pt in by_topic_times[topic]], dtype=np.int64)
        steps = np.diff(pubs) / 1e9
        assert pubs[-1] > pubs[0] and steps.min() > -0.1, (topic, steps.min(), int((steps <= 0).sum()), len(steps))

    # the ROS 2 views, decoded by both libraries from the file's own schemas
    by_mcap, by_rosbags = mcap_decoded(out), rosbags_decoded(out)
    assert set(by_mcap) == set(by_rosbags) >= {"/scan", "/odom", "/tf", "/tf_static", "/map", "/amcl_pose",
                                                "/particlecloud", "/pose", "/diagnostics"}
    assert {k: len(v) for k, v in by_mcap.items()} == {k: len(v) for k, v in by_rosbags.items()}
    assert len(by_rosbags["/scan"]) == len(recorded["scan"]) and len(by_rosbags["/odom"]) == len(recorded["odom"])
    assert len(by_rosbags["/tf"]) == len(recorded["odom"]) + len(recorded["tf/map_odom"])
    # the JSON views Foxglove plots (duty cycles, wheel speeds), one per bus message
    js = json_decoded(out)
    assert len(js["/cmd/wheels"]) == len(recorded["cmd/wheels"]) and {"dc_right", "dc_left"} <= set(js["/cmd/wheels"][0])
    assert len(js["/mcu/feedback"]) == len(recorded["mcu/feedback"])
    with_wheels = sum("omega_wheels" in m for m in js["/mcu/feedback"])
    assert with_wheels >= 0.9 * len(js["/mcu/feedback"]) and len(by_rosbags["/joint_states"]) == with_wheels

    # amrd slam reads the recording offline like a CARMEN log; its trajectory in TUM format
    traj = tmp_path / "traj.tum"
    proc = await asyncio.create_subprocess_exec(__import__("sys").executable, "-m", "amrd", "slam", "--log", str(out),
                                                "--out", str(traj), "--format", "tum", "--quiet", stdout=asyncio.subprocess.PIPE,
                                                stderr=asyncio.subprocess.PIPE)
    sout, serr = await asyncio.wait_for(proc.communicate(), 120)
    assert proc.returncode == 0, serr.decode()
    rows = np.loadtxt(traj)
    assert rows.shape[1] == 8 and len(rows) >= 0.95 * len(recorded["scan"]), sout.decode()
    assert np.allclose(np.linalg.norm(rows[:, 4:8], axis=1), 1.0) and not rows[:, [3, 4, 5]].any()  # planar
    last_live = decode_any(recorded["odom"][-1])
    assert np.hypot(rows[-1, 1] - last_live.x, rows[-1, 2] - last_live.y) < 0.05, (rows[-1], last_live)
    yaw = 2 * np.arctan2(rows[-1, 6], rows[-1, 7])
    assert abs(np.angle(np.exp(1j * (yaw - last_live.theta)))) < 0.05

    # replay the scans into a scan matcher alone: the same virtual odometry, scan for scan
    live = [decode_any(b) for b in recorded["odom"]]
    # the scans before the live matcher's first one (the LiDAR starts before the scan matcher)
    # are left out with --start, so both matchers start from the same scan
    first_match = min(p.stamp for p in live)
    records = list(read_bus_messages(out))
    first_scan = next(r for r in records if r.topic == "scan" and decode_any(r.payload).stamp == first_match)
    start_s = (first_scan.log_time_ns - records[0].log_time_ns) / 1e9 - 1e-4
    n_before = sum(1 for r in records if r.topic == "scan" and r.log_time_ns < first_scan.log_time_ns)
    replayed, n_scans, lag = await _replay_into_scan_matcher(config, out, start_s, len(recorded["scan"]) - n_before,
                                                             decode_any(recorded["scan"][-1]).stamp)
    assert n_scans == len(recorded["scan"]) - n_before
    live_by_stamp = {p.stamp: p for p in live}
    common = [p for p in replayed if p.stamp in live_by_stamp]
    assert len(common) >= 0.95 * len(live), (len(common), len(live), len(replayed))
    err = np.array([[p.x - live_by_stamp[p.stamp].x, p.y - live_by_stamp[p.stamp].y,
                     p.theta - live_by_stamp[p.stamp].theta] for p in common])
    travelled = np.hypot(np.diff([p.x for p in live]), np.diff([p.y for p in live])).sum()
    # A matcher that falls behind drops the oldest scan (queue of 2): up to the first scan one
    # of the two runs skipped, both saw the same scans and must agree to floating point; after
    # it they matched different scan sequences, each match within the matcher's few millimetres,
    # and their difference walks with the number of scans skipped (a loaded machine skips 10-15 %
    # of them and gave 11 mm over 4 m): within 2 cm, where a replay that is wrong (another
    # clock, scans out of order or lost) is off by decimetres.
    scan_stamps = [decode_any(b).stamp for b in recorded["scan"]][n_before:]
    replayed_stamps = {p.stamp for p in replayed}
    skipped = [s for s in scan_stamps if s not in live_by_stamp or s not in replayed_stamps]
    first_skip = min(skipped) if skipped else math.inf
    same_input = np.array([p.stamp < first_skip for p in common])
    print(f"{len(common)} common scans of {len(scan_stamps)}, travelled {travelled:.2f} m; scans skipped by either "
          f"matcher {len(skipped)}; max |dx, dy, dtheta| before the first skip {np.abs(err[same_input]).max(axis=0) if same_input.any() else '-'}, "
          f"after {np.abs(err[~same_input]).max(axis=0) if (~same_input).any() else '-'}; median age of a replayed scan "
          f"on the recorded clock {lag:.3f} s")
    assert travelled > 0.3  # it drove
    assert same_input.any()
    assert np.abs(err[same_input]).max() < 1e-6, np.abs(err[same_input]).max(axis=0)
    if (~same_input).any():
        assert np.abs(err[~same_input][:, :2]).max() < 0.02 and np.abs(err[~same_input][:, 2]).max() < 0.02, \
            (np.abs(err[~same_input]).max(axis=0), len(skipped))
    # the daemon's clock followed the recording's: a replayed scan is as old as it was live (the
    # revolution's duration plus the transport), not minutes
    assert 0.0 <= lag < 0.3, lag


def test_the_shipped_replay_config_runs_the_algorithms_without_drivers():
    from pathlib import Path

    from amrd.config import load_config

    cfg = load_config(Path(__file__).resolve().parent.parent / "etc" / "replay.yaml")
    assert set(cfg.services) == {"map_server", "scan_matcher", "amcl", "costmap"}  # no lidar, MCU or motor path
    assert cfg.bus.listen == ["tcp/127.0.0.1:7448"]  # what the README's `amrd replay --connect` names
