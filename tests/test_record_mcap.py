"""MCAP recordings: the ROS 2 views read back by `mcap` (with mcap-ros2-support) and `rosbags`,
the raw channels byte for byte, and `amrd record` as a process (clean stop, SIGKILL, full disk,
bad topic patterns) against a real zenoh bus."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from amrd.bus import Bus
from amrd.config import config_from_dict
from amrd.config.recorder import RecorderConfig
from amrd.messages import types as t
from amrd.record.mcap_file import McapRecorder, ReadReport, mcap_options, read_bus_messages

from conftest import LoopLag, free_tcp_port, stop_process, until_matched, wait_until

OPTIONS = mcap_options(RecorderConfig())  # the writer settings of the shipped recorder section


def _scan(stamp: float, n: int = 800, seed: int = 0) -> t.LaserScan:
    rng = np.random.default_rng(seed)
    angle = np.sort(rng.uniform(-math.pi, math.pi, n)).astype(np.float32)
    return t.LaserScan(stamp=stamp, angle=angle, range=rng.uniform(0.3, 6.0, n).astype(np.float32),
                       quality=np.full(n, 188, np.uint8), time_offset=np.linspace(0, 0.06, n).astype(np.float32),
                       scan_time=0.066)


def sample_messages(stamp0: float = 1000.0) -> list[tuple[str, object]]:
    grid = np.full((40, 60), -1, np.int8)
    grid[10:20, 5:50] = 0
    grid[15, 7] = 100
    cov = np.diag([0.01, 0.02, 0.003])
    cov[0, 1] = cov[1, 0] = 0.004
    out: list[tuple[str, object]] = [
        ("map", t.OccupancyGridMsg(stamp=stamp0, resolution=0.05, origin_x=-1.0, origin_y=-2.0, origin_yaw=0.3, data=grid, name="room")),
        ("path", t.Path(stamp=stamp0, points=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), goal_id=3, goal_theta=0.5)),
        ("amcl/particles", t.ParticleCloud(stamp=stamp0, poses=np.array([[0.1, 0.2, 0.3], [1, 2, -3]], np.float32),
                                           weights=np.array([0.5, 0.5], np.float32))),
        ("health/amcl", t.Health(stamp=stamp0, service="amcl", state="degraded", last_error="not localized", counters={"updates": 4})),
        ("cmd/wheels", t.WheelCommand(stamp=stamp0, dc_right=20.0, dc_left=-18.0)),
    ]
    for i in range(20):
        s = stamp0 + i / 15
        out.append(("scan", _scan(s, seed=i)))
        out.append(("odom", t.Pose(stamp=s, frame_id="odom", x=0.1 * i, y=0.0, theta=0.01 * i, covariance=cov)))
        out.append(("tf/map_odom", t.Transform(stamp=s, parent="map", child="odom", x=0.5, y=0.2, theta=0.1)))
        out.append(("amcl/pose", t.Pose(stamp=s, frame_id="map", x=0.6 + 0.1 * i, y=0.2, theta=0.1, covariance=cov)))
        out.append(("tracker/target", t.TrackerTarget(stamp=s, x=1.0, y=1.0, index=1, final=False)))
    out.append(("mcu/feedback", t.McuFeedback(stamp=stamp0, frames={"omega_wheels": {"omega_right": 2.5, "omega_left": -1.25},
                                                                    "enable": {"lrb": True, "prb": False}})))
    out.append(("mcu/feedback", t.McuFeedback(stamp=stamp0 + 0.02, frames={"enable": {"lrb": True, "prb": False}})))  # no wheel speeds: no view
    return out


def write_samples(path: Path, **kw) -> tuple[list[tuple[str, object]], McapRecorder]:
    msgs = sample_messages()
    with McapRecorder(path, laser_mount=(0.1, 0.0, 0.0), **{**OPTIONS, **kw}) as rec:
        for i, (topic, m) in enumerate(msgs):
            rec.write(topic, m.encode(), 1_700_000_000_000_000_000 + i * 1_000_000)
    return msgs, rec


ROS_TYPES = {"/scan": "sensor_msgs/msg/LaserScan", "/map": "nav_msgs/msg/OccupancyGrid", "/path": "nav_msgs/msg/Path",
             "/odom": "nav_msgs/msg/Odometry", "/amcl_pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
             "/particlecloud": "geometry_msgs/msg/PoseArray", "/tf": "tf2_msgs/msg/TFMessage",
             "/tf_static": "tf2_msgs/msg/TFMessage", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
             "/tracker/target": "geometry_msgs/msg/PointStamped", "/pose": "geometry_msgs/msg/PoseWithCovarianceStamped",
             "/slam/pose": "geometry_msgs/msg/PoseWithCovarianceStamped", "/slam/map": "nav_msgs/msg/OccupancyGrid",
             "/costmap/obstacles": "nav_msgs/msg/OccupancyGrid", "/joint_states": "sensor_msgs/msg/JointState"}
SAMPLE_VIEWS = {"/scan", "/map", "/path", "/odom", "/amcl_pose", "/particlecloud", "/tf", "/tf_static", "/diagnostics",
                "/tracker/target", "/joint_states"}


def mcap_decoded(path: Path) -> dict[str, list]:
    """Every ROS 2 channel decoded by mcap-ros2-support (from the schema in the file alone)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, _message in reader.iter_messages():
            if channel.message_encoding == "cdr":
                assert schema.encoding == "ros2msg" and schema.name == ROS_TYPES[channel.topic]
        f.seek(0)
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=list(ROS_TYPES)):
            out.setdefault(channel.topic, []).append((message, decoded))
    return out


