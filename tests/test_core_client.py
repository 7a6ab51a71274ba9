"""amrd.client against a loopback peer serving fake goal/pose, amrctl's pure helpers, logging."""

from __future__ import annotations

import asyncio
import io
import json
import logging

import numpy as np
import pytest

from amrd.bus import Bus, BusTimeout, NotConnected
from amrd.cli.amrctl import RateMeter, apply_key, format_message, split_keys, summarize
from amrd.client import GoalRefused, RequestFailed, RobotClient
from amrd.config import AmrdConfig, BusConfig
from amrd.log import configure_logging, get_logger
from amrd.messages import GoalRequest, KeyboardCommand, LaserScan, Pose, Refusal, StatusReply, StatusRequest

from conftest import until_matched, wait_until

STATUS_SERVICES: dict = {}


@pytest.fixture
async def robot(endpoint):
    """A peer standing in for the daemon: a planner-like goal queryable, status, and pose."""
    hub = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    goals = []

    async def goal(req: GoalRequest):
        if req.op == "set":
            if req.x > 10:
                return Refusal(error=f"goal ({req.x}, {req.y}) is outside the map", reason="off_map")
            goals.append(req)
            return {"ok": True, "goal_id": len(goals)}
        if req.op == "cancel":
            return {"ok": True, "cancelled": bool(goals)}
        return {"ok": False, "error": f"unknown op {req.op!r}", "op": req.op}  # a plain refusal map

    async def status(req):
        return StatusReply(robot_id="amr1", pid=1, state="running", uptime_s=1.0, services=dict(STATUS_SERVICES), daemon={},
                           subscriptions=[], queryables=[])

    hub.declare_queryable("goal", goal, request=GoalRequest)
    hub.declare_queryable("status", status, request=StatusRequest)
    try:
        yield hub, goals
    finally:
        hub.close()


async def test_goals_status_and_refusals(robot, endpoint):
    hub, goals = robot
    async with RobotClient(endpoint, timeout=2.0) as c:
        await until_matched(c._bus, "goal", query=True)
        assert (await c.set_goal(1.0, 2.0, 0.5)).goal_id == 1
        assert goals == [GoalRequest(op="set", x=1.0, y=2.0, theta=0.5)]
        await c.set_goal(1, 2)
        assert goals[-1].theta is None
        with pytest.raises(GoalRefused, match=r"goal: goal \(11.0, 0.0\) is outside the map") as ei:
            await c.set_goal(11, 0)
        assert ei.value.reply["ok"] is False and ei.value.reply["_s"] == "amrd/Refusal"
        assert ei.value.refusal == Refusal(error="goal (11.0, 0.0) is outside the map", reason="off_map")
        assert (ei.value.reason, ei.value.field) == ("off_map", None)
        assert (await c.cancel_goal()).cancelled is True
        with pytest.raises(RequestFailed, match="unknown op 'status'") as failed:
            await c.goal_status()
        # a handler's plain refusal map leaves the bus as the typed Refusal it holds
        assert failed.value.reply["_s"] == "amrd/Refusal"
        assert (failed.value.reason, failed.value.detail) == ("refused", {"op": "status"})
        assert (await c.status()).state == "running"
        with pytest.raises(ValueError, match="x must be a finite number"):
            await c.set_goal(float("nan"), 0)
        with pytest.raises(ValueError, match="y must be a finite number, got '1.0'"):
            await c.set_goal(0, "1.0")
        with pytest.raises(ValueError, match="never a path"):
            await c.save_map("../etc/passwd")


async def test_pose_subscribe_and_keyboard(robot, endpoint):
    hub, _ = robot
    kb = hub.subscribe("cmd/keyboard", KeyboardCommand, maxsize=4)
    async with RobotClient(endpoint, timeout=0.3) as c:
        with pytest.raises(BusTimeout, match="no pose received on 'pose' within 0.3 s"):
            await c.pose()
        await until_matched(hub, "pose")
        hub.publish("pose", Pose(stamp=1.0, frame_id="map", x=1.0, y=2.0, theta=0.1))
        p = await c.pose(timeout=2.0)
        assert p.xyt == (1.0, 2.0, 0.1) and (await c.pose()).x == 1.0  # the latest, without waiting

        received = []

        async def take():
            async for m in c.subscribe("pose"):
                received.append(m.x)
                if len(received) == 2:
                    return

        def pose_subscriptions() -> int:
            return sum(s.topic == "pose" for s in c._bus.subscriptions())

        declared = pose_subscriptions()
        task = asyncio.create_task(take())
        # the iterator declares its subscription on its first step; the hub already knows this
        # session's subscriber of pose (c.pose()'s), and the session hands a put to each of them
        await wait_until(lambda: pose_subscriptions() == declared + 1, 30.0, "the iterator's subscription")
        for x in (5.0, 6.0):
            hub.publish("pose", Pose(stamp=1.0, frame_id="map", x=x, y=0.0, theta=0.0))
        await asyncio.wait_for(task, 3)
        assert received == [5.0, 6.0]

        await until_matched(c._bus, "cmd/keyboard")
        c.send_keyboard(1, -1)
        m = await kb.get(timeout=2)
        assert (m.linear, m.angular) == (1, -1)
        with pytest.raises(ValueError, match="linear must be -1, 0 or 1"):
            c.send_keyboard(2, 0)


