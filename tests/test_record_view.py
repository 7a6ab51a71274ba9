"""``amrd view`` as a process on a real bus, watched by a real Foxglove WebSocket client (the
``websockets`` library speaking the SDK's subprotocol ``foxglove.sdk.v1``, the
Foxglove WebSocket protocol ``foxglove.websocket.v1`` under its current name): every advertised channel is
subscribed, received and decoded from the schema the server advertised (protobuf descriptors
through ``google.protobuf``, JSON)."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from amrd.messages import types as t
from amrd.protocol.uart_frames import FRAME_SPECS, decode_payload
from amrd.record.mcap_file import mcu_feedback_view
from amrd.record.viewer import covariance_ellipse, json_view

from conftest import free_tcp_port, stop_process
from test_record_mcap import _scan, publisher_bus, publishing

EXPECTED = {"/map", "/scan", "/pose", "/amcl_pose", "/amcl_pose/covariance", "/particlecloud", "/path", "/tracker/target",
            "/footprint", "/tf", "/log", "/health/amcl", "/mcu/feedback", "/cmd/wheels", "/costmap/obstacles"}


def _messages(i: int) -> list[tuple[str, object]]:
    s = 100.0 + i * 0.1
    cov = np.diag([0.04, 0.01, 0.01])
    grid = np.zeros((30, 40), np.int8)
    grid[5, 6] = 100
    return [
        ("map", t.OccupancyGridMsg(stamp=s, resolution=0.05, origin_x=-1.0, origin_y=-1.0, data=grid)),
        ("costmap/obstacles", t.OccupancyGridMsg(stamp=s, resolution=0.05, origin_x=0.0, origin_y=0.0, data=grid, name="obstacles")),
        ("scan", _scan(s, n=400, seed=i)),
        ("pose", t.Pose(stamp=s, frame_id="map", x=1.0, y=2.0, theta=0.5)),
        ("amcl/pose", t.Pose(stamp=s, frame_id="map", x=1.0, y=2.0, theta=0.5, covariance=cov)),
        ("amcl/particles", t.ParticleCloud(stamp=s, poses=np.tile(np.array([[1.0, 2.0, 0.5]], np.float32), (5000, 1)),
                                           weights=np.full(5000, 1 / 5000, np.float32))),
        ("path", t.Path(stamp=s, points=np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 1.0]]))),
        ("tracker/target", t.TrackerTarget(stamp=s, x=1.0, y=1.0, index=1, final=False)),
        ("odom", t.Pose(stamp=s, frame_id="odom", x=0.5, y=0.0, theta=0.1)),
        ("tf/map_odom", t.Transform(stamp=s, parent="map", child="odom", x=0.5, y=2.0, theta=0.4)),
        ("health/amcl", t.Health(stamp=s, service="amcl", state="degraded" if i % 20 < 10 else "running",
                                 counters={"updates": i})),
        ("mcu/feedback", t.McuFeedback(stamp=s, frames={"omega_wheels": {"omega_right": 1.5, "omega_left": 1.25},
                                                        "dc_motor": {"dc_right": 22, "dc_left": 18, "motor_enable": True}})),
        ("cmd/wheels", t.WheelCommand(stamp=s, dc_right=22.0, dc_left=-18.5)),
    ]


def _proto_class(schema_name: str, schema_b64: str):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class _StudioClient:
    """The client side of the Foxglove WebSocket protocol as Foxglove Studio speaks it: every
    advertised channel is subscribed, every message decoded by its channel's encoding."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.subscribed: dict[int, int] = {}  # subscription id -> channel id
        self.frames = 0

    async def receive(self, timeout_s: float) -> tuple[str, object] | None:
        """The next message as (topic, decoded); None after a timeout or a text frame (an
        advertisement is answered with a subscription to its channels)."""
        try:
            frame = await asyncio.wait_for(self.ws.recv(), timeout_s)
        except TimeoutError:
            return None
        self.frames += 1
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "advertise":
                new = []
                for ch in msg["channels"]:
                    self.channels[ch["id"]] = ch
                    sid = len(self.subscribed) + 1
                    self.subscribed[sid] = ch["id"]
                    new.append({"id": sid, "channelId": ch["id"]})
                await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            return None
        assert frame[0] == 0x01  # messageData
        sid, _log_time = struct.unpack_from("<IQ", frame, 1)
        ch = self.channels[self.subscribed[sid]]
        payload = frame[13:]
        if ch["encoding"] == "protobuf":
            assert ch["schemaEncoding"] == "protobuf"
            return ch["topic"], _proto_class(ch["schemaName"], ch["schema"]).FromString(payload)
        assert ch["encoding"] == "json"
        return ch["topic"], json.loads(payload)