def json_decoded(path: Path) -> dict[str, list]:
    """The JSON channels (the numbers Foxglove plots), decoded by json."""
    import json

    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                assert schema is None and channel.topic.startswith("/")
                out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def rosbags_decoded(path: Path) -> dict[str, list]:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: dict[str, list] = {}
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.ext.serialization_format == "cdr"]
        assert {c.topic: c.msgtype for c in conns} == {k: v for k, v in ROS_TYPES.items() if k in {c.topic for c in conns}}
        for conn, stamp, raw in reader.messages(connections=conns):
            out.setdefault(conn.topic, []).append((stamp, reader.deserialize(raw, conn.msgtype)))
    return out


def test_every_ros_view_decodes_in_mcap_and_rosbags_with_ros_conventions(tmp_path):
    path = tmp_path / "views.mcap"
    msgs, rec = write_samples(path)
    assert rec.stats.conversion_errors == 0 and rec.stats.decode_errors == 0
    by_mcap = mcap_decoded(path)
    by_rosbags = rosbags_decoded(path)
    assert set(by_mcap) == SAMPLE_VIEWS == set(by_rosbags)
    counts = {k: len(v) for k, v in by_mcap.items()}
    assert counts == {k: len(v) for k, v in by_rosbags.items()}
    assert counts["/scan"] == 20 and counts["/odom"] == 20 and counts["/tf"] == 40 and counts["/tf_static"] == 1
    # timestamps increase along each channel
    for topic, items in by_rosbags.items():
        stamps = [s for s, _ in items]
        assert stamps == sorted(stamps), topic

    # LaserScan: evenly spaced beams over (-pi, pi]; every measured point is in its nearest bin
    scan_in = msgs[5][1]
    ls = by_rosbags["/scan"][0][1]
    assert ls.header.frame_id == "laser" and ls.header.stamp.sec == 1000 and ls.header.stamp.nanosec == 0
    n = len(ls.ranges)
    assert math.isclose(ls.angle_increment * n, 2 * math.pi, rel_tol=1e-6)
    assert ls.angle_min > -math.pi and math.isclose(ls.angle_max, math.pi, abs_tol=1e-5)
    assert n >= len(scan_in.angle)
    bins = np.rint((scan_in.angle.astype(np.float64) - ls.angle_min) / ls.angle_increment).astype(int) % n
    for b, r in zip(bins, scan_in.range):
        assert ls.ranges[b] <= r + 1e-6  # the point, or a nearer one sharing the bin
    hit = np.zeros(n, bool)
    hit[bins] = True
    assert np.isinf(ls.ranges[~hit]).all() and np.isfinite(ls.ranges[hit]).all()
    assert math.isclose(ls.scan_time, 0.066, rel_tol=1e-6)

    # OccupancyGrid: same layout (row 0 at the origin), origin with its yaw as a quaternion
    g_in = msgs[0][1]
    og = by_mcap["/map"][0][1]
    assert (og.info.width, og.info.height) == (60, 40) and math.isclose(og.info.resolution, 0.05, rel_tol=1e-6)  # float32 in ROS
    assert np.array_equal(np.asarray(og.data, np.int8).reshape(40, 60), g_in.data)
    assert math.isclose(2 * math.atan2(og.info.origin.orientation.z, og.info.origin.orientation.w), 0.3)
    assert (og.info.origin.position.x, og.info.origin.position.y) == (-1.0, -2.0)

    # Odometry / PoseWithCovarianceStamped: (x, y, yaw) at indices 0, 1, 5 of the 6x6 covariance
    od = by_rosbags["/odom"][3][1]
    assert od.header.frame_id == "odom" and od.child_frame_id == "base_link"
    cov = np.asarray(od.pose.covariance).reshape(6, 6)
    assert cov[0, 0] == 0.01 and cov[1, 1] == 0.02 and cov[5, 5] == 0.003 and cov[0, 1] == 0.004 and cov[2, 2] == 0
    assert math.isclose(2 * math.atan2(od.pose.pose.orientation.z, od.pose.pose.orientation.w), 0.03)
    ap = by_rosbags["/amcl_pose"][0][1]
    assert ap.header.frame_id == "map" and math.isclose(ap.pose.pose.position.x, 0.6)

    # TF tree map -> odom -> base_link -> laser
    edges = set()
    for _, m in by_rosbags["/tf"] + by_rosbags["/tf_static"]:
        for tr in m.transforms:
            edges.add((tr.header.frame_id, tr.child_frame_id))
    assert edges == {("map", "odom"), ("odom", "base_link"), ("base_link", "laser")}
    laser = by_rosbags["/tf_static"][0][1].transforms[0].transform.translation
    assert (laser.x, laser.y) == (0.1, 0.0)

    # Path: a pose per point, heading along the segments, the goal heading at the end
    p = by_mcap["/path"][0][1]
    assert [(q.pose.position.x, q.pose.position.y) for q in p.poses] == [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]
    yaws = [2 * math.atan2(q.pose.orientation.z, q.pose.orientation.w) for q in p.poses]
    assert np.allclose(yaws, [0.0, math.pi / 2, 0.5])
    pa = by_rosbags["/particlecloud"][0][1]
    assert len(pa.poses) == 2 and math.isclose(pa.poses[1].position.y, 2.0)
    assert json_decoded(path) == {"/cmd/wheels": [{"stamp": 1000.0, "dc_right": 20.0, "dc_left": -18.0, "enabled": True, "reason": ""}],
                                  "/mcu/feedback": [{"stamp": 1000.0, "omega_wheels": {"omega_right": 2.5, "omega_left": -1.25},
                                                     "enable": {"lrb": True, "prb": False}},
                                                    {"stamp": 1000.02, "enable": {"lrb": True, "prb": False}}]}
    # the MCU's wheel speeds as the joint states of the two wheels (velocities only)
    (js,) = [m for _, m in by_rosbags["/joint_states"]]
    assert list(js.name) == ["wheel_right_joint", "wheel_left_joint"] and list(js.velocity) == [2.5, -1.25]
    assert len(js.position) == 0 and len(js.effort) == 0 and js.header.stamp.sec == 1000
    diag = by_rosbags["/diagnostics"][0][1].status[0]
    assert diag.name == "amrd/amcl" and diag.level == 1 and diag.message == "not localized"
    assert {kv.key: kv.value for kv in diag.values}["updates"] == "4"


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_raw_channels_keep_every_payload_byte_for_byte_with_an_index_and_summary(tmp_path, compression):
    from mcap.reader import make_reader

    path = tmp_path / "raw.mcap"
    msgs, _ = write_samples(path, compression=compression)
    got = list(read_bus_messages(path))
    assert [(r.topic, r.payload) for r in got] == [(topic, m.encode()) for topic, m in msgs]
    assert all(r.publish_time_ns == round(m.stamp * 1e9) for r, (_, m) in zip(got, msgs))
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics.message_count > len(msgs)
        assert {ci.compression for ci in summary.chunk_indexes} == {compression}
        raw = [c for c in summary.channels.values() if c.message_encoding == "msgpack"]
        assert {c.topic for c in raw} == {topic for topic, _ in msgs} and all(c.schema_id == 0 for c in raw)
    only = list(read_bus_messages(path, topics=["odom"]))
    assert len(only) == 20 and {r.topic for r in only} == {"odom"}


