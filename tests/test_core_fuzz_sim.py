"""Fuzz the real daemon: ``amrd sim`` (every navigation service plus the simulated world) in a
subprocess; random bytes on every topic it subscribes to and as requests to every queryable it
serves. The daemon keeps running, nothing restarts, and every subscription counts exactly the
malformed payloads it received."""

from __future__ import annotations

import asyncio
import os
import random
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from amrd.bus import Bus, BusError

from conftest import stop_process, until_matched

REPO = Path(__file__).resolve().parent.parent
PER_TOPIC = 30


async def wait_running(client: Bus, proc: subprocess.Popen, timeout: float) -> dict:
    t_end = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, f"amrd sim exited with {proc.returncode}"
        try:
            st = await client.query("status", {}, timeout=2)
            if st.get("state") == "running":
                return st
        except BusError:
            pass
        assert time.monotonic() < t_end, "amrd sim did not become ready"
        await asyncio.sleep(0.2)


async def connect(endpoint: str, proc: subprocess.Popen, timeout: float, log: Path) -> Bus:
    t_end = time.monotonic() + timeout
    while True:
        try:
            return Bus.client(endpoint)
        except BusError:
            assert proc.poll() is None, f"amrd sim exited with {proc.returncode}: {log.read_text()[-800:]}"
            assert time.monotonic() < t_end, f"amrd sim never listened in {timeout:g} s: {log.read_text()[-800:]}"
            await asyncio.sleep(0.2)


# amrd sim starts in seconds, normally; at load 18 on two cores it did not listen within 60 s
START_BOUND_S = 240


@pytest.mark.timeout(2 * START_BOUND_S + 120)
async def test_fuzz_every_subscription_and_queryable_of_the_sim_daemon(tmp_path, endpoint):
    log = open(tmp_path / "sim.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "amrd", "sim", "--listen", endpoint, "--log-level", "warning"],
                            stdout=log, stderr=subprocess.STDOUT, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    client = None
    try:
        t0 = time.monotonic()
        client = await connect(endpoint, proc, START_BOUND_S, tmp_path / "sim.log")
        before = await wait_running(client, proc, START_BOUND_S)
        print(f"sim daemon ready after {time.monotonic() - t0:.1f} s")
        before = await client.query("status", {}, timeout=5)
        subs = [s for s in before["subscriptions"] if s["decodes"]]
        assert len({s["topic"] for s in subs}) >= 5, subs  # the navigation services subscribe to plenty
        rng = random.Random(11)
        for topic in sorted({s["topic"] for s in subs}):
            concrete = topic.replace("**", "fuzz/deep").replace("*", "fuzz")
            if not all(s["origin"] == "local" for s in subs if s["topic"] == topic):
                # a put sent before the client knows a subscriber is not sent at all (a subscriber
                # declared just before "running" may still be on its way); local-only ones never match
                await until_matched(client, concrete)
            for _ in range(PER_TOPIC):
                # never a valid message: random bytes are prefixed with a byte msgpack never starts with
                client.publish_bytes(concrete, b"\xc1" + rng.randbytes(rng.randint(0, 400)))
        # every queryable gets garbage requests and must answer ok:false, not crash or hang
        for q in before["queryables"]:
            for payload in (b"\xc1garbage", msgpack.packb([1, 2, 3]), rng.randbytes(64)):
                replies = await asyncio.to_thread(
                    lambda: list(client._session.get(client.key(q["topic"]), payload=payload, timeout=5.0)))
                assert replies and replies[0].ok is not None, (q, replies)
                reply = msgpack.unpackb(replies[0].ok.payload.to_bytes())
                assert isinstance(reply, dict) and reply.get("ok") is False, (q["topic"], reply)
        key = lambda s: (s["owner"], s["topic"])  # noqa: E731
        # local-only subscriptions (the motor path's internal stages) never see a remote put
        assert {s["topic"] for s in subs if s["origin"] == "local"} >= {"cmd/vel/nav", "cmd/vel/arbitrated", "cmd/vel/safe"}
        limited = {key(s) for s in subs if "per_source_hz" in s}
        assert {k[1] for k in limited} >= {"cmd/keyboard", "cmd/vel/teleop"}  # bus.limits.source_rate_hz, on by default
        first = {key(s): s for s in subs}

        def wanted(after_subs):
            # each garbage payload is decoded (and refused) once, except those a rate-limited
            # subscription coalesced away before decoding: never all of them (the last one is kept)
            out = {}
            for s in after_subs:
                k = key(s)
                if k not in first:
                    continue
                b = first[k]
                sent = 0 if s["origin"] == "local" else PER_TOPIC
                skipped = s.get("coalesced", 0) - b.get("coalesced", 0)
                assert skipped < max(sent, 1), (k, skipped)
                out[k] = b["decode_errors"] + sent - skipped
            return out

        # every garbage put is counted once it is in: wait for the counts (normally a second),
        # bounded far from that for a loaded machine
        t_end = time.monotonic() + 60
        while True:
            after = await client.query("status", {}, timeout=5)
            want = wanted(after["subscriptions"])
            got = {key(s): s["decode_errors"] for s in after["subscriptions"] if key(s) in want}
            if all(got.get(k, 0) >= v for k, v in want.items()) or time.monotonic() > t_end:
                break
            await asyncio.sleep(0.2)
        short = {k: (got.get(k, 0), v) for k, v in want.items() if got.get(k, 0) != v}
        assert got == want and set(want) == set(first), f"decode errors (counted, wanted) where they differ: {short}"
        assert proc.poll() is None
        assert after["state"] == "running"
        for name, h in before["services"].items():
            if h["state"] in ("running", "degraded"):
                assert after["services"][name]["restarts"] == h["restarts"], (name, after["services"][name])
        assert after["daemon"]["counters"]["bus.callback_errors"] == 0
    finally:
        if client is not None:
            client.close()
        stop_process(proc, 20)
        log.close()