async def test_not_connected_errors(endpoint):
    c = RobotClient(endpoint)
    with pytest.raises(NotConnected, match="call 'await client.connect\\(\\)'"):
        await c.status()
    with pytest.raises(NotConnected, match=f"cannot reach {endpoint}"):
        await c.connect()


def test_teleop_keys():
    s = (0, 0)
    s = apply_key(s, "w")
    assert s == (1, 0)
    assert apply_key(s, "w") == (1, 0)             # saturates at +1
    assert apply_key(s, "s") == (0, 0)             # back from forward: stop first
    assert apply_key(s, "\x1b[D") == (1, 1)        # left arrow: turn counter-clockwise
    assert apply_key((1, 1), " ") == (0, 0)
    assert apply_key((1, 1), "x") == (1, 1)        # unknown keys change nothing
    assert apply_key((1, 1), "q") is None
    assert split_keys("w\x1b[Aa ") == ["w", "\x1b[A", "a", " "]


def test_tap_formatting_and_rates():
    n = 1600
    scan = LaserScan(stamp=1.25, angle=np.linspace(-3, 3, n, dtype=np.float32), range=np.full(n, 2.0, np.float32),
                     quality=np.zeros(n, np.uint8), time_offset=np.zeros(n, np.float32))
    line = format_message("scan", scan, 14.87)
    topic, rate, unit, schema, body = line.split(None, 4)
    assert (topic, rate, unit, schema) == ("scan", "14.9", "Hz", "amrd/LaserScan")
    fields = json.loads(body)
    assert fields["range"] == {"shape": [1600], "dtype": "float32", "min": 2.0, "max": 2.0}
    assert summarize(np.eye(2)) == [[1.0, 0.0], [0.0, 1.0]]
    assert summarize(float("nan")) == "nan"
    r = RateMeter(window_s=2.0)
    assert r.tick("a", 0.0) is None
    for i in range(1, 11):
        rate = r.tick("a", i * 0.1)
    assert rate == pytest.approx(10.0)
    assert r.tick("b", 0.5) is None  # per topic


def test_json_logs_one_object_per_line_with_traceback():
    buf = io.StringIO()
    configure_logging("info", "json", stream=buf)
    try:
        log = get_logger("amrd.test", service="lidar")
        log.debug("hidden")
        log.info("scan rate", rate_hz=14.9)
        try:
            raise ValueError("bad frame")
        except ValueError:
            log.exception("decoder failed")
        logging.getLogger("asyncio").warning("from the stdlib")
        lines = [json.loads(line) for line in buf.getvalue().splitlines()]
    finally:
        configure_logging("warning", "console", stream=io.StringIO())
    assert [x["event"] for x in lines] == ["scan rate", "decoder failed", "from the stdlib"]
    assert lines[0]["service"] == "lidar" and lines[0]["level"] == "info" and lines[0]["timestamp"].endswith("Z")
    assert "ValueError: bad frame" in lines[1]["exception"]
    assert lines[2]["logger"] == "asyncio"


def test_log_level_and_format_validation():
    with pytest.raises(ValueError, match="log level must be one of"):
        configure_logging("loud")
    with pytest.raises(ValueError, match="log format must be auto, json or console"):
        configure_logging("info", "xml")


async def test_amrctl_commands_exit_codes_and_messages(robot, endpoint, capsys):
    from amrd.cli.amrctl import build_parser, run_command

    def args(*a):
        return build_parser().parse_args(["--connect", endpoint, "--retries", "0", "--timeout", "0.5", *a])

    await asyncio.sleep(0.1)
    assert await run_command(args("goal", "1", "2", "0.5", "--no-wait")) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["ok"] is True and printed["goal_id"] == 1
    assert await run_command(args("goal", "12", "0")) == 1
    assert capsys.readouterr().err.strip() == "amrctl: goal refused: goal (12.0, 0.0) is outside the map (reason: off_map)"
    assert await run_command(args("pose")) == 1
    assert "amrctl: timed out: no pose received on 'pose' within 0.5 s" in capsys.readouterr().err
    assert await run_command(args("map", "save", "office")) == 1
    assert "nobody serves 'map/save'" in capsys.readouterr().err
    assert await run_command(args("cancel")) == 0
    assert json.loads(capsys.readouterr().out)["cancelled"] is True