def test_a_payload_that_is_not_an_amrd_message_is_kept_raw_without_a_view(tmp_path):
    path = tmp_path / "junk.mcap"
    with McapRecorder(path, **OPTIONS) as rec:
        rec.write("scan", b"\x93\x01\x02", 5)
        rec.write("scan", _scan(3.0).encode(), 6)
    assert rec.stats.decode_errors == 1 and "scan" in rec.stats.last_error
    assert [r.payload for r in read_bus_messages(path)][0] == b"\x93\x01\x02"
    assert len(rosbags_decoded(path)["/scan"]) == 1


def test_a_missing_folder_is_a_clear_error(tmp_path):
    from amrd.record.mcap_file import RecordingError

    with pytest.raises(RecordingError, match="cannot create .*nowhere"):
        McapRecorder(tmp_path / "nowhere" / "x.mcap", **OPTIONS)


# --- amrd record as a process --------------------------------------------------------------------
def _recorder(endpoint: str, out: Path, *extra: str, file_size_limit: int | None = None) -> subprocess.Popen:
    def limit_file_size() -> None:  # a full disk, for real: the kernel refuses writes past the limit (EFBIG)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # stays ignored across exec
        resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))

    return subprocess.Popen([sys.executable, "-m", "amrd", "record", "--connect", endpoint, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=limit_file_size if file_size_limit is not None else None)


def per_topic(items) -> dict[str, list[bytes]]:
    """Payloads by topic in arrival order (zenoh orders the samples of one key, not across keys)."""
    out: dict[str, list[bytes]] = {}
    for topic, payload in items:
        out.setdefault(topic, []).append(payload)
    return out


async def _subscribed(bus: Bus, *topics: str) -> None:
    """Until the recorder's subscription of each topic reached ``bus``: a put before it is lost."""
    for topic in topics:
        await until_matched(bus, topic)


def _recorded(p: subprocess.Popen, n: int, timeout_s: float = 30.0) -> dict:
    """Read the recorder's status lines (``--status-period-s``) until it has written ``n``
    messages; the last status on the wall bound."""
    deadline = time.monotonic() + timeout_s
    last: dict = {}
    while time.monotonic() < deadline:
        line = p.stdout.readline()
        if not line:
            raise AssertionError(f"recorder exited {p.poll()} after the status {last}")
        last = json.loads(line)
        if last["messages"] >= n:
            return last
    raise AssertionError(f"{n} messages not recorded in {timeout_s:g} s; the last status {last}")


def _wait_ready(p: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if "recording" in line:
            return
        if not line and p.poll() is not None:
            raise AssertionError(f"recorder exited {p.returncode}: {p.stderr.read()}")
    raise AssertionError("recorder never said it was recording")


# Every topic of the tests' publisher blocks on a congested link (bus.qos): these tests check
# that the recorder keeps every message that reached it, and a loaded machine starving zenoh's
# sending thread would otherwise drop some on the way (counted: test_core_bus_qos.py)
EVERY_TOPIC_BLOCKS = {"**": {"congestion": "block"}}


@contextlib.asynccontextmanager
async def publisher_bus():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False, "qos": EVERY_TOPIC_BLOCKS}}))
    try:
        yield endpoint, bus
    finally:
        bus.close()


