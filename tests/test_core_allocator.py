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
    assert not allocator.Trimmer(0.0).maybe_trim(now + 1e6)  # 0: never


def test_the_allocator_section_is_bounded():
    for bad in ({"arena_max": -1}, {"mmap_threshold_kb": 1 << 20}, {"trim_period_s": float("inf")}, {"trim_period_s": -1.0}):
        with pytest.raises(ConfigError, match="allocator"):
            config_from_dict({"allocator": bad})
