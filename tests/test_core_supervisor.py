"""Supervision in-process: crash -> restart with backoff -> failed, stop order, stop timeout,
health on the bus, the status queryable, READY after every start."""

from __future__ import annotations

import asyncio
import time
from typing import ClassVar

import pytest

from amrd.bus import Bus
from amrd.config import AmrdConfig, BusConfig, SupervisorConfig
from amrd.daemon import Daemon
from amrd.messages import Health, Refusal
from amrd.service import Service
from amrd.services import REGISTRY
from amrd.services.crashy import CrashyService

from conftest import LoopLag, until_matched, wait_until

EVENTS: list[tuple[str, str]] = []


class Recorder(Service):
    """Records its lifecycle in EVENTS; subscribes so scope cleanup can be checked."""

    kind = "recorder"

    async def start(self) -> None:
        EVENTS.append((self.name, "start"))
        self.sub = self.bus.subscribe(f"{self.name}/in", maxsize=4)

    async def run(self) -> None:
        EVENTS.append((self.name, "run"))
        await asyncio.Event().wait()

    async def stop(self) -> None:
        EVENTS.append((self.name, "stop"))


class SlowStop(Recorder):
    async def stop(self) -> None:
        EVENTS.append((self.name, "stop"))
        await asyncio.sleep(30)


class FailStart(Service):
    async def start(self) -> None:
        raise OSError("device /dev/nothing missing")

    async def run(self) -> None:  # pragma: no cover
        pass


class Finishes(Service):
    async def run(self) -> None:
        self.health.set("done", True)


@pytest.fixture
def registry(monkeypatch):
    EVENTS.clear()
    for name, cls in (("rec_a", Recorder), ("rec_b", Recorder), ("rec_c", Recorder), ("slow_stop", SlowStop),
                      ("fail_start", FailStart), ("finishes", Finishes)):
        monkeypatch.setitem(REGISTRY, name, f"{__name__}:{cls.__name__}")
    return REGISTRY


def make_config(endpoint: str, services: list[str], **sup) -> AmrdConfig:
    params = dict(backoff_initial_s=0.05, backoff_max_s=0.2, max_restarts=3, window_s=30.0,
                  health_period_s=0.1, stop_timeout_s=0.5)
    params.update(sup)
    return AmrdConfig(services=services, bus=BusConfig(listen=[endpoint]), supervisor=SupervisorConfig(**params))


async def test_start_order_reverse_stop_and_scope_cleanup(registry, endpoint):
    d = Daemon(make_config(endpoint, ["rec_a", "rec_b", "rec_c"]))
    try:
        await asyncio.wait_for(d.start(), 10)
        assert [e for e in EVENTS if e[1] == "start"] == [("rec_a", "start"), ("rec_b", "start"), ("rec_c", "start")]
        assert {n: h["state"] for n, h in d.health().items()} == {"rec_a": "running", "rec_b": "running", "rec_c": "running"}
        assert sorted(s.topic for s in d.bus.subscriptions()) == ["rec_a/in", "rec_b/in", "rec_c/in"]
        assert isinstance(d.service("rec_b"), Recorder)
        with pytest.raises(KeyError, match="no service 'nope'"):
            d.service("nope")
    finally:
        await asyncio.wait_for(d.stop(), 10)
    assert [e[0] for e in EVENTS if e[1] == "stop"] == ["rec_c", "rec_b", "rec_a"]
    assert d.bus.closed


async def test_crash_restarts_with_backoff_then_failed(registry, endpoint):
    cfg = make_config(endpoint, ["crashy", "rec_a"], max_restarts=3)
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.05}})
    try:
        await asyncio.wait_for(d.start(), 10)
        await wait_until(lambda: d.health()["crashy"]["state"] == "failed", 15, "crashy to be marked failed")
        h = d.health()["crashy"]
        # max_restarts=3: crashes 1..3 are restarted, the 4th within the window marks it failed
        assert h["restarts"] == 3
        assert h["counters"]["crashes"] == 4
        assert h["counters"]["runs"] == 4
        assert h["counters"]["stops"] == 4  # stop() is called on every crashed instance
        assert "run(): CrashyCrash: crashing on purpose after 0.05 s" == h["last_error"]
        assert d.health()["rec_a"]["state"] == "running"  # a crashing neighbour does not disturb it
        # the restarted instance re-subscribed; only the live subscriptions remain declared
        assert [s.topic for s in d.bus.subscriptions() if s.owner == "crashy"] == []
    finally:
        await asyncio.wait_for(d.stop(), 10)


def _kernel(a):  # compiled afresh by each numba.njit() of it: a cache that holds nothing
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * a[i] - i
    return s