@contextlib.asynccontextmanager
async def publishing(bus: Bus, messages, period_s: float = 0.1):
    """Publish ``messages(i)`` ((topic, message) pairs) for i = 0, 1, ... every ``period_s``
    while the block runs (a live bus for a tool under test to read)."""
    stop = asyncio.Event()

    async def loop() -> None:
        i = 0
        while not stop.is_set():
            for topic, m in messages(i):
                bus.publish(topic, m)
            i += 1
            await asyncio.sleep(period_s)

    task = asyncio.ensure_future(loop())
    try:
        yield
    finally:
        stop.set()
        await asyncio.gather(task, return_exceptions=True)


async def _publish(bus: Bus, n: int, period_s: float) -> list[tuple[str, bytes]]:
    sent = []
    for i in range(n):
        for topic, m in (("scan", _scan(100.0 + i * period_s, n=300, seed=i)),
                         ("odom", t.Pose(stamp=100.0 + i * period_s, frame_id="odom", x=0.01 * i, y=0.0, theta=0.0)),
                         ("health/lidar", t.Health(stamp=100.0 + i * period_s, service="lidar", state="running"))):
            payload = m.encode()
            bus.publish_bytes(topic, payload)
            sent.append((topic, payload))
        await asyncio.sleep(period_s)
    return sent


