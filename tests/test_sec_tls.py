"""Mutual TLS and access control on real zenoh sessions over loopback: the daemon's bus with
``bus.tls`` + ``bus.access`` from a certificate folder written by ``amrd certs``, clients
connecting with ``Bus.client(..., cert_file=, key_file=, ca_file=)`` as amrctl does."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest
import zenoh

from amrd.bus import Bus, BusError, NotConnected
from amrd.config import ConfigError, config_from_dict
from amrd.messages.types import KeyboardCommand, Pose, WheelCommand
from amrd.security import pki

from conftest import free_tcp_port, until_matched, wait_until


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    pki.init_ca(d)
    for name, role in (("vic", "viewer"), ("olga", "operator"), ("ada", "admin")):
        pki.issue(d, name, role)
    other = tmp_path_factory.mktemp("other_pki")  # a CA the robot does not trust
    pki.init_ca(other)
    pki.issue(other, "mallory", "admin")
    return d, other


def secure_config(d, port, **extra):
    bus = {"listen": [f"tls/127.0.0.1:{port}"],
           "tls": {"root_ca_file": str(d / "ca.pem"), "cert_file": str(d / "robot.pem"), "key_file": str(d / "robot.key")},
           "access": {"enabled": True, "clients": {"vic": "viewer", "olga": "operator", "ada": "admin"}}}
    bus.update(extra)
    return config_from_dict({"services": [], "bus": bus})


def client(d, port, name):
    return Bus.client(f"tls/127.0.0.1:{port}", cert_file=str(d / f"{name}.pem"), key_file=str(d / f"{name}.key"),
                      ca_file=str(d / "ca.pem"))


async def settle(seconds=0.3):
    await asyncio.sleep(seconds)  # declarations travel to the other side


async def test_clients_without_a_certificate_of_our_ca_are_refused(certs):
    d, other = certs
    port = free_tcp_port()
    with Bus(secure_config(d, port)):
        def raw_client(tls):
            cfg = zenoh.Config()
            cfg.insert_json5("mode", '"client"')
            cfg.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
            return zenoh.open(cfg)

        # TLS without a client certificate: the handshake fails ("CertificateRequired")
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            raw_client({"root_ca_certificate": str(d / "ca.pem")})
        # a certificate from another CA (the client trusts our robot's CA: only mTLS refuses it)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            raw_client({"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
                        "connect_certificate": str(other / "mallory.pem"), "connect_private_key": str(other / "mallory.key")})
        # the same client with our CA's certificate gets in (so the refusals above were about the certificate)
        raw_client({"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
                    "connect_certificate": str(d / "olga.pem"), "connect_private_key": str(d / "olga.key")}).close()
        # amrctl's path says what to check
        with pytest.raises(ConfigError, match="not signed by the CA"):
            Bus.client(f"tls/127.0.0.1:{port}", cert_file=str(other / "mallory.pem"), key_file=str(other / "mallory.key"),
                       ca_file=str(d / "ca.pem"))
        # plain TCP to a TLS port
        with pytest.raises(NotConnected):
            Bus.client(f"tcp/127.0.0.1:{port}")


async def test_a_viewer_watches_but_cannot_command(certs):
    d, _ = certs
    port = free_tcp_port()
    with Bus(secure_config(d, port)) as robot:
        goals = []

        async def goal(request):
            goals.append(request)
            return {"ok": True, "goal_id": 1}

        async def status(request):
            return {"ok": True, "state": "running"}

        robot.declare_queryable("goal", goal)
        robot.declare_queryable("status", status)
        keyboard = robot.subscribe("cmd/keyboard", KeyboardCommand)
        wheels = robot.subscribe("cmd/wheels", WheelCommand)
        pose = robot.subscribe("pose", Pose)
        with client(d, port, "vic") as viewer:
            seen = viewer.subscribe("pose", Pose)
            await until_matched(robot, "pose", remote_only=True)  # the robot's own subscriber matches at once
            robot.publish("pose", Pose(stamp=1.0, x=1.0, y=2.0, theta=0.0, frame_id="map"))
            assert (await seen.get(timeout=3.0)).x == 1.0  # a viewer receives
            assert (await viewer.query("status", {}, timeout=2.0))["state"] == "running"
            for _ in range(5):
                viewer.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=1, angular=0))
                viewer.publish("cmd/wheels", WheelCommand(stamp=1.0, dc_right=50.0, dc_left=50.0))
                viewer.publish("pose", Pose(stamp=2.0, x=9.0, y=9.0, theta=0.0, frame_id="map"))
                await asyncio.sleep(0.05)
            with pytest.raises(BusError, match="may this certificate.s role ask it"):  # denied: no answer
                await viewer.query("goal", {"op": "set", "x": 1.0, "y": 1.0}, timeout=1.0)
            # a request it may make, after its puts: the link delivers in order (the puts at the
            # query's priority or above, bus.qos), so whatever of them got through is in by its reply
            assert (await viewer.query("status", {}, timeout=10.0))["state"] == "running"
        assert keyboard.received == 0 and wheels.received == 0
        assert all(p.x == 1.0 for p in [pose.latest()] if p is not None) and pose.received <= 1
        assert goals == []


async def test_an_operator_drives_but_cannot_fake_the_daemons_topics(certs):
    d, _ = certs
    port = free_tcp_port()
    with Bus(secure_config(d, port)) as robot:
        async def goal(request):
            return {"ok": True, "goal_id": 7, "x": request.get("x")}

        robot.declare_queryable("goal", goal)
        keyboard = robot.subscribe("cmd/keyboard", KeyboardCommand, maxsize=64)
        wheels = robot.subscribe("cmd/wheels", WheelCommand, maxsize=64)
        own = {t: robot.subscribe(t, None, maxsize=64) for t in ("pose", "path", "map", "tf/map_odom", "health/amcl")}
        with client(d, port, "olga") as op, client(d, port, "ada") as admin:
            await until_matched(op, "cmd/keyboard")
            await until_matched(admin, "cmd/wheels")
            reply = await op.query("goal", {"op": "set", "x": 4.0, "y": 3.2}, timeout=2.0)
            assert reply == {"ok": True, "goal_id": 7, "x": 4.0}
            for _ in range(10):  # a stream of teleop commands, as amrctl teleop sends
                op.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=1, angular=0))
                op.publish("cmd/wheels", WheelCommand(stamp=1.0, dc_right=50.0, dc_left=50.0))
                for t in own:
                    op.publish_bytes(t, b"\x00")
                    admin.publish_bytes(t, b"\x00")
                admin.publish("cmd/wheels", WheelCommand(stamp=1.0, dc_right=10.0, dc_left=10.0))
                await asyncio.sleep(0.05)
            await wait_until(lambda: keyboard.received >= 10 and wheels.received >= 10, 30.0,
                             lambda: f"keyboard {keyboard.received}, wheels {wheels.received} of 10")
            await settle()  # what is refused never shows up: time for a wrong delivery to show
        assert keyboard.received == 10  # every operator command arrives
        assert wheels.received == 10 and {round(w.dc_right) for w in [wheels.latest()]} == {10}  # only the admin's
        assert {t: s.received for t, s in own.items()} == dict.fromkeys(own, 0)


async def test_loopback_sessions_get_the_local_role_only_when_configured(certs):
    d, _ = certs
    tls_port, tcp_port = free_tcp_port(), free_tcp_port()
    listen = [f"tls/127.0.0.1:{tls_port}", f"tcp/127.0.0.1:{tcp_port}"]
    for local_role, expect in ((None, 0), ("operator", 3)):
        access = {"enabled": True, "clients": {"olga": "operator"}, "local_role": local_role}
        with Bus(secure_config(d, tls_port, listen=listen, access=access)) as robot:
            keyboard = robot.subscribe("cmd/keyboard", KeyboardCommand)
            with Bus.client(f"tcp/127.0.0.1:{tcp_port}") as local:
                if expect:
                    await until_matched(local, "cmd/keyboard")
                else:
                    await settle()  # a session without a role may never learn of the subscriber
                for _ in range(3):
                    local.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=1, angular=0))
                    await asyncio.sleep(0.05)
                if expect:
                    await wait_until(lambda: keyboard.received >= expect, 30.0,
                                     lambda: f"{keyboard.received} of {expect} keyboard commands")
                await settle()
            assert keyboard.received == expect, local_role


def test_the_config_refuses_what_cannot_work(certs, tmp_path):
    d, other = certs
    port = free_tcp_port()
    with pytest.raises(ConfigError, match="needs bus.tls"):
        config_from_dict({"bus": {"listen": [f"tls/127.0.0.1:{port}"]}})
    tls = {"root_ca_file": str(d / "ca.pem"), "cert_file": str(d / "robot.pem"), "key_file": str(d / "vic.key")}
    with pytest.raises(ConfigError, match="is not the private key of"):
        config_from_dict({"bus": {"listen": [f"tls/127.0.0.1:{port}"], "tls": tls}})
    tls = {"root_ca_file": str(d / "ca.pem"), "cert_file": str(other / "robot.pem"), "key_file": str(other / "robot.key")}
    with pytest.raises(ConfigError, match="not signed by the CA"):
        config_from_dict({"bus": {"listen": [f"tls/127.0.0.1:{port}"], "tls": tls}})
    tls = {"root_ca_file": str(tmp_path / "nope.pem"), "cert_file": str(d / "robot.pem"), "key_file": str(d / "robot.key")}
    with pytest.raises(ConfigError, match="file not found"):
        config_from_dict({"bus": {"listen": [f"tls/127.0.0.1:{port}"], "tls": tls}})
    (tmp_path / "junk.pem").write_text("not a certificate")
    tls = {"root_ca_file": str(tmp_path / "junk.pem"), "cert_file": str(d / "robot.pem"), "key_file": str(d / "robot.key")}
    with pytest.raises(ConfigError, match="not a PEM certificate"):
        config_from_dict({"bus": {"listen": [f"tls/127.0.0.1:{port}"], "tls": tls}})
    with pytest.raises(ConfigError, match="only the daemon publishes"):
        config_from_dict({"bus": {"access": {"enabled": True, "roles": {"x": {"put": ["cmd/**"]}}}}})
    with pytest.raises(ConfigError, match="role 'pilot' is not defined"):
        config_from_dict({"bus": {"access": {"enabled": True, "clients": {"bob": "pilot"}}}})
    with pytest.raises(ConfigError, match="mtls"):
        config_from_dict({"bus": {"access": {"enabled": True, "clients": {"olga": "operator"}}}})


def test_an_expired_certificate_is_reported(certs, tmp_path):
    import datetime as dt

    d, _ = certs
    problems = pki.check_tls_files(str(d / "ca.pem"), str(d / "olga.pem"), str(d / "olga.key"),
                                   now=dt.datetime.now(dt.UTC) + dt.timedelta(days=pki.CERT_DAYS + 1))
    assert len(problems) == 1 and "expired on" in problems[0] and "cert_file" in problems[0]


def test_certs_cli_writes_a_folder_the_sim_can_use(tmp_path):
    d = tmp_path / "pki"
    run = [sys.executable, "-m", "amrd", "certs"]
    r = subprocess.run(run + ["init", str(d)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert {p.name for p in d.iterdir()} == {"ca.pem", "ca.key", "robot.pem", "robot.key"}
    assert (d / "ca.key").stat().st_mode & 0o077 == 0
    r = subprocess.run(run + ["init", str(d)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "refusing to replace a CA" in r.stderr
    r = subprocess.run(run + ["issue", str(d), "olga", "--role", "operator"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(run + ["issue", str(d), "robot", "--role", "admin"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "reserved" in r.stderr
    assert pki.issued_clients(d) == {"olga": "operator"}
    tls, access = pki.secure_bus_settings(d)
    assert access.enabled and access.clients == {"olga": "operator"} and tls.mtls

    import argparse

    from amrd.cli import sim as sim_cli
    from amrd.cli.main import main as amrd_main

    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    port = free_tcp_port()
    config = sim_cli.build_config(parser.parse_args(["--secure", str(d), "--listen", f"tls/127.0.0.1:{port}"]))
    assert config.bus.listen == [f"tls/127.0.0.1:{port}"] and config.bus.access.clients == {"olga": "operator"}
    with pytest.raises(ConfigError, match="--listen tls/"):
        sim_cli.build_config(parser.parse_args(["--secure", str(d)]))
    assert amrd_main(["certs", "list", str(d)]) == 0


async def test_amrctl_and_robot_client_speak_tls_with_a_certificate(certs, capsys):
    from amrd.cli.amrctl import build_parser, run_command
    from amrd.client import RobotClient
    from amrd.daemon import Daemon

    d, _ = certs
    port = free_tcp_port()
    daemon = Daemon(secure_config(d, port))
    await daemon.start()
    try:
        files = {"cert_file": str(d / "vic.pem"), "key_file": str(d / "vic.key"), "ca_file": str(d / "ca.pem")}
        async with RobotClient(f"tls/127.0.0.1:{port}", **files) as robot:
            assert (await robot.status()).state == "running"
        args = build_parser().parse_args(["--connect", f"tls/127.0.0.1:{port}", "--cert", files["cert_file"], "--key",
                                          files["key_file"], "--ca", files["ca_file"], "--retries", "0", "status"])
        assert await run_command(args) == 0
        assert "robot amr1" in capsys.readouterr().out
        args = build_parser().parse_args(["--connect", f"tls/127.0.0.1:{port}", "--retries", "0", "status"])
        assert await run_command(args) == 1
        assert "--cert FILE --key FILE --ca FILE" in capsys.readouterr().err  # says what is missing
    finally:
        await daemon.stop()


async def test_the_simulated_robot_moves_for_an_operators_teleop_and_not_for_a_viewers(tmp_path):
    """`amrd sim --secure DIR --listen tls/...`: the whole simulated robot behind mutual TLS and
    the shipped roles; the same forward key from a viewer leaves it still, from an operator it drives."""
    import argparse

    from amrd.cli import sim as sim_cli
    from amrd.simulation import sim_daemon

    d = tmp_path / "pki"
    pki.init_ca(d)
    pki.issue(d, "vic", "viewer")
    pki.issue(d, "olga", "operator")
    port = free_tcp_port()
    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    config = sim_cli.build_config(parser.parse_args(["--secure", str(d), "--listen", f"tls/127.0.0.1:{port}"]))

    def moved() -> float:
        return abs(run.world.state.x - x0) + abs(run.world.state.y - y0)

    async def drive(name, seconds, until_moved_m=None):
        """The forward key at 10 Hz for ``seconds`` of the sim's clock (or, with ``until_moved_m``,
        until the robot has moved that far: on a loaded machine the safety chain may hold it a
        while first, its scans late), then at rest again."""
        with client(d, port, name) as c:
            if name == "olga":  # an operator's first commands are not lost to a subscriber still on its way
                await until_matched(c, "cmd/keyboard")
            else:
                await asyncio.sleep(0.3)
            t_end = run.clock.now() + seconds
            while run.clock.now() < t_end and not (until_moved_m is not None and moved() > until_moved_m):
                c.publish("cmd/keyboard", KeyboardCommand(stamp=run.clock.now(), linear=1, angular=0))
                await run.clock.sleep(0.1)
        await run.clock.sleep(1.5)  # dead man and the MCU's timeout: at rest again

    async with sim_daemon(config) as run:
        x0, y0 = run.world.state.x, run.world.state.y
        await drive("vic", 2.0)
        assert moved() < 0.005  # the viewer moved nothing
        t0 = run.clock.now()
        await drive("olga", 30.0, until_moved_m=0.1)
        assert moved() > 0.1, f"the operator's teleop moved the robot {moved():.3f} m in {run.clock.now() - t0:.1f} s of the sim"


async def test_a_viewer_discovers_the_daemons_publishers_but_cannot_pose_as_one(certs):
    from amrd.bus import PUBLISHER_TOKEN

    d, _ = certs
    port = free_tcp_port()
    with Bus(secure_config(d, port)) as robot:
        robot.publish("pose", Pose(stamp=1.0, x=1.0, y=2.0, theta=0.0, frame_id="map"))
        with client(d, port, "vic") as viewer, client(d, port, "olga") as op:
            op.publish("cmd/keyboard", KeyboardCommand(stamp=1.0, linear=0, angular=0))  # declares its token
            await settle()
            seen = await viewer.discover(PUBLISHER_TOKEN, "**", timeout=1.0)
            assert robot.zid in seen.get("pose", set())
            assert "cmd/keyboard" not in seen  # the operator's token was not accepted by the daemon
