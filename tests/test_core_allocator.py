"""The daemon's malloc policy (``allocator`` section, ``amrd/allocator.py``): the arena cap in
force in a started daemon, glibc's own count without it, and the periodic trim counted in health.

The daemons run as their own processes: the cap binds only arenas made after it, and this test
process has made its arenas long before.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from amrd import allocator
from amrd.bus import BusError, free_tcp_port
from amrd.client import RobotClient
from amrd.config import ConfigError, config_from_dict

from conftest import stop_process

REPO = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(not allocator.available(), reason="glibc's malloc only")


def _daemon(tmp_path: Path, name: str, endpoint: str, allocator_yaml: str) -> subprocess.Popen:
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(f"services: [crashy]\nbus:\n  listen: [{endpoint}]\nlogging:\n  level: warning\n"
                   "supervisor:\n  health_period_s: 0.2\n  critical: {crashy: false}\n"
                   f"allocator:\n{allocator_yaml}")
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "AMRD_CRASHY_AFTER_S": "3600"}
    env.pop("NOTIFY_SOCKET", None)
    with open(tmp_path / f"{name}.log", "w") as log:
        return subprocess.Popen([sys.executable, "-m", "amrd", "run", "--config", str(cfg)], stdout=log,
                                stderr=subprocess.STDOUT, env=env, cwd=REPO)


async def _allocator_counters(endpoint: str, until, what: str) -> dict:
    """The daemon's ``allocator.*`` counters once ``until(counters)`` holds (its status polled;
    the wait is for the daemon's own trims and sessions, bounded far from the normal second)."""
    seen: dict = {}

    async def poll() -> None:
        while True:
            try:
                async with RobotClient(endpoint, timeout=2.0) as c:
                    while True:
                        counters = (await c.status()).daemon["counters"]
                        seen.clear()
                        seen.update({k.removeprefix("allocator."): v for k, v in counters.items() if k.startswith("allocator.")})
                        if until(seen):
                            return
                        await asyncio.sleep(0.2)
            except BusError:  # not listening yet (the interpreter and zenoh still starting), or no status yet
                await asyncio.sleep(0.25)

    try:
        async with asyncio.timeout(90):
            await poll()
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}; the daemon's allocator counters: {seen}") from None
    return seen


async def test_the_arena_cap_is_in_force_in_a_started_daemon_and_the_trim_is_counted(tmp_path):
    capped_at = f"tcp/127.0.0.1:{free_tcp_port()}"
    glibc_at = f"tcp/127.0.0.1:{free_tcp_port()}"
    capped = _daemon(tmp_path, "capped", capped_at, "  arena_max: 2\n  trim_period_s: 0.3\n")
    glibc = _daemon(tmp_path, "glibc", glibc_at, "  arena_max: 0\n  trim_period_s: 0.3\n")
    try:
        # a client session and a few status replies: zenoh's threads have allocated by then
        a = await _allocator_counters(capped_at, lambda c: c.get("trims", 0) >= 3, "three trims in the capped daemon")
        g = await _allocator_counters(glibc_at, lambda c: c.get("trims", 0) >= 3, "three trims in the uncapped daemon")
    finally:
        stop_process(capped, 10)
        stop_process(glibc, 10)
    assert a["arena_max"] == 2 and 1 <= a["arenas"] <= 2, a
    assert a["mmap_threshold_kb"] == 256 and a["trim_ms_max"] > 0 and a["trim_released_mb"] >= 0, a
    assert a["rss_mb"] > 10 and a["malloc_in_use_mb"] > 1, a
    # glibc's own policy gives its threads more arenas than that (the cap is what holds it)
    assert g["arena_max"] == 0 and g["arenas"] > 2, g
    for name in ("capped", "glibc"):
        log = (tmp_path / f"{name}.log").read_text()
        assert "Traceback" not in log, log