def _wait_line(p: subprocess.Popen, what: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = p.stderr.readline()
        if what in line:
            return
        if not line and p.poll() is not None:
            raise AssertionError(f"amrd view exited {p.returncode}: {p.stderr.read()}")
    raise AssertionError(f"amrd view never said {what!r}")


@pytest.mark.timeout(90)
async def test_a_websocket_client_subscribes_receives_and_decodes_every_channel():
    import websockets

    port = free_tcp_port()
    async with publisher_bus() as (endpoint, bus), publishing(bus, _messages):
        p = subprocess.Popen([sys.executable, "-m", "amrd", "view", "--connect", endpoint, "--port", str(port)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            await asyncio.to_thread(_wait_line, p, "serving")
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                          max_size=None) as ws:
                assert ws.subprotocol == "foxglove.sdk.v1"
                info = json.loads(await asyncio.wait_for(ws.recv(), 10))
                assert info["op"] == "serverInfo"
                studio = _StudioClient(ws)
                channels = studio.channels
                got: dict[str, list] = {}
                deadline = time.monotonic() + 40
                while time.monotonic() < deadline and not EXPECTED <= set(got):
                    received = await studio.receive(2.0)
                    if received is not None:
                        got.setdefault(received[0], []).append(received[1])
        finally:
            stop_process(p, 10)
    assert EXPECTED <= set(got), (EXPECTED - set(got), studio.frames, len(channels))
    assert {c["topic"] for c in channels.values()} >= EXPECTED
    schemas = {c["topic"]: c["schemaName"] for c in channels.values()}
    assert schemas["/map"] == "foxglove.Grid" and schemas["/scan"] == "foxglove.LaserScan"
    assert schemas["/particlecloud"] == "foxglove.PointCloud" and schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/log"] == "foxglove.Log"

    g = got["/map"][-1]
    assert g.column_count == 40 and g.row_stride == 40 and len(g.data) == 30 * 40 and g.frame_id == "map"
    assert math.isclose(g.cell_size.x, 0.05) and g.data[5 * 40 + 6] == 100 and g.pose.position.x == -1.0
    sc = got["/scan"][-1]
    assert sc.frame_id == "laser" and len(sc.ranges) >= 400 and sc.start_angle < sc.end_angle
    scan_in = _scan(0.0, n=400, seed=int(round((sc.timestamp.seconds + sc.timestamp.nanos / 1e9 - 100.0) / 0.1)))
    inc = (sc.end_angle - sc.start_angle) / (len(sc.ranges) - 1)
    beams = {int(round((a - sc.start_angle) / inc)) % len(sc.ranges) for a in scan_in.angle.astype(float)}
    assert np.isfinite(sc.ranges).sum() == len(beams)  # each measured point in its beam (shared beams: the nearer)
    pc = got["/particlecloud"][-1]
    assert pc.point_stride == 20 and len(pc.data) == 5000 * 20 and pc.frame_id == "map"
    xyz = np.frombuffer(pc.data, dtype="<f4").reshape(5000, 5)
    assert np.allclose(xyz[:, :2], [1.0, 2.0]) and np.allclose(xyz[:, 3], 0.5)
    frames = {(tr.parent_frame_id, tr.child_frame_id) for m in got["/tf"] for tr in m.transforms}
    assert frames == {("map", "odom"), ("odom", "base_link"), ("base_link", "laser")}
    ell = got["/amcl_pose/covariance"][-1].entities[0].lines[0].points
    pts = np.array([[q.x, q.y] for q in ell])
    assert np.allclose(pts.max(axis=0) - pts.min(axis=0), [2 * math.sqrt(5.991 * 0.04), 2 * math.sqrt(5.991 * 0.01)], rtol=0.02)
    fpts = got["/footprint"][-1].entities[0]
    assert fpts.frame_id == "base_link" and len(fpts.lines[0].points) == 4
    assert got["/mcu/feedback"][-1]["omega_wheels"]["omega_right"] == 1.5
    assert got["/mcu/feedback"][-1]["dc_motor"] == {"dc_right": 22, "dc_left": 18, "motor_enable": True}
    assert got["/cmd/wheels"][-1]["dc_left"] == -18.5
    # each JSON channel's schema names its message's fields with their types (Foxglove's Plot
    # completes paths from it; Foxglove Studio 1.x refuses a JSON channel without properties)
    json_schemas = {c["topic"]: (c["schemaEncoding"], json.loads(c["schema"])) for c in channels.values()
                    if c["encoding"] == "json"}
    assert json_schemas["/cmd/wheels"][0] == "jsonschema"
    assert json_schemas["/cmd/wheels"][1]["properties"]["dc_left"] == {"type": "number"}
    fb = json_schemas["/mcu/feedback"][1]["properties"]
    assert fb["omega_wheels"]["properties"]["omega_right"] == {"type": "number"}
    assert fb["dc_motor"]["properties"]["motor_enable"] == {"type": "boolean"}
    assert json_schemas["/health/amcl"][1]["properties"]["service"] == {"type": "string"}
    assert got["/health/amcl"][-1]["service"] == "amcl"
    # health/amcl flips between degraded and running every second: each flip is a log line
    assert any(m.message in ("amcl: degraded", "amcl: running") and m.name == "amcl" for m in got["/log"]), got["/log"]
    assert all(m.level == (3 if "degraded" in m.message else 2) for m in got["/log"])  # Warning, Info
    assert math.isclose(got["/amcl_pose"][-1].pose.orientation.z, math.sin(0.25))


def test_a_json_channels_schema_types_what_its_first_message_holds():
    from amrd.record.viewer import json_schema

    s = json_schema({"a": 1, "b": 2.5, "ok": True, "name": "x", "nested": {"v": [1.0, 2.0]}, "none": None,
                     "empty": [], "mixed": [1, "x"], "rows": [{"k": 1}, {"k": 2}]})
    assert s == {"type": "object", "properties": {
        "a": {"type": "number"}, "b": {"type": "number"}, "ok": {"type": "boolean"}, "name": {"type": "string"},
        "nested": {"type": "object", "properties": {"v": {"type": "array", "items": {"type": "number"}}}},
        "rows": {"type": "array", "items": {"type": "object", "properties": {"k": {"type": "number"}}}}}}
    with pytest.raises(ValueError, match="must be an object, got list"):
        json_schema([1, 2])


def test_covariance_ellipse_is_the_95_percent_contour():
    cov = np.array([[0.09, 0.0], [0.0, 0.01]])
    pts = covariance_ellipse(cov, n=360)
    # every point satisfies p^T C^-1 p = chi2(2 dof, 95 %)
    m = np.einsum("ni,ij,nj->n", pts, np.linalg.inv(cov), pts)
    assert np.allclose(m, 5.991)


def test_the_shipped_layout_shows_only_channels_the_bridge_and_recordings_have():
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    topics = set(panels["3D!amrd"]["topics"])
    for key in ("Plot!duty", "Plot!speed"):
        topics |= {p["value"].split(".", 1)[0] for p in panels[key]["paths"]}
    topics.add(panels["RosOut!log"]["topicToRender"])
    assert topics <= EXPECTED, topics - EXPECTED
    # every plotted number is a number of the JSON the bridge and the recordings write: the
    # MCU's whole feedback round, and a wheel command
    round_ = {s.name: decode_payload(i, bytes(s.payload_length)).values for i, s in FRAME_SPECS.items()}
    views = {"/mcu/feedback": mcu_feedback_view(t.McuFeedback(stamp=1.0, frames=round_)),
             "/cmd/wheels": json_view(t.WheelCommand(stamp=1.0, dc_right=1.0, dc_left=2.0))}
    for key in ("Plot!duty", "Plot!speed"):
        for p in panels[key]["paths"]:
            topic, *path = p["value"].split(".")
            node = views[topic]
            for part in path:
                assert isinstance(node, dict) and part in node, f"{p['value']}: no {part!r} in {node!r}"
                node = node[part]
            assert isinstance(node, (int, float)), f"{p['value']} is {node!r}, not a number"

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


@pytest.mark.timeout(60)
async def test_the_viewer_service_serves_the_daemons_bus():
    import websockets

    from amrd.bus import Bus
    from amrd.config import config_from_dict
    from amrd.daemon import Daemon

    endpoint, port = f"tcp/127.0.0.1:{free_tcp_port()}", free_tcp_port()
    daemon = Daemon(config_from_dict({"services": ["viewer"], "viewer": {"port": port},
                                      "bus": {"listen": [endpoint], "multicast_scouting": False}}))
    await daemon.start()
    client = Bus.client(endpoint)
    got: dict[str, object] = {}
    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
            studio = _StudioClient(ws)
            # bounded by the scans sent (the service's subscription may take a while to reach
            # the client on a loaded machine), with a wall bound far from the normal second
            deadline = time.monotonic() + 45
            i = 0
            while i < 1000 and time.monotonic() < deadline and not {"/scan", "/footprint"} <= set(got):
                client.publish("scan", _scan(200.0 + i * 0.1, n=300, seed=i))
                i += 1
                received = await studio.receive(0.2)
                if received is not None:
                    got[received[0]] = received[1]
        health = daemon.health()["viewer"]
    finally:
        client.close()
        await daemon.stop()
    assert {"/scan", "/footprint"} <= set(got), (set(got), f"{i} scans sent, {studio.frames} frames received")
    assert got["/scan"].frame_id == "laser" and health["state"] == "running"
