"""Every amrctl command and the matching ``amrd.client`` call against one real daemon in the
simulated world (``amrd sim`` in a subprocess, reused by the whole module), plus the no-daemon
case and ``amrd mcu monitor | head``."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import subprocess
import sys
import time

import pytest

from amrd.bus import BusError, BusTimeout, NotConnected
from amrd.cli.amrctl import main as amrctl_main
from amrd.cli.amrctl import parse_request, status_reason
from amrd.client import RequestFailed, RobotClient, RobotClientSync
from amrd.messages.queries import Refusal

from conftest import REPO, free_tcp_port, stop_process

START = (0.0, 0.0, 0.0)  # etc/sim.yaml's sim.start: the pose set is the true one


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """``amrd sim`` (no goal) listening on a fresh port, run from a folder outside the repo."""
    cwd = tmp_path_factory.mktemp("sim")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    log = open(cwd / "sim.log", "w")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("NOTIFY_SOCKET", None)
    p = subprocess.Popen([sys.executable, "-m", "amrd", "sim", "--listen", endpoint, "--log-level", "warning"],
                         stdout=log, stderr=subprocess.STDOUT, cwd=cwd, env=env)
    try:
        deadline = time.monotonic() + 120
        while True:  # up once every service started: amrd sim prints its first line after daemon.start()
            text = (cwd / "sim.log").read_text()
            if "amrd sim: robot" in text:
                break
            assert p.poll() is None, f"amrd sim exited {p.returncode}:\n{text}"
            assert time.monotonic() < deadline, f"amrd sim not up in 120 s:\n{text}"
            time.sleep(0.2)
        yield endpoint, cwd
    finally:
        stop_process(p, 15)
        log.close()


def amrctl(endpoint: str, *args: str) -> subprocess.CompletedProcess[str]:
    """amrctl's main() in this process (a subprocess per command would spend a second each
    importing numpy and zenoh); the pipe and --help tests below run the real executable."""
    out, err = io.StringIO(), io.StringIO()
    # the replies are under test, not amrctl's 2 s default, which a loaded 2-core machine's sim
    # daemon (every service of the robot in one process) can miss
    timeout = [] if "--timeout" in args else ["--timeout", "10"]
    argv = ["--connect", endpoint, *timeout, *args]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = amrctl_main(argv)
        except SystemExit as exc:  # argparse usage errors
            rc = exc.code
    return subprocess.CompletedProcess(argv, rc, out.getvalue(), err.getvalue())


def test_status_shows_a_reason_column(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "status")
    assert r.returncode == 0, r.stderr
    header = r.stdout.splitlines()[1]
    assert header.split() == ["service", "state", "restarts", "reason"]
    names = [line.split()[0] for line in r.stdout.splitlines()[2:]]
    assert {"lidar", "amcl", "scan_matcher", "map_server"} <= set(names)
    full = json.loads(amrctl(endpoint, "status", "--json").stdout)
    for name, h in full["services"].items():  # the column is the reply's own reason, never empty for degraded
        line = next(ln for ln in r.stdout.splitlines()[2:] if ln.split()[0] == name)
        # (the two status calls are apart in time: a loaded machine can change a state between them)
        if h["state"] == "degraded" and h["counters"].get("degraded_reason") and line.split()[1] == "degraded":
            assert h["counters"]["degraded_reason"] in line


def test_status_reason_rules():
    assert status_reason({"state": "degraded", "counters": {"degraded_reason": "no scans received"}}) == "no scans received"
    assert status_reason({"state": "degraded", "last_error": "bad frame", "counters": {"degraded_reason": "slow"}}) == \
        "slow (last error: bad frame)"
    assert status_reason({"state": "failed", "last_error": "boom", "counters": {}}) == "boom"
    assert status_reason({"state": "running"}) == ""


def test_pose_set_global_localization_and_pose(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "localize", "--global")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True, r.stderr
    r = amrctl(endpoint, "pose", "set", *map(str, START), "--std", "0.1", "0.05")
    assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True, r.stderr
    r = amrctl(endpoint, "pose", "set", "1", "1", "nan")
    assert r.returncode == 1 and "theta must be a finite number" in r.stderr
    r = amrctl(endpoint, "pose", "set", "1", "1", "0", "--std", "-1", "0.1")
    assert r.returncode == 1 and "standard deviations must be > 0" in r.stderr
    r = amrctl(endpoint, "localize")
    assert r.returncode == 2 and "--global" in r.stderr
    r = amrctl(endpoint, "pose")
    assert r.returncode == 0 and r.stdout.startswith("x="), r.stderr


def test_map_list_load_and_save_in_odometry_mode(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "map", "list")
    assert r.returncode == 0, r.stderr
    rows = {line[2:].split()[0]: line for line in r.stdout.splitlines()}
    assert {"seed_room", "hospital_floor"} <= set(rows)
    assert rows["seed_room"].startswith("* ")  # the current map
    r = amrctl(endpoint, "map", "load", "seed_room")
    assert r.returncode == 0 and json.loads(r.stdout)["name"] == "seed_room", r.stderr
    r = amrctl(endpoint, "map", "load", "seed_rom")
    assert r.returncode == 1 and "no map named 'seed_rom'" in r.stderr and "seed_room" in r.stderr
    r = amrctl(endpoint, "map", "save", "office")
    assert r.returncode == 1
    assert "the scan matcher is not in mapping mode (slam.mode: odometry)" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_topics_lists_type_rate_and_publishers(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "topics", "--json", "--window", "1.5")
    assert r.returncode == 0, r.stderr
    topics = {t["topic"]: t for t in json.loads(r.stdout)}
    scan = topics["scan"]
    assert scan["type"] == "amrd/LaserScan" and scan["publishers"] == 1 and 3.0 < scan["rate_hz"] < 30.0, scan
    assert topics["health/lidar"]["type"] == "amrd/Health"
    # a topic declared but silent in the window still shows, with its publisher
    assert all(t["publishers"] >= 1 for name, t in topics.items() if name.startswith("health/"))
    r = amrctl(endpoint, "topics", "health/*", "--window", "1")
    lines = r.stdout.splitlines()
    assert r.returncode == 0 and lines[0].split() == ["topic", "type", "rate", "publishers"]
    assert all(line.startswith("health/") for line in lines[1:]) and len(lines) > 3


def test_call_any_service(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "call", "status")
    assert r.returncode == 0 and json.loads(r.stdout)["robot_id"] == "amr1", r.stderr
    r = amrctl(endpoint, "call", "goal", '{"op": "status"}')
    assert r.returncode == 0 and json.loads(r.stdout)["ok"] is True, r.stderr
    r = amrctl(endpoint, "call", "map")  # bytes in the reply are summarised, not dumped
    assert r.returncode == 0 and "bytes>" in json.loads(r.stdout)["map"]
    r = amrctl(endpoint, "call", "goal", '{"op": "fly"}')
    assert r.returncode == 1 and "refused" in r.stderr
    r = amrctl(endpoint, "call", "stauts")
    assert r.returncode == 1 and "nobody serves 'stauts'" in r.stderr and "status" in r.stderr.split("services:")[1]
    r = amrctl(endpoint, "call", "status", "[1, 2]")
    assert r.returncode == 2 and "must be a JSON object" in r.stderr
    with pytest.raises(ValueError, match="not JSON"):
        parse_request("{op: status}")


def test_tap_warns_about_a_key_nobody_publishes(daemon):
    endpoint, _ = daemon
    r = amrctl(endpoint, "tap", "scna", "--duration", "3.5")
    assert r.returncode == 0 and r.stdout == ""
    assert "nothing on 'scna' for 2 s and no publisher declares it; did you mean 'scan'?" in r.stderr, r.stderr
    r = amrctl(endpoint, "tap", "scan", "--count", "2", "--duration", "10")
    assert r.returncode == 0 and "nothing on" not in r.stderr


def test_tap_into_a_closed_pipe_ends_without_a_traceback(daemon):
    endpoint, _ = daemon
    p = subprocess.Popen([sys.executable, "-m", "amrd.cli.amrctl", "--connect", endpoint, "tap", "scan"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=REPO)
    try:
        assert p.stdout.readline().startswith(b"scan")
        p.stdout.close()  # what `| head -1` does after its line
        rc = p.wait(timeout=20)
    finally:
        if p.poll() is None:
            p.kill()
    err = p.stderr.read().decode()
    assert rc == 141 and "Traceback" not in err, err


async def test_python_client_the_same_operations(daemon):
    endpoint, _ = daemon
    async with RobotClient(endpoint, timeout=5.0) as robot:
        await robot.set_initial_pose(*START)  # Done, or RequestFailed
        maps = await robot.list_maps()
        assert maps.current == "seed_room" and "hospital_floor" in {m["name"] for m in maps.maps}
        services = await robot.services()
        assert {"status", "goal", "map/load", "map/list", "amcl/initial_pose"} <= set(services)
        with pytest.raises(RequestFailed, match="not in mapping mode"):
            await robot.save_map("office")
        with pytest.raises(ValueError, match="go together"):
            await robot.set_initial_pose(1, 1, 0, std_xy_m=0.1)
        with pytest.raises(BusError, match="nobody serves 'nope'.*services: "):
            await robot.call("nope")
        infos = {i.topic: i for i in await robot.topics(1.0)}
        assert infos["scan"].messages > 0 and infos["scan"].publishers == 1


async def test_sync_client_works_inside_a_running_loop(daemon):
    """As in a Jupyter cell: an event loop already runs in this thread."""
    endpoint, _ = daemon
    asyncio.get_running_loop()
    with RobotClientSync(endpoint, timeout=5.0) as robot:
        assert robot.status().robot_id == "amr1"
        assert robot.call("goal", {"op": "status"})["ok"] is True
        scans = []
        for scan in robot.subscribe("scan", timeout=5.0):
            scans.append(scan)
            if len(scans) == 2:
                break
        assert scans[0]._schema == "amrd/LaserScan"
        with pytest.raises(BusTimeout, match="no message on 'scna' within 0.3 s"):
            next(iter(robot.subscribe("scna", timeout=0.3)))
        robot.send_keyboard(0, 0)
    with pytest.raises(NotConnected, match="closed"):
        robot.status()


def test_no_daemon_one_line_at_once():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    r = amrctl(endpoint, "status")
    assert r.returncode == 1
    assert r.stderr.strip().splitlines() == [
        f"amrctl: cannot reach {endpoint}: Unable to connect to any of [Single({endpoint})] "
        "(is the daemon running and listening there?)"]


async def test_client_no_daemon_error_within_a_second():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    async with asyncio.timeout(1.0):  # the bound for "no daemon answers"
        with pytest.raises(NotConnected, match="cannot reach"):
            await RobotClient(endpoint).connect()


def test_help_documents_exit_codes_and_completion_script():
    r = subprocess.run([sys.executable, "-m", "amrd.cli.amrctl", "--help"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "exit codes:" in r.stdout and "141" in r.stdout and "status --check" in r.stdout
    r = subprocess.run([sys.executable, "-m", "amrd.cli.amrctl", "--print-completion", "bash"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and "complete" in r.stdout
    for word in ("topics", "localize", "call", "--window"):
        assert word in r.stdout


def test_mcu_monitor_into_a_closed_pipe_ends_without_a_traceback(tmp_path):
    link = str(tmp_path / "mcu-uart")
    emu = subprocess.Popen([sys.executable, "-m", "amrd", "emulate", "mcu", "--link", link],
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    try:
        assert emu.stdout.readline().startswith(b"uart: ")
        emu.stdin.write(b"0b 01 01 00\n")  # the MCU answers with feedback frames
        emu.stdin.flush()
        mon = subprocess.Popen([sys.executable, "-m", "amrd", "mcu", "monitor", "--port", link],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            assert mon.stdout.readline()
            mon.stdout.close()
            rc = mon.wait(timeout=20)
        finally:
            if mon.poll() is None:
                mon.kill()
        err = mon.stderr.read().decode()
        assert rc == 141 and "Traceback" not in err and "BrokenPipeError" not in err, err
    finally:
        stop_process(emu, 10)


MALFORMED = {  # one malformed request per queryable of the daemon: the refusal's reason, field and words
    "goal": ({"op": "set", "x": "one", "y": 0.0}, "bad_request", "x", "amrd/GoalRequest.x: expected a number"),
    "plan": ({"start": [0.0, 0.0], "goal": [1.0]}, "bad_request", "goal", "amrd/PlanRequest.goal: expected 2 numbers"),
    "map": ({"bogus": 1}, "bad_request", "bogus", "amrd/MapRequest: unknown key(s) ['bogus']"),
    "map/list": ({"bogus": 1}, "bad_request", "bogus", "amrd/MapListRequest: unknown key(s) ['bogus']"),
    "map/load": ({"name": 7}, "bad_request", "name", "amrd/MapLoadRequest.name: expected a string"),
    "map/save": ({"name": "../escape"}, "bad_request", "name", "amrd/MapSaveRequest.name: name must be"),
    "amcl/initial_pose": ({"x": 0.0, "y": 0.0, "theta": float("nan")}, "not_a_number", "theta",
                          "amrd/InitialPoseRequest.theta: must be finite"),
    "amcl/global_localization": ({"now": True}, "bad_request", "now", "an empty request"),
    "cmd/stop": ({"op": "halt"}, "bad_request", "op", "amrd/StopRequest.op: op must be status, engage, release"),
    "status": ({"service": 3}, "bad_request", "service", "amrd/StatusRequest.service: expected a string"),
}


async def test_a_malformed_request_to_each_queryable_gets_an_error_naming_the_field(daemon):
    from amrd.messages import QUERIES

    endpoint, _ = daemon
    assert set(MALFORMED) == set(QUERIES)
    async with RobotClient(endpoint, timeout=5.0) as robot:
        assert set(QUERIES) <= set(await robot.services())
        for topic, (request, reason, field, words) in MALFORMED.items():
            with pytest.raises(RequestFailed) as refused:
                await robot.call(topic, request)
            reply, refusal = refused.value.reply, refused.value.refusal
            assert reply["ok"] is False and reply["_s"] == Refusal._schema, (topic, reply)  # typed on the wire
            assert (refusal.reason, refusal.field) == (reason, field), (topic, refusal)
            assert refusal.error.startswith(f"{topic}: ") and words in refusal.error, (topic, refusal)
            assert str(refused.value) == refusal.error  # the topic said once
        status = await robot.status()  # the daemon kept running, and counted each one
        assert status.state == "running"
        counted = {q["topic"]: q["bad_requests"] for q in status.queryables}
        assert all(counted.get(t, 0) >= 1 for t in QUERIES), counted
        assert (await robot.call("cmd/stop", {"op": "status"}))["stop_latched"] is False
        # what a read-only request gets back decodes as the queryable's reply type
        for topic, request in (("status", {}), ("map", {}), ("map/list", {}), ("cmd/stop", {"op": "status"}),
                               ("goal", {"op": "status"})):
            reply = await robot.call(topic, request)
            typed = QUERIES[topic][1].from_wire(reply)
            assert reply["_s"] == typed._schema, (topic, reply)