async def test_amrctl_teleop_on_a_terminal_publishes_keyboard_commands(endpoint):
    """amrctl teleop in its own process, its stdin a pseudo-terminal the test types into."""
    import os
    import pty
    import subprocess
    import sys
    import time

    hub = Bus(AmrdConfig(services=[], bus=BusConfig(listen=[endpoint])))
    master, slave = pty.openpty()
    proc = None
    try:
        sub = hub.subscribe("cmd/keyboard", KeyboardCommand, maxsize=1000)
        proc = subprocess.Popen([sys.executable, "-m", "amrd.cli.amrctl", "--connect", endpoint, "--retries", "0",
                                 "teleop", "--rate", "20"], stdin=slave, stdout=slave, stderr=slave)
        seen: list[tuple[int, int]] = []

        async def until_seen(cmd, timeout=20.0):
            t_end = time.monotonic() + timeout
            while cmd not in seen[-3:]:
                assert time.monotonic() < t_end, f"never saw {cmd}; got {seen[-10:]}"
                m = await sub.get(timeout=max(0.01, t_end - time.monotonic()))
                seen.append((m.linear, m.angular))

        await until_seen((0, 0))          # re-sent at the rate while idle
        os.write(master, b"w")
        await until_seen((1, 0))
        os.write(master, b"\x1b[D")       # left arrow
        await until_seen((1, 1))
        os.write(master, b" ")
        await until_seen((0, 0))
        os.write(master, b"s")
        await until_seen((-1, 0))
        os.write(master, b"q")
        rc = await asyncio.to_thread(proc.wait, 20)
        assert rc == 0
        # quitting stops the robot: its last command (on its way when the process ended) is a stop
        t_end = time.monotonic() + 20.0
        while seen[-1] != (0, 0):
            assert time.monotonic() < t_end, f"no stop after quitting; got {seen[-10:]}"
            m = await sub.get(timeout=max(0.01, t_end - time.monotonic()))
            seen.append((m.linear, m.angular))
        while sub.pending():
            m = await sub.get(timeout=1)
            seen.append((m.linear, m.angular))
        assert seen[-1] == (0, 0), seen[-10:]
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        os.close(master)
        os.close(slave)
        hub.close()


async def test_amrctl_status_check_exit_code(robot, endpoint, capsys, monkeypatch):
    from amrd.cli.amrctl import build_parser, run_command

    def args(*a):
        return build_parser().parse_args(["--connect", endpoint, "--retries", "0", *a])

    await asyncio.sleep(0.1)
    monkeypatch.setitem(STATUS_SERVICES, "lidar", {"state": "degraded", "restarts": 0, "last_error": "no scans"})
    assert await run_command(args("status", "--check")) == 0
    assert "lidar          degraded" in capsys.readouterr().out
    monkeypatch.setitem(STATUS_SERVICES, "amcl", {"state": "failed", "restarts": 5, "last_error": "run(): boom"})
    assert await run_command(args("status", "--check")) == 3
    assert capsys.readouterr().err.strip() == "amrctl: not running: amcl failed"
    assert await run_command(args("status")) == 0  # without --check the state is information only


async def test_amrctl_tap_prints_decoded_lines_and_malformed_payloads(robot, endpoint, capsys):
    from amrd.cli.amrctl import build_parser, run_command

    hub, _ = robot

    async def feed():
        await until_matched(hub, "pose")  # tap's subscriber, declared once it has connected
        hub.publish("pose", Pose(stamp=1.0, frame_id="map", x=1.5, y=0.0, theta=0.0))
        hub.publish_bytes("pose", b"\xc1 not msgpack")
        hub.publish("pose", Pose(stamp=1.1, frame_id="map", x=1.6, y=0.0, theta=0.0))

    args = build_parser().parse_args(["--connect", endpoint, "--retries", "0", "tap", "pose", "--count", "3", "--duration", "10", "--json"])
    feeder = asyncio.create_task(feed())
    assert await run_command(args) == 0
    await feeder
    lines = capsys.readouterr().out.splitlines()
    assert json.loads(lines[0])["fields"]["x"] == 1.5 and json.loads(lines[0])["schema"] == "amrd/Pose"
    assert lines[1].startswith("pose") and "MALFORMED (13 bytes): not a msgpack payload: FormatError" in lines[1]
    assert json.loads(lines[2])["rate_hz"] is not None


def test_the_client_side_defaults_are_the_daemon_config_defaults(monkeypatch):
    """The client library and the tools do not import the config (about a second of start-up for
    every tool on this machine), so their defaults for the robot id, the key prefix, the query
    timeout and the endpoint repeat the config's; this keeps them equal."""
    import inspect

    from amrd.bus import DEFAULT_ENDPOINT
    from amrd.cli.amrctl import build_parser

    cfg = AmrdConfig()
    for fn in (RobotClient.__init__, Bus.client):
        params = inspect.signature(fn).parameters
        assert params["robot_id"].default == cfg.robot_id, fn
        assert params["key_prefix"].default == cfg.bus.key_prefix, fn
    assert inspect.signature(RobotClient.__init__).parameters["timeout"].default == cfg.bus.query_timeout_s
    assert inspect.signature(Bus.client).parameters["query_timeout_s"].default == cfg.bus.query_timeout_s
    assert DEFAULT_ENDPOINT == cfg.bus.listen[0]
    for var in ("AMRD_ROBOT", "AMRD_CONNECT"):
        monkeypatch.delenv(var, raising=False)
    args = build_parser().parse_args(["status"])
    assert (args.robot, args.prefix, args.timeout, args.connect) == (cfg.robot_id, cfg.bus.key_prefix,
                                                                    cfg.bus.query_timeout_s, cfg.bus.listen[0])