class CompilesInStart(Service):
    """A start() that compiles numba kernels for COMPILE_S, as a cold cache does in a warm-up."""

    COMPILE_S = 3.0

    async def start(self) -> None:
        import numba
        import numpy as np

        def compile_cold() -> int:
            n, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < self.COMPILE_S:
                numba.njit(cache=False)(_kernel)(np.arange(3.0))
                n += 1
            return n

        self.health.set("compiles", await asyncio.to_thread(compile_cold))

    async def run(self) -> None:
        await asyncio.Event().wait()


class SleepsInStart(Service):
    async def start(self) -> None:
        await asyncio.sleep(30)

    async def run(self) -> None:  # pragma: no cover
        pass


async def test_numba_compiling_in_start_does_not_count_against_start_timeout_s(registry, endpoint, monkeypatch):
    """A cold numba cache compiles in start() for longer than start_timeout_s (a minute on a
    loaded machine): the start is slow, not hung, and is not restarted; a start that waits for
    something else as long still times out."""
    monkeypatch.setitem(REGISTRY, "compiles", f"{__name__}:CompilesInStart")
    monkeypatch.setitem(REGISTRY, "sleeps", f"{__name__}:SleepsInStart")
    d = Daemon(make_config(endpoint, ["compiles", "sleeps"], start_timeout_s=1.0, max_restarts=0))
    try:
        await asyncio.wait_for(d.start(), 60)
        h = d.health()["compiles"]
        assert h["state"] == "running" and h["counters"]["crashes"] == 0, h
        assert h["counters"]["compiles"] >= 2 and h["counters"]["start_compile_s"] >= 0.8 * CompilesInStart.COMPILE_S, h
        s = d.health()["sleeps"]
        assert s["state"] == "failed" and s["last_error"] == "start(): TimeoutError: start() did not finish within 1 s", s
    finally:
        await asyncio.wait_for(d.stop(), 10)


class TimedCrashy(CrashyService):
    """The crashy service, noting when each of its starts began (the supervisor's restart
    times themselves, not when a poll saw them)."""

    starts: ClassVar[list[float]] = []

    async def start(self) -> None:
        TimedCrashy.starts.append(time.monotonic())
        await super().start()


async def test_backoff_grows_exponentially(registry, endpoint, monkeypatch):
    monkeypatch.setitem(REGISTRY, "timed_crashy", f"{__name__}:TimedCrashy")
    monkeypatch.setattr(TimedCrashy, "starts", [])
    cfg = make_config(endpoint, ["timed_crashy"], backoff_initial_s=0.1, backoff_factor=2.0, backoff_max_s=10.0,
                      max_restarts=10)
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.0}})
    starts = TimedCrashy.starts
    try:
        async with LoopLag() as lag:
            await asyncio.wait_for(d.start(), 10)
            # the first start and three restarts: 0.7 s of backoff
            await wait_until(lambda: len(starts) >= 4, 30, lambda: f"four starts, seen {len(starts)}")
    finally:
        await asyncio.wait_for(d.stop(), 10)
    gaps = [b - a for a, b in zip(starts, starts[1:4])]
    # delays 0.1, 0.2, 0.4 s (crash n in the window waits initial * factor**(n-1))
    late_s = lag.quantile(1.0)  # how late this loop ran: a restart is late by that, never early
    for gap, want in zip(gaps, (0.1, 0.2, 0.4)):
        # never sooner than the backoff (so a constant or linear backoff fails), later only by
        # the loop's lateness on a loaded machine (so a factor of 3 fails)
        assert want * 0.9 <= gap <= want + 0.05 + 2 * late_s, (gaps, late_s)


async def test_failed_start_is_a_crash_and_does_not_block_the_others(registry, endpoint):
    d = Daemon(make_config(endpoint, ["fail_start", "rec_a"], max_restarts=1))
    try:
        await asyncio.wait_for(d.start(), 10)
        assert d.health()["rec_a"]["state"] == "running"
        await wait_until(lambda: d.health()["fail_start"]["state"] == "failed", 10, "fail_start failed")
        assert d.health()["fail_start"]["last_error"] == "start(): OSError: device /dev/nothing missing"
    finally:
        await asyncio.wait_for(d.stop(), 10)


async def test_unimportable_service_is_reported_failed(registry, endpoint, monkeypatch):
    monkeypatch.setitem(REGISTRY, "ghost", "amrd.services.no_such_module:Ghost")
    d = Daemon(make_config(endpoint, ["ghost", "rec_a"], max_restarts=0))
    try:
        await asyncio.wait_for(d.start(), 10)
        assert d.health()["ghost"]["state"] == "failed"
        assert "No module named 'amrd.services.no_such_module'" in d.health()["ghost"]["last_error"]
        assert d.health()["rec_a"]["state"] == "running"
    finally:
        await asyncio.wait_for(d.stop(), 10)