@pytest.mark.timeout(60)
async def test_amrd_record_stops_cleanly_on_sigint_with_every_message_of_the_bus(tmp_path):
    out = tmp_path / "rec.mcap"
    async with publisher_bus() as (endpoint, bus):
        p = _recorder(endpoint, out, "--topics", "scan", "odom", "health/*", "--status-period-s", "0.1")
        try:
            await asyncio.to_thread(_wait_ready, p)
            await _subscribed(bus, "scan", "odom", "health/lidar")
            sent = await _publish(bus, 40, 0.02)
            await asyncio.to_thread(_recorded, p, len(sent))  # every message reached the recorder
            p.send_signal(signal.SIGINT)
            _, err = await asyncio.to_thread(p.communicate, timeout=20)
        finally:
            stop_process(p, 5)
    assert p.returncode == 0, err
    assert "120 messages" in err and "dropped 0" in err
    assert [f.name for f in tmp_path.iterdir()] == ["rec.mcap"]  # the .part was renamed when closed
    got = [(r.topic, r.payload) for r in read_bus_messages(out)]
    assert per_topic(got) == per_topic(sent)
    report = ReadReport()
    list(read_bus_messages(out, report=report))
    assert report.complete
    assert {k: len(v) for k, v in rosbags_decoded(out).items()} == {"/scan": 40, "/odom": 40, "/tf": 40,
                                                                     "/tf_static": 1, "/diagnostics": 40}


@pytest.mark.timeout(60)
async def test_a_killed_recorder_leaves_a_file_readable_up_to_its_last_chunk(tmp_path):
    out = tmp_path / "killed.mcap"
    part = tmp_path / "killed.mcap.part"  # what a recording is called until it is closed cleanly
    async with publisher_bus() as (endpoint, bus):
        p = _recorder(endpoint, out, "--topics", "scan", "odom", "health/*", "--chunk-period-s", "0.2")
        try:
            await asyncio.to_thread(_wait_ready, p)
            await _subscribed(bus, "scan", "odom", "health/lidar")
            sent = await _publish(bus, 60, 0.02)
            # a chunk is closed every 0.2 s: wait until the file holds all (a loaded machine
            # may take a while), then kill
            await wait_until(lambda: sum(1 for _ in read_bus_messages(part, report=ReadReport())) >= len(sent), 30,
                             lambda: f"{len(sent)} messages in {part.name}", poll_s=0.3)
            p.send_signal(signal.SIGKILL)
            p.wait(timeout=10)
        finally:
            stop_process(p, 5)
    assert not out.exists()  # a name without .part is only ever a complete recording
    report = ReadReport()
    got = [(r.topic, r.payload) for r in read_bus_messages(part, report=report)]
    assert not report.complete  # no summary: it was killed
    assert per_topic(got) == per_topic(sent)  # every chunk closed before the kill is there, byte for byte
    # the ecosystem's sequential reader reads it too
    from mcap.reader import NonSeekingReader

    with open(part, "rb") as f:
        n = 0
        with contextlib.suppress(Exception):
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n += 1
    assert n >= len(sent)


@pytest.mark.timeout(60)
async def test_a_full_disk_stops_the_recorder_with_a_clear_error_and_keeps_what_it_wrote(tmp_path):
    out = tmp_path / "full.mcap"
    part = tmp_path / "full.mcap.part"
    async with publisher_bus() as (endpoint, bus):
        p = _recorder(endpoint, out, "--topics", "scan", "odom", "--chunk-period-s", "0.2", file_size_limit=64 << 10)
        try:
            await asyncio.to_thread(_wait_ready, p)
            await _subscribed(bus, "scan", "odom")
            pub = asyncio.ensure_future(_publish(bus, 400, 0.02))
            code = await asyncio.to_thread(p.wait, 30)
            pub.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pub
            err = p.stderr.read()
        finally:
            stop_process(p, 5)
    assert code == 1 and "disk is full" in err and str(part) in err, err
    assert not out.exists() and part.stat().st_size <= 64 << 10
    report = ReadReport()
    got = [r for r in read_bus_messages(part, report=report)]
    assert not report.complete and len(got) >= 10  # the chunks written before the disk filled
    assert {r.topic for r in got} == {"scan", "odom"}


