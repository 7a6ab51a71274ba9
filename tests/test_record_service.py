"""The flight recorder: RotatingRecorder (rotation by size and age, pruning, the free-space floor)
and the daemon's ``recorder`` service on a real bus (its ``amrd record`` child process, files read
back, health when paused, a killed child restarted, a child that outlives its parent stops)."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from amrd.bus import Bus
from amrd.config import ConfigError, config_from_dict
from amrd.config.recorder import RecorderConfig
from amrd.daemon import Daemon
from amrd.messages.types import Health, Pose
from amrd.record.mcap_file import ReadReport, mcap_options, read_bus_messages
from amrd.record.rotating import RotatingRecorder

from conftest import free_tcp_port, until_matched, wait_until

OPTIONS = mcap_options(RecorderConfig())  # the writer settings of the shipped recorder section


def _odom(i: int) -> bytes:
    return Pose(stamp=10.0 + i, frame_id="odom", x=0.01 * i, y=0.0, theta=0.0).encode()


class FakeTime:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _all_messages(folder, pattern="*.mcap"):
    out = []
    for f in sorted(folder.glob(pattern)):
        out += [r.payload for r in read_bus_messages(f, report=ReadReport())]
    return out


def test_files_rotate_by_size_and_age_and_the_oldest_are_pruned(tmp_path):
    now = FakeTime()
    rec = RotatingRecorder(tmp_path, prefix="t", rotate_size_bytes=4000, rotate_period_s=10.0, max_files=3,
                           min_free_bytes=0, disk_check_period_s=2.0, recorder_kwargs={**OPTIONS, "chunk_period_s": 0.0, "ros_views": False},
                           monotonic=now)
    for i in range(40):  # the chunk is flushed on every write: the size grows per message
        rec.write("odom", _odom(i), i)
    by_size = rec.files_opened
    assert by_size >= 3
    now.t = 11.0
    rec.write("odom", _odom(40), 40)  # past rotate_period_s: a new file
    assert rec.files_opened == by_size + 1
    rec.close()
    files = sorted(tmp_path.glob("t_*.mcap"))
    assert len(files) == 3 and rec.files_deleted == rec.files_opened - 3
    kept = _all_messages(tmp_path)
    assert kept and kept == [_odom(i) for i in range(41 - len(kept), 41)]  # the newest, in order


def test_below_the_free_space_floor_it_stops_says_why_and_resumes_with_room(tmp_path):
    now = FakeTime()
    free = {"bytes": 10 << 30}
    rec = RotatingRecorder(tmp_path, prefix="amrd", rotate_size_bytes=256 << 20, rotate_period_s=600.0, max_files=0,
                           min_free_bytes=1 << 30, disk_check_period_s=1.0,
                           recorder_kwargs={**OPTIONS, "ros_views": False}, free_bytes=lambda p: free["bytes"], monotonic=now)
    rec.write("odom", _odom(0), 0)
    assert rec.status()["state"] == "recording" and rec.files_opened == 1
    assert rec.status()["file"].endswith(".mcap.part")  # the file on disk while it is being written
    free["bytes"] = 100 << 20
    now.t = 1.5
    rec.write("odom", _odom(1), 1)
    st = rec.status()
    assert st["state"] == "paused" and "below the floor recorder.min_free_mb" in st["reason"] and st["skipped"] == 1
    assert rec.current is None  # the file was closed: complete, with its summary
    assert st["file"] == rec.last_file and rec.last_file.endswith(".mcap") and Path(rec.last_file).exists()
    report = ReadReport()
    assert [r.payload for r in read_bus_messages(rec.last_file, report=report)] == [_odom(0)] and report.complete
    free["bytes"] = 10 << 30
    now.t = 3.0
    rec.write("odom", _odom(2), 2)
    assert rec.status()["state"] == "recording" and rec.files_opened == 2
    rec.close()


def test_recorder_config_refuses_a_pattern_matching_nothing():
    with pytest.raises(ConfigError, match="recorder.topics.*matches no amrd topic"):
        config_from_dict({"recorder": {"topics": ["scna"]}})
    with pytest.raises(ConfigError, match="recorder.min_free_mb"):
        config_from_dict({"recorder": {"min_free_mb": -1}})


async def _run_recorder_daemon(tmp_path, **recorder):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = config_from_dict({"services": ["recorder"], "bus": {"listen": [endpoint], "multicast_scouting": False},
                            "recorder": {"folder": str(tmp_path / "rec"), "topics": ["odom"], "chunk_period_s": 0.2,
                                         **recorder},
                            "supervisor": {"health_period_s": 0.2}})
    daemon = Daemon(cfg)
    await daemon.start()
    client = Bus.client(endpoint)
    health = client.subscribe("health/recorder", Health, maxsize=100)
    try:
        await until_matched(client, "odom")  # the recorder child's subscription: a put before it is lost
        for i in range(30):
            client.publish_bytes("odom", _odom(i))
            await asyncio.sleep(0.01)
        # until the child's status counts every message, recorded or skipped
        last = await _health_where(health, lambda h: h.counters.get("messages", 0) + h.counters.get("skipped", 0) >= 30, 30)
    finally:
        health.close()
        client.close()
        await daemon.stop()
    return last


@pytest.mark.timeout(60)
async def test_the_recorder_service_records_the_bus_into_its_folder(tmp_path):
    last = await _run_recorder_daemon(tmp_path)
    assert last is not None and last.state == "running" and last.counters["messages"] == 30, last
    assert last.counters["pid"] != os.getpid()  # recorded by the child process, not on the daemon's GIL
    files = list((tmp_path / "rec").glob("amrd_*.mcap"))
    assert len(files) == 1
    report = ReadReport()
    assert [r.payload for r in read_bus_messages(files[0], report=report)] == [_odom(i) for i in range(30)]
    assert report.complete  # closed with its summary when the daemon stopped


@pytest.mark.timeout(60)
async def test_the_recorder_service_is_degraded_below_the_disk_floor(tmp_path):
    last = await _run_recorder_daemon(tmp_path, min_free_mb=1e12)  # more than any disk has
    assert last is not None and last.state == "degraded", last
    assert "below the floor recorder.min_free_mb" in last.counters["degraded_reason"]
    assert last.counters["skipped"] == 30 and last.counters["messages"] == 0
    assert not list((tmp_path / "rec").glob("*.mcap"))


@pytest.mark.timeout(90)
async def test_amrd_run_with_the_recorded_clock_stamps_in_the_recordings_time(tmp_path):
    import subprocess
    import sys

    from amrd.messages.types import ClockTick

    from conftest import stop_process

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = tmp_path / "algo.yaml"
    cfg.write_text(f"services: []\nbus: {{listen: ['{endpoint}'], multicast_scouting: false}}\n"
                   "supervisor: {health_period_s: 0.2}\nsystemd: {notify: false, watchdog: false}\n")
    p = subprocess.Popen([sys.executable, "-m", "amrd", "run", "--config", str(cfg), "--recorded-clock"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        client = None
        for _ in range(100):
            try:
                client = Bus.client(endpoint)
                break
            except Exception:  # noqa: BLE001 - the daemon is still starting
                await asyncio.sleep(0.2)
        assert client is not None, p.stderr.read() if p.poll() is not None else "daemon not reachable"
        try:
            health = client.subscribe("health/daemon", Health, maxsize=100)
            await until_matched(client, "clock")  # the daemon's clock subscription
            recorded_t = 1_000_000.0  # a recording's time, far from now
            stamps: list[float] = []
            # ticks at 10 Hz until three health messages are stamped in the recording's time
            # (normally within 2 s): bounded in ticks (30 s of the recording), not in seconds
            for i in range(300):
                client.publish("clock", ClockTick(stamp=recorded_t + i * 0.1, rate=1.0))
                await asyncio.sleep(0.1)
                while health.pending():
                    stamps.append((await health.get(timeout=1)).stamp)
                if sum(recorded_t <= s <= recorded_t + 30.0 for s in stamps) >= 3:
                    break
        finally:
            client.close()
    finally:
        stop_process(p, 10)
    following = [s for s in stamps if recorded_t <= s <= recorded_t + 30.0]
    assert len(following) >= 3, f"{i + 1} ticks sent, health stamps {stamps}"  # the daemon's clock is the recording's


async def _health_where(sub, predicate, timeout_s: float) -> Health:
    """The first health message for which ``predicate`` holds; on the wall bound, the last one seen."""
    last = None
    try:
        async with asyncio.timeout(timeout_s):
            while True:
                last = await sub.get()
                if predicate(last):
                    return last
    except TimeoutError:
        raise AssertionError(f"no such health in {timeout_s:g} s; the last: {last}") from None


@pytest.mark.timeout(90)
async def test_a_killed_recorder_process_is_restarted_and_its_file_stays_readable(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = config_from_dict({"services": ["recorder"], "bus": {"listen": [endpoint], "multicast_scouting": False},
                            "recorder": {"folder": str(tmp_path / "rec"), "topics": ["odom"], "chunk_period_s": 0.2,
                                         "ros_views": False},
                            "supervisor": {"health_period_s": 0.2, "backoff_initial_s": 0.1}})
    daemon = Daemon(cfg)
    await daemon.start()
    client = Bus.client(endpoint)
    health = client.subscribe("health/recorder", Health, maxsize=1000)
    try:
        first = await _health_where(health, lambda h: h.counters.get("pid"), 20)
        await until_matched(client, "odom")
        for i in range(10):
            client.publish_bytes("odom", _odom(i))
        await _health_where(health, lambda h: h.counters.get("messages") == 10, 20)
        # the chunk holding them on the disk (written each chunk period) before the kill
        folder = tmp_path / "rec"
        await wait_until(lambda: len(_all_messages(folder, "amrd_*.mcap.part")) == 10, 20,
                         lambda: f"10 messages in the file being written: {len(_all_messages(folder, 'amrd_*.mcap.part'))}",
                         poll_s=0.1)
        os.kill(first.counters["pid"], signal.SIGKILL)
        again = await _health_where(health, lambda h: h.state == "running" and h.counters.get("pid") not in
                                    (None, first.counters["pid"]), 40)
        assert again.restarts >= 1 and "exited while recording (code -9)" in again.last_error
        await until_matched(client, "odom")  # the new child's subscription
        for i in range(10, 20):
            client.publish_bytes("odom", _odom(i))
        await _health_where(health, lambda h: h.counters.get("messages") == 10, 20)
    finally:
        health.close()
        client.close()
        await daemon.stop()
    folder = tmp_path / "rec"
    cut = list(folder.glob("amrd_*.mcap.part"))  # the killed child's file, cut off but readable
    assert len(cut) == 1
    assert [r.payload for r in read_bus_messages(cut[0], report=ReadReport())] == [_odom(i) for i in range(10)]
    assert _all_messages(folder) == [_odom(i) for i in range(10, 20)]  # the restarted child's, closed cleanly


@pytest.mark.timeout(60)
def test_a_recorder_that_loses_its_parent_stops_cleanly(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    daemon_bus = Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False}}))
    record = [sys.executable, "-m", "amrd", "record", "--connect", endpoint, "--folder", str(tmp_path / "rec"),
              "--min-free-mb", "0", "--no-ros-views", "--stop-with-parent", "--status-period-s", "0.2", "--quiet"]
    # a parent shell that starts the recorder and is then killed (SIGKILL: no chance to pass anything on)
    parent = subprocess.Popen(["sh", "-c", 'exec 3>&1; "$@" >/dev/null & echo $!; wait', "sh", *record],
                              stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        deadline = 30.0
        while not list((tmp_path / "rec").glob("*.part")) and deadline > 0:  # recording: its file is open
            daemon_bus.publish_bytes("odom", _odom(0))
            deadline -= 0.1
            subprocess.run(["sleep", "0.1"])
        parent.kill()
        parent.wait(10)
        for _ in range(150):
            if not Path(f"/proc/{child}").exists() or "Z" in Path(f"/proc/{child}/stat").read_text().split()[2]:
                break
            subprocess.run(["sleep", "0.1"])
        else:
            os.kill(child, signal.SIGKILL)
            raise AssertionError("the recorder outlived its parent")
    finally:
        daemon_bus.close()
    assert len(list((tmp_path / "rec").glob("amrd_*.mcap"))) == 1  # closed cleanly, with its summary
    assert not list((tmp_path / "rec").glob("*.part"))


def test_the_recorder_process_connects_to_the_daemons_loopback_endpoint():
    from amrd.services.recorder import RecorderSetupError, loopback_endpoint, recorder_command

    def bus(**kw):
        return config_from_dict({"bus": {"multicast_scouting": False, **kw}}).bus

    assert loopback_endpoint(bus(listen=["tcp/0.0.0.0:7447"])) == "tcp/127.0.0.1:7447"
    assert loopback_endpoint(bus(listen=["tcp/[::]:7447"])) == "tcp/[::1]:7447"
    assert loopback_endpoint(bus(listen=["udp/127.0.0.1:1", "tcp/127.0.0.1:7448"])) == "tcp/127.0.0.1:7448"
    with pytest.raises(RecorderSetupError, match="no tcp/ or unixsock-stream/ endpoint.*udp/127.0.0.1:1"):
        loopback_endpoint(bus(listen=["udp/127.0.0.1:1"]))
    cmd = recorder_command(config_from_dict({"recorder": {"topics": ["scan", "odom"], "ros_views": False, "nice": 5}}))
    assert cmd[1:4] == ["-m", "amrd", "record"] and cmd[cmd.index("--topics") + 1:cmd.index("--topics") + 3] == ["scan", "odom"]
    assert cmd[cmd.index("--nice") + 1] == "5" and "--no-ros-views" in cmd and "--stop-with-parent" in cmd


async def test_the_recorder_refuses_an_access_policy_that_would_leave_it_deaf(tmp_path):
    from amrd.service import HealthCounters, ServiceContext
    from amrd.services.recorder import RecorderService, RecorderSetupError

    cfg = config_from_dict({"services": ["recorder"], "recorder": {"topics": ["scan", "odom"]},
                            "bus": {"listen": ["tcp/127.0.0.1:7447"], "multicast_scouting": False,
                                    "access": {"enabled": True, "local_role": "viewer",
                                               "roles": {"viewer": {"subscribe": ["scan"]}}}}})
    svc = RecorderService(ServiceContext("recorder", cfg, None, None, None, HealthCounters()))  # type: ignore[arg-type]
    with pytest.raises(RecorderSetupError, match="topic 'odom' is not in the subscribe list of bus.access.local_role 'viewer'"):
        await svc.start()


def test_amrd_record_refuses_bad_rotation_options(tmp_path):
    p = subprocess.run([sys.executable, "-m", "amrd", "record", "--folder", str(tmp_path), "--rotate-size-mb", "0"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--rotate-size-mb" in p.stderr and "must be > 0" in p.stderr
    p = subprocess.run([sys.executable, "-m", "amrd", "record", "--folder", str(tmp_path), "--out", str(tmp_path / "a.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not allowed with argument" in p.stderr