def test_malloc_info_reads_each_arena():
    """A thread that allocates while the main thread holds the main arena's lock gets an arena
    of its own: the report has it, with its bytes from the system and its free chunks."""
    before = allocator.malloc_info()
    assert before.arenas and before.arenas[0].index == 0 and before.arenas[0].system_bytes > 0
    held = []

    def work() -> None:
        held.append([bytearray(1000) for _ in range(2000)])

    t = threading.Thread(target=work)
    t.start()
    t.join(30)
    info = allocator.malloc_info()
    assert len(info.arenas) >= len(before.arenas)
    for a in info.arenas:
        assert a.system_bytes >= a.free_bytes + a.fast_free_bytes >= 0 and a.free_chunks >= 1, a  # the top chunk at least
    m = allocator.mallinfo()
    assert m["malloc_mb"] > 2.0 and m["malloc_free_mb"] >= 0


def test_the_trimmer_keeps_its_period_and_counts():
    t = allocator.Trimmer(10.0)
    now = t._last
    assert not t.maybe_trim(now + 5.0) and t.trims == 0
    assert t.maybe_trim(now + 10.0) and t.trims == 1 and t.arenas >= 1
    assert not t.maybe_trim(now + 15.0) and t.maybe_trim(now + 20.5) and t.trims == 2
    c = t.counters()
    assert c["trims"] == 2 and c["trim_ms_max"] >= c["trim_ms_mean"] > 0, c
    assert c["rss_after_trim_mb"] == pytest.approx(allocator.rss_bytes() / 1e6, rel=0.5), c  # read right after the trim
    assert not allocator.Trimmer(0.0).maybe_trim(now + 1e6)  # 0: never


def test_the_allocator_section_is_bounded():
    for bad in ({"arena_max": -1}, {"mmap_threshold_kb": 1 << 20}, {"trim_period_s": float("inf")}, {"trim_period_s": -1.0}):
        with pytest.raises(ConfigError, match="allocator"):
            config_from_dict({"allocator": bad})


CHILD = r'''
import ctypes, json, sys, threading
# first, before any import could free a large block (glibc's threshold rises to the largest freed)
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks",
                                               "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = MallInfo2
mapped = libc.mallinfo2().hblks
block = libc.malloc(200 * 1024)  # over glibc's first mmap threshold (128 kB), under the policy's 256 kB
mapped = libc.mallinfo2().hblks - mapped
from amrd import allocator
barrier = threading.Barrier(9)
def work():
    keep = [bytearray(4000) for _ in range(50)]  # the thread's first allocations: an arena of its own while any is left
    barrier.wait(30)
    barrier.wait(30)
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads:
    t.start()
barrier.wait(30)  # all eight alive at once, each having allocated
arenas = len(allocator.malloc_info().arenas)
barrier.wait(30)
for t in threads:
    t.join(30)
print(json.dumps({"arenas": arenas, "mapped": mapped}))
'''