def test_bad_topic_patterns_and_no_daemon_are_refused(tmp_path):
    out = tmp_path / "x.mcap"
    for pattern, what in (("scna", "matches no amrd topic"), ("sc*an", "not a zenoh key expression"), ("/scan", "relative key")):
        p = subprocess.run([sys.executable, "-m", "amrd", "record", "--topics", pattern, "--out", str(out)],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 2 and what in p.stderr, p.stderr
    p = subprocess.run([sys.executable, "-m", "amrd", "record", "--connect", f"tcp/127.0.0.1:{free_tcp_port()}",
                        "--out", str(out)], capture_output=True, text=True, timeout=30)
    assert p.returncode == 1 and "cannot reach" in p.stderr, p.stderr
    assert not out.exists()


@pytest.mark.timeout(60)
async def test_replay_keeps_the_recorded_pace_scaled_by_rate_with_start_end_and_the_clock(tmp_path):
    from amrd.messages.types import ClockTick
    from amrd.record.replay import replay

    path = tmp_path / "paced.mcap"
    t0 = 1_800_000_000_000_000_000
    with McapRecorder(path, **{**OPTIONS, "ros_views": False}) as rec:
        for i in range(40):  # 40 poses 50 ms apart, stamped 2 ms before they arrived
            m = t.Pose(stamp=(t0 + i * 50_000_000) / 1e9 - 0.002, frame_id="odom", x=float(i), y=0.0, theta=0.0)
            rec.write("odom", m.encode(), t0 + i * 50_000_000)
            rec.write("health/lidar", t.Health(stamp=(t0 + i * 50_000_000) / 1e9, service="lidar", state="running").encode(),
                      t0 + i * 50_000_000 + 1_000_000)
    async with publisher_bus() as (endpoint, bus):
        client = Bus.client(endpoint)
        try:
            odom = client.subscribe("odom", t.Pose, maxsize=1000)
            health = client.subscribe("health/*", t.Health, maxsize=1000)
            clock = client.subscribe("clock", ClockTick, maxsize=1000)
            await _subscribed(bus, "odom", "health/lidar", "clock")  # health too: that none comes means something
            arrivals = []

            async def take() -> None:
                async for p in odom:
                    arrivals.append((time.monotonic(), p.x))

            taker = asyncio.ensure_future(take())
            async with LoopLag() as lag:  # the replay's pacing and the arrivals share this loop
                stats = await replay(bus, path, rate=2.0, start_s=0.5, end_s=1.5, topics=["odom"])
                await wait_until(lambda: len(arrivals) >= stats.published and clock.pending(), 20,
                                 lambda: f"{stats.published} poses and a tick: {len(arrivals)}, {clock.pending()}")
            taker.cancel()
            ticks = []
            while clock.pending():
                ticks.append(await clock.get(timeout=1))
        finally:
            client.close()
    xs = [x for _, x in arrivals]
    assert xs == [float(i) for i in range(10, 30)]  # 0.5 s .. 1.5 s of the recording, odom only
    assert health.received == 0 and stats.published == 20
    span = arrivals[-1][0] - arrivals[0][0]
    # 19 gaps of 50 ms at rate 2; the last arrival may be late by what the loaded machine held the loop
    assert 0.8 * 0.95 / 2 < span < 0.95 / 2 * 1.5 + 2 * lag.quantile(1.0), (span, lag.quantile(1.0))
    assert ticks and all(k.rate == 2.0 for k in ticks)
    # the clock is the recording's: stamps + the 2 ms the least delayed message took
    assert t0 / 1e9 + 0.5 - 0.05 <= ticks[0].stamp <= t0 / 1e9 + 1.5
    assert all(b.stamp >= a.stamp for a, b in zip(ticks, ticks[1:]))


@pytest.mark.parametrize(("n", "frame"), [(5000, "map"), (0, "map"), (3, "odom_x"), (1, "")])
def test_the_particle_view_is_the_bytes_rosbags_writes(n, frame):
    from amrd.record import ros2

    rng = np.random.default_rng(n)
    msg = t.ParticleCloud(stamp=12.3456789, frame_id=frame, poses=(rng.random((n, 3)) * 10 - 3).astype(np.float32),
                          weights=np.ones(n, np.float32))
    data = ros2.pose_array_cdr(msg)
    assert data == ros2.serialize(ros2.pose_array(msg))
    back = ros2.deserialize(data, "geometry_msgs/msg/PoseArray")
    assert len(back.poses) == n and back.header.frame_id == frame
