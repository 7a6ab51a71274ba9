"""Per-source rate limits on the command topics (bus.limits.source_rate_hz), on by default: a
client flooding ``cmd/vel/teleop`` over a real zenoh session is held to the limit, its last
command (the stop at the end of the burst) still arrives, and another client's commands on the
same topic all get through."""

from __future__ import annotations

import asyncio
import time

import pytest

from amrd.bus import Bus
from amrd.config import AmrdConfig, config_from_dict
from amrd.messages.types import VelocityCommand

from conftest import free_tcp_port


def _daemon_bus(endpoint: str, **limits) -> Bus:
    return Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False, "limits": limits}}))


PROBE_STAMP = -1.0  # the stamp of _until_subscribed's probes (the tests' own commands count from 0)


async def _until_subscribed(sub, *clients: Bus) -> None:
    """Until a probe command (stamp PROBE_STAMP) of each client reached ``sub``: its subscription
    has reached them. Bounded in probes (200, one per 50 ms each), not a fixed sleep that a
    loaded machine outlasts; 50 ms apart, so no rate limit holds a probe back."""
    for client in clients:
        for _ in range(200):
            client.publish("cmd/vel/teleop", VelocityCommand(stamp=PROBE_STAMP, v_mps=0.0, omega_radps=0.0,
                                                             source="teleop", goal_id=0))
            try:
                await sub.get(timeout=0.05)
                break
            except TimeoutError:
                continue
        else:
            raise AssertionError(f"no probe of {client!r} reached the subscription in 200 tries ({sub.stats()})")


def _stamp(msg) -> float:
    return (VelocityCommand.decode(msg) if isinstance(msg, bytes) else msg).stamp


async def _collect(sub, last_stamp: float, quiet_s: float = 10.0) -> list[tuple[float, VelocityCommand]]:
    """What ``sub`` receives, probes left out, until the command stamped ``last_stamp`` (the
    last one sent) came and then 0.3 s more (stragglers of other sources), or nothing came for
    ``quiet_s`` (far from the normal case: the failure then shows what did come)."""
    got = []
    wait_s = quiet_s
    while True:
        try:
            msg = await sub.get(timeout=wait_s)
        except TimeoutError:
            return got
        stamp = _stamp(msg)
        if stamp != PROBE_STAMP:
            got.append((time.monotonic(), msg))
        if stamp == last_stamp:
            wait_s = 0.3


@pytest.mark.timeout(60)
async def test_a_command_flood_is_coalesced_per_source_and_its_last_command_arrives():
    assert AmrdConfig().bus.limits.source_rate_hz["cmd/vel/teleop"] == 50.0  # on by default
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with _daemon_bus(endpoint) as daemon, Bus.client(endpoint) as flooder, Bus.client(endpoint) as operator:
        sub = daemon.subscribe("cmd/vel/teleop", VelocityCommand, maxsize=10000)
        assert sub.source_period_s == pytest.approx(0.02)
        await _until_subscribed(sub, flooder, operator)
        await asyncio.sleep(0.05)  # a period: the flood's first command is not held behind a probe
        probes = sub.received
        t0 = time.monotonic()
        flood = 3000
        for i in range(flood):
            flooder.publish("cmd/vel/teleop", VelocityCommand(stamp=float(i), v_mps=0.3, omega_radps=0.0, source="teleop",
                                                              goal_id=1))
            if i % 300 == 0:
                operator.publish("cmd/vel/teleop", VelocityCommand(stamp=float(i), v_mps=0.1, omega_radps=0.0,
                                                                   source="teleop", goal_id=2))
                await asyncio.sleep(0.1)  # the operator sends at 10 Hz, well under its own limit
        flooder.publish("cmd/vel/teleop", VelocityCommand(stamp=float(flood), v_mps=0.0, omega_radps=0.0, source="teleop",
                                                          goal_id=1, enabled=False, reason="release"))
        sent_s = time.monotonic() - t0
        got = await _collect(sub, float(flood))
    from_flooder = [m for _, m in got if m.goal_id == 1]
    from_operator = [m for _, m in got if m.goal_id == 2]
    assert from_flooder[-1].reason == "release" and not from_flooder[-1].enabled  # the end of the burst is never lost
    assert [m.stamp for m in from_operator] == [float(i) for i in range(0, flood, 300)]  # every one of the other client's
    # at most one per 20 ms from the flooder (+2: the first, and the last held one)
    assert len(from_flooder) <= (sent_s + 0.1) * 50 + 2, (len(from_flooder), sent_s)
    assert [m.stamp for m in from_flooder] == sorted(m.stamp for m in from_flooder)  # coalesced to the newest, in order
    st = sub.stats()
    assert st["coalesced"] + len(from_flooder) == flood + 1 and st["sources"] == 2, (st, probes)


@pytest.mark.timeout(30)
async def test_no_limit_when_switched_off_and_raw_subscriptions_see_every_message():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    # a typed subscription with the limits switched off; a raw one (what a recorder uses: lossless)
    for limits, msg_type in (({"source_rate_hz": {}}, VelocityCommand), ({}, None)):
        with _daemon_bus(endpoint, **limits) as daemon, Bus.client(endpoint) as client:
            sub = daemon.subscribe("cmd/vel/teleop", msg_type, maxsize=1000)
            assert sub.source_period_s == 0.0
            await _until_subscribed(sub, client)
            for i in range(200):
                client.publish("cmd/vel/teleop", VelocityCommand(stamp=float(i), v_mps=0.1, omega_radps=0.0, source="teleop"))
            got = await _collect(sub, 199.0)
        assert [_stamp(m) for _, m in got] == [float(i) for i in range(200)], (msg_type, len(got))


def test_bad_source_rates_are_refused():
    from amrd.config import ConfigError

    for bad, what in (({"cmd/keyboard": 0}, "must be > 0"), ({"/cmd/keyboard": 10}, "relative topic")):
        with pytest.raises(ConfigError, match=what):
            config_from_dict({"bus": {"limits": {"source_rate_hz": bad}}})