async def test_stop_timeout_is_honoured(registry, endpoint):
    d = Daemon(make_config(endpoint, ["rec_a", "slow_stop"], stop_timeout_s=0.3))
    await asyncio.wait_for(d.start(), 10)
    t0 = time.monotonic()
    await asyncio.wait_for(d.stop(), 10)
    took = time.monotonic() - t0
    assert took < 10.0, took  # slow_stop's stop takes 30 s: it was given up after its 0.3 s
    assert [e[0] for e in EVENTS if e[1] == "stop"] == ["slow_stop", "rec_a"]


async def test_run_returning_means_stopped_not_restarted(registry, endpoint):
    d = Daemon(make_config(endpoint, ["finishes"]))
    try:
        await asyncio.wait_for(d.start(), 10)
        await wait_until(lambda: d.health()["finishes"]["state"] == "stopped", 5, "finishes stopped")
        await asyncio.sleep(0.2)
        assert d.health()["finishes"]["restarts"] == 0
        assert d.health()["finishes"]["counters"]["done"] is True
    finally:
        await asyncio.wait_for(d.stop(), 10)


async def test_health_topics_and_status_queryable(registry, endpoint):
    d = Daemon(make_config(endpoint, ["crashy", "rec_a"], max_restarts=50),
               extras={"crashy": {"crash_after_s": 0.1}})
    client = None
    try:
        await asyncio.wait_for(d.start(), 10)
        client = Bus.client(endpoint)
        sub = client.subscribe("health/*", Health, maxsize=64)
        seen: dict[str, Health] = {}
        t_end = time.monotonic() + 60  # two restarts: a fraction of a second, normally
        while time.monotonic() < t_end and not (seen.get("crashy") and seen["crashy"].restarts >= 2 and "daemon" in seen):
            topic, h = await sub.get_item(timeout=10)
            assert topic == f"health/{h.service}"
            seen[h.service] = h
        assert seen["crashy"].restarts >= 2, {k: (h.state, h.restarts) for k, h in seen.items()}
        assert seen["rec_a"].state == "running"
        assert "bus.rec_a/in.decode_errors" in seen["rec_a"].counters
        assert seen["daemon"].counters["services.running"] >= 1
        reply = await client.query("status", {}, timeout=2)
        assert reply["ok"] is True and set(reply["services"]) == {"crashy", "rec_a"}
        assert reply["services"]["crashy"]["restarts"] >= 2
        one = await client.query("status", {"service": "rec_a"}, timeout=2)
        assert set(one["services"]) == {"rec_a"}
        bad = await client.query("status", {"service": "nope"}, timeout=2)
        assert bad["ok"] is False and Refusal.from_wire(bad) == Refusal(
            error="status: no service 'nope'; running: crashy, rec_a", reason="no_such_service", field="service")
        worse = await client.query("status", {"verbose": 1}, timeout=2)
        assert worse["ok"] is False and "unknown key(s) ['verbose']" in worse["error"]
    finally:
        if client is not None:
            client.close()
        await asyncio.wait_for(d.stop(), 10)


async def test_state_changes_are_published_at_once(registry, endpoint):
    cfg = make_config(endpoint, ["crashy"], max_restarts=1, health_period_s=60.0)
    bus = Bus(cfg)  # handed to the daemon, so the client can subscribe before start()
    d = Daemon(cfg, extras={"crashy": {"crash_after_s": 0.2}}, bus=bus)
    client = Bus.client(endpoint)
    try:
        sub = client.subscribe("health/crashy", Health, maxsize=64)
        await until_matched(bus, "health/crashy")  # a state published before the daemon knew the client is lost
        await asyncio.wait_for(d.start(), 10)
        states = []
        t_end = time.monotonic() + 30  # a crash, a restart and a crash: under a second, normally
        while "failed" not in states and time.monotonic() < t_end:
            states.append((await sub.get(timeout=10)).state)
        # the 60 s period never elapsed: each of these came from the state change itself
        assert states[-1] == "failed" and "restarting" in states, states
    finally:
        client.close()
        await asyncio.wait_for(d.stop(), 10)
        assert not bus.closed  # the daemon closes only a bus it opened itself
        bus.close()


class SlowStart(Recorder):
    async def start(self) -> None:
        EVENTS.append((self.name, "start"))
        await asyncio.sleep(30)


async def test_stop_during_a_long_start_does_not_wait_for_it(registry, endpoint, monkeypatch):
    monkeypatch.setitem(REGISTRY, "slow_start", f"{__name__}:SlowStart")
    d = Daemon(make_config(endpoint, ["rec_a", "slow_start", "rec_b"]))
    t0 = time.monotonic()
    start = asyncio.create_task(d.start())
    await wait_until(lambda: ("slow_start", "start") in EVENTS, 10, "slow_start to begin")
    d.request_stop("test")
    await asyncio.wait_for(start, 5)
    await asyncio.wait_for(d.stop(), 10)
    assert time.monotonic() - t0 < 8
    assert d.state == "stopped" and "rec_b" not in d.runners  # never started
    assert [e for e in EVENTS if e[1] == "stop"] == [("slow_start", "stop"), ("rec_a", "stop")]
