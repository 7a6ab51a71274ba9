"""What a remote amrd session can make the daemon keep is bounded: a client publishing on ever new
topics is closed once over ``bus.limits.max_declarations_per_session`` and kept out for a while,
on plain TCP and on mutual TLS; a normal client (a wildcard subscriber, a few publishers,
queries) is not touched, with access control on too. Real zenoh sessions over loopback."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import textwrap

import pytest

from amrd.bus import Bus
from amrd.config import config_from_dict
from amrd.messages.types import KeyboardCommand, Pose
from amrd.security import pki
from bench.bench_soak import malloc_stats

from conftest import REPO, free_tcp_port, wait_until
from test_sec_tls import client, secure_config

BOUND = 60


@pytest.fixture(scope="module")
def pki_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    pki.init_ca(d)
    for name, role in (("vic", "viewer"), ("olga", "operator")):
        pki.issue(d, name, role)
    return d

# an amrd client publishing on a new topic every millisecond, for ever (a publisher and a
# liveliness token per topic, as every Bus session declares them)
FLOODER = textwrap.dedent('''
    import sys, time
    from amrd.bus import Bus
    with Bus.client(sys.argv[1]) as bus:
        print(bus.zid, flush=True)
        i = 0
        while True:
            bus.publish_bytes(f"junk/{i}", b"x")
            i += 1
            time.sleep(0.001)
''')


def limits(**extra):
    return {"max_declarations_per_session": BOUND, "refused_session_ban_s": 600.0, **extra}


async def normal_client_works(daemon: Bus, client: Bus) -> None:
    """The client's wildcard subscription gets the daemon's messages and the daemon gets its puts."""
    seen = client.subscribe("**", None, maxsize=64)
    got = daemon.subscribe("cmd/keyboard", KeyboardCommand, maxsize=8)
    try:
        for i in range(200):  # until both ways carry (declarations travel first)
            daemon.publish_bytes("status/beat", b"x")
            client.publish("cmd/keyboard", KeyboardCommand(stamp=float(i), linear=0, angular=0))
            await asyncio.sleep(0.02)
            if seen.received and got.received:
                break
        assert seen.received and got.received, f"normal client: saw {seen.received} daemon puts, daemon got {got.received} of its commands"
    finally:
        seen.close()
        got.close()


async def test_a_client_declaring_keys_without_end_is_closed_and_kept_out_a_normal_one_is_not(endpoint):
    cfg = config_from_dict({"services": [], "bus": {"listen": [endpoint], "limits": limits()}})
    with Bus(cfg) as daemon, Bus.client(endpoint) as normal:
        watch = daemon.session_watch
        assert watch is not None
        await normal_client_works(daemon, normal)
        m0 = malloc_stats()["malloc_mb"]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        flooder = subprocess.Popen([sys.executable, "-c", FLOODER, endpoint], stdout=subprocess.PIPE, text=True, env=env)
        try:
            zid = (await asyncio.wait_for(asyncio.to_thread(flooder.stdout.readline), 60)).strip()
            await wait_until(lambda: watch.refused >= 1, 60, f"the flooder refused (watch: {watch.stats()})")
            peak = malloc_stats()["malloc_mb"]
            # it reconnects (a zenoh client does) and declares everything again: closed at once
            seen = []

            for _ in range(3000):  # bounded by progress: two reconnections closed
                if watch.kept_out >= 1:  # from the first closed reconnection on (the refused link takes a moment to go)
                    seen.append(watch.counts().get(zid, 0))
                if watch.kept_out >= 2:
                    break
                await asyncio.sleep(0.02)
            assert watch.kept_out >= 2, f"the flooder's reconnections were not closed: {watch.stats()}, its topics seen {seen[-10:]}"
            assert max(seen) <= BOUND, f"a banned session's topics got in: {max(seen)} > {BOUND} ({watch.stats()})"
            assert watch.refused == 1 and zid in watch.last_refused, watch.stats()
            m1 = malloc_stats()["malloc_mb"]
            print(f"daemon malloc in use: {m0:.1f} MB before the flooder, {peak:.1f} MB at its refusal "
                  f"({watch.last_refused}), {m1:.1f} MB after {watch.kept_out} closed reconnections")
        finally:
            flooder.kill()
            flooder.wait(timeout=10)
        # the normal client was never refused and still works both ways
        assert normal.zid not in watch.last_refused
        await normal_client_works(daemon, normal)
        assert daemon.stats()["sessions"]["refused"] == 1


def test_the_bound_is_off_with_zero_and_never_watches_a_client():
    cfg = config_from_dict({"services": [], "bus": {"listen": [f"tcp/127.0.0.1:{free_tcp_port()}"],
                                                   "limits": {"max_declarations_per_session": 0}}})
    with Bus(cfg) as bus:
        assert bus.session_watch is None and bus.stats()["sessions"] is None


async def test_over_mutual_tls_a_client_flooding_topics_is_closed_a_viewer_is_not(pki_dir):
    d = pki_dir
    port = free_tcp_port()
    with Bus(secure_config(d, port, access={"enabled": False}, limits=limits())) as robot:
        watch = robot.session_watch
        assert watch is not None

        async def status(request):
            return {"ok": True, "state": "running"}

        robot.declare_queryable("status", status)
        with client(d, port, "vic") as viewer, client(d, port, "olga") as flooder:
            seen = viewer.subscribe("pose", Pose, maxsize=64)
            sent = 0
            for i in range(20 * BOUND):  # bounded: at most this many topics, one per millisecond
                flooder.publish_bytes(f"junk/{i}", b"x")
                sent += 1
                await asyncio.sleep(0.001)
                if watch.refused:
                    break
            await wait_until(lambda: watch.refused >= 1, 30, f"the flooding session refused after {sent} topics ({watch.stats()})")
            assert flooder.zid in watch.last_refused and "tls/" in watch.last_refused, watch.last_refused
            await wait_until(lambda: watch.kept_out >= 1, 60, f"its reconnection over TLS closed ({watch.stats()})")
            # the count stops at the bound + 1, where the session was refused (its tokens go as its links close)
            assert watch.counts().get(flooder.zid, 0) <= BOUND + 1
            for i in range(100):  # the viewer still receives and asks
                robot.publish("pose", Pose(stamp=float(i), x=1.0, y=2.0, theta=0.0, frame_id="map"))
                await asyncio.sleep(0.02)
                if seen.received:
                    break
            assert seen.received, f"the viewer got nothing after the flooder's refusal ({watch.stats()})"
            assert (await viewer.query("status", {}, timeout=5.0))["state"] == "running"
            assert viewer.zid not in watch.last_refused and watch.refused == 1


async def test_with_access_control_the_clients_own_tokens_are_refused_so_the_watch_counts_nothing(pki_dir):
    d = pki_dir
    port = free_tcp_port()
    with Bus(secure_config(d, port, limits=limits())) as robot, client(d, port, "olga") as operator:
        for i in range(2 * BOUND):
            operator.publish_bytes(f"junk/{i}", b"x")
        for _ in range(20):  # the tokens would have arrived by now
            await asyncio.sleep(0.05)
        assert robot.session_watch is not None and robot.session_watch.counts() == {} and robot.session_watch.refused == 0


async def test_each_new_offence_of_a_session_doubles_its_ban(endpoint):
    import time

    cfg = config_from_dict({"services": [], "bus": {"listen": [endpoint],
                                                   "limits": {"max_declarations_per_session": 5, "refused_session_ban_s": 0.2}}})
    with Bus(cfg) as daemon:
        watch = daemon.session_watch
        assert watch is not None
        lengths = []
        for _ in range(3):
            watch.refuse("0123456789abcdef", 6)  # no link: nothing to close, the ban is kept
            lengths.append(watch._banned["0123456789abcdef"] - time.monotonic())
            await wait_until(lambda: watch._banned["0123456789abcdef"] < time.monotonic(), 10, "the ban to end")
        assert watch.refused == 3 and lengths[1] > 1.5 * lengths[0] and lengths[2] > 1.5 * lengths[1], lengths


# a program publishing on 3000 new topics, then killed (a crashed tool; the daemon closing a refused
# session ends it the same way, without undeclaring anything): through amrd's Bus.client, or with
# a zenoh publisher declared per topic (what Bus.client did before)
MANY_TOPICS = textwrap.dedent('''
    import sys, zenoh
    from amrd.bus import Bus
    bus = Bus.client(sys.argv[1])
    keep = []
    for i in range(int(sys.argv[2])):
        if sys.argv[3] == "bus":
            bus.publish_bytes(f"junk/{i}", b"x")
        else:
            keep.append(bus._session.declare_publisher(f"{bus.prefix}/junk/{i}"))
            keep[-1].put(b"x")
    print("published", flush=True)
    sys.stdin.readline()
''')


async def test_a_client_killed_after_publishing_on_many_new_topics_leaves_nothing_in_the_daemon(endpoint):
    """zenoh keeps 1-2 kB for good per distinct key a remote client had a publisher declared on
    when its session ended without undeclaring it (killed, or closed by the daemon's session
    bound; zenoh 1.10.2): Bus.client puts through its session instead, so a tool on ever new
    topics that crashes, or is refused and reconnects again and again, cannot grow the daemon.
    The raw declared publishers check that the measurement sees such state."""
    n = 3000
    cfg = config_from_dict({"services": [], "bus": {"listen": [endpoint], "limits": {"max_declarations_per_session": 0}}})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    kept = {}
    with Bus(cfg) as daemon:
        for how in ("bus", "declared"):  # each on its own keys (zenoh reuses a kept key's state)
            m0 = malloc_stats()["malloc_mb"]
            proc = subprocess.Popen([sys.executable, "-c", MANY_TOPICS.replace("junk/", f"{how}/"), endpoint, str(n), how],
                                    env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            try:
                line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 120)
                assert line.strip() == "published", f"the client did not get its {n} topics out ({how})"
                await wait_until(lambda: len(daemon._session.info.links()) == 1, 30, "the client's link")
            finally:
                proc.kill()
                proc.wait(timeout=20)
            await wait_until(lambda: not daemon._session.info.links(), 30, "the killed client's link to go")
            await asyncio.sleep(0.5)  # what it declared undone
            kept[how] = (malloc_stats()["malloc_mb"] - m0) * 1e6 / 1024 / n
    print(f"daemon malloc kept per distinct topic of a killed client: Bus.client {kept['bus']:.2f} kB, "
          f"declared publishers {kept['declared']:.2f} kB")
    assert kept["declared"] > 0.5, f"the measurement should see zenoh's per-key state of declared publishers: {kept}"
    assert kept["bus"] < 0.25, f"Bus.client's topics left state in the daemon: {kept} kB per topic"