def _child_report(env: dict[str, str]) -> dict:
    import json

    out = subprocess.run([sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_the_policy_is_in_force_in_a_child_given_its_environment():
    """A real child process: with the environment ``child_environment`` gives it, eight threads
    allocating at once share the capped arenas and a 200 kB block comes from an arena; with the
    plain environment glibc gives the threads arenas of their own and maps the block."""
    plain = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    plain["GLIBC_TUNABLES"] = "glibc.malloc.arena_max=8:glibc.malloc.tcache_count=7"  # ours replaces its arena_max
    env = allocator.child_environment(2, 256 * 1024, 1024 * 1024, base=plain)
    assert env["MALLOC_ARENA_MAX"] == "2" and env["MALLOC_MMAP_THRESHOLD_"] == "262144"
    assert env["MALLOC_TRIM_THRESHOLD_"] == "1048576" and env["GLIBC_TUNABLES"] == "glibc.malloc.tcache_count=7"
    capped = _child_report(env)
    del plain["GLIBC_TUNABLES"]
    glibc = _child_report(plain)
    assert capped["arenas"] <= 2 and capped["mapped"] == 0, capped
    assert glibc["arenas"] > 2 and glibc["mapped"] == 1, glibc
    # 0: glibc's own, whatever the parent inherited (as apply_policy leaves it)
    assert allocator.child_environment(0, 0, 0, base={"MALLOC_ARENA_MAX": "4"}) == {"MALLOC_ARENA_MAX": "4"}


async def _recorder_child(tmp_path: Path, name: str, arena_max: int) -> tuple[dict, dict[str, str]]:
    """The recorder service's child under a daemon with ``arena_max``: its health counters once
    it has trimmed three times, and its environment as the kernel holds it."""
    from amrd.bus import Bus
    from amrd.daemon import Daemon
    from amrd.messages.types import Health

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = config_from_dict({"services": ["recorder"], "bus": {"listen": [endpoint], "multicast_scouting": False},
                            "recorder": {"folder": str(tmp_path / name), "topics": ["odom"], "ros_views": False},
                            "allocator": {"arena_max": arena_max, "trim_period_s": 0.3},
                            "supervisor": {"health_period_s": 0.2}})
    daemon = Daemon(cfg)
    await daemon.start()
    client = Bus.client(endpoint)
    sub = client.subscribe("health/recorder", Health, maxsize=100)
    last = None
    try:
        async with asyncio.timeout(60):
            while last is None or last.counters.get("malloc_trims", 0) < 3:
                last = await sub.get()
        pid = last.counters["pid"]
        raw = Path(f"/proc/{pid}/environ").read_bytes()
    except TimeoutError:
        raise AssertionError(f"the recorder child did not report three trims; its last health: {last}") from None
    finally:
        sub.close()
        client.close()
        await daemon.stop()
    env = dict(kv.split("=", 1) for kv in raw.decode(errors="replace").split("\0") if "=" in kv)
    return last.counters, env


@pytest.mark.timeout(150)
async def test_the_recorders_child_process_runs_under_the_daemons_policy(tmp_path):
    counters, env = await _recorder_child(tmp_path, "capped", 2)
    assert env.get("MALLOC_ARENA_MAX") == "2" and env.get("MALLOC_MMAP_THRESHOLD_") == "262144", env
    assert env.get("MALLOC_TRIM_THRESHOLD_") == "1048576", env
    # its zenoh threads have allocated by its third trim: they share the two arenas
    assert 1 <= counters["malloc_arenas"] <= 2 and counters["rss_mb"] > 10, counters
    glibc, env = await _recorder_child(tmp_path, "glibc", 0)
    assert "MALLOC_ARENA_MAX" not in env or os.environ.get("MALLOC_ARENA_MAX") == env["MALLOC_ARENA_MAX"]
    if "MALLOC_ARENA_MAX" not in os.environ:
        assert glibc["malloc_arenas"] > 2, glibc  # without the cap glibc gives its threads arenas of their own


@pytest.mark.timeout(120)
async def test_the_record_bench_runs_the_recorder_child_as_the_daemon_does(tmp_path):
    """``bench/bench_record.py``'s "service" legs start the recorder service's child the way the
    daemon does (``recorder_process``): the child the bench measures runs under the allocator
    section's policy, whatever the bench's own environment holds."""
    from amrd.bus import Bus
    from bench.bench_record import start_recorder

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = config_from_dict({"services": [], "bus": {"listen": [endpoint], "multicast_scouting": False},
                            "allocator": {"arena_max": 3, "mmap_threshold_kb": 128, "trim_threshold_kb": 512}})
    with Bus(cfg):  # the daemon's session the child connects to
        proc = await asyncio.to_thread(start_recorder, "service", cfg, endpoint, tmp_path, ["odom"])
        try:
            raw = Path(f"/proc/{proc.pid}/environ").read_bytes()
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        finally:
            proc.terminate()
            await asyncio.to_thread(proc.communicate, timeout=20)
    env = dict(kv.split("=", 1) for kv in raw.decode(errors="replace").split("\0") if "=" in kv)
    assert (env.get("MALLOC_ARENA_MAX"), env.get("MALLOC_MMAP_THRESHOLD_"), env.get("MALLOC_TRIM_THRESHOLD_")) == \
        ("3", str(128 * 1024), str(512 * 1024)), {k: v for k, v in env.items() if k.startswith(("MALLOC_", "GLIBC_"))}
