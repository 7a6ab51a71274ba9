"""Soak: the simulated daemon driving loops for a long time under garbage and a goal flood.

The daemon (``etc/sim.yaml``: sim world, LiDAR and MCU emulators, every navigation service) runs
in this process and drives back and forth between two goals in the seed room for
``--sim-minutes`` of sim time (default 30; ``--time-scale`` speeds the clock up where the machine
keeps up). Meanwhile another process, a client on the bus, sends garbage: random bytes on the
daemon's topics, payloads over the topic limits, and a flood of goals that must be refused
(NaN, strings, off the map, malformed requests); a third publishes on a new topic every 25 ms,
which the daemon's session bound closes and keeps out. First, on fresh sessions, what zenoh
keeps per key a client declares (open, closed, killed, with access control) and what the daemon
keeps per local client process that sent a large message; what each closed reconnection of a
banned client costs; what the session bound
(``bus.limits.max_declarations_per_session``) leaves of a client publishing on 4000 new topics;
and what the daemon keeps after each of three such clients has closed (malloc in use, RSS
before and after ``malloc_trim(0)``, Python objects: bounded, or growing with every session).
Then, at the start (after a first leg that succeeded, numba warm), the end of the warm-up, the
middle and the end:
resident memory, glibc malloc in use and kept free, live objects by type (and tracemalloc's
sites with ``--tracemalloc``), threads (zenoh's included), open file descriptors and the sim's
own history; per leg its outcome; and at each look where the resident memory is (the brk heap,
the thread arenas' heaps, stacks, other anonymous mappings, files), glibc's arenas one by one
(``malloc_info``) and Python's object allocator. The growth from start to end is split into
the sim's history, zenoh's state for the topics the remote sessions hold open at the end
(bounded: at most the session bound each), and the rest; what is judged is the trend below.

The rule (what is judged, and why). A leak is growth without bound: memory that rises with the
work done, for as long as the robot runs. Two things make resident memory move that are not
that, and the rule must not take either for it:

- the daemon's own trim cycle: between two of its ``malloc_trim(0)`` calls
  (``allocator.trim_period_s``, 10 s) the arenas keep what was freed, up to about 10 MB, and
  each trim gives it back; a single look falls anywhere in that swing. So the series judged is
  the resident memory *just after each of the daemon's own trims* (``allocator.rss_after_trim_mb``
  in ``health/daemon``, read by the daemon right after its call): what the daemon holds under its
  own malloc policy (the ``allocator`` section, applied by this process before its first session
  as the daemon's start applies it; ``--glibc-defaults`` for glibc's own), not what the bench
  freed, one sample per trim (about 90 in a 30-minute soak at time scale 2). The sim's truth
  history at that moment and zenoh's state for the topics the remote sessions then hold open
  (bounded by the session bound; ``key_cost`` measures it per key) are taken out of each sample.
- a one-time warm-up: the first minutes fill caches and reach the allocators' high water for a
  repeating workload (glibc's and Python's arenas are sized by the largest working set seen so
  far, and keep it; zenoh's per-link buffers; the first ban cycle of the topic flooder). The
  first ``--warmup-minutes`` of sim time after the start look (5: three round trips of the two
  legs, about 1.5 sim minutes each, and the flooder's first refusal and 60-s ban at time scale 2)
  are left out of the fit. The exclusion cannot hide a leak: a leak does not stop at minute 5, so
  what it adds after that shows in the fit. What the warm-up added is printed, split into malloc
  in use, glibc's free memory, Python's object arenas and live objects by type (a look at the
  first leg past the warm-up, each side after a trim of the bench's own), so that it is shown to
  be caches and high water, not taken on trust.

The judgement: a least-squares line through the post-warm-up samples (sim minutes against MB);
its slope times the run's length (sim minutes from the start look to the end) is the growth the
run shows, with its 95 % interval. Consecutive samples are not independent (what the heap holds
drifts slowly), so the interval uses the effective sample size of the residuals' lag-1
autocorrelation r (n (1 - r) / (1 + r), the usual correction for trends in serially correlated
series): a wander is not taken for evidence either way. PASS when the interval's top is within
``--rest-limit-mb`` (8 MB), FAIL when its bottom is beyond it, INCONCLUSIVE otherwise (fewer than
three effective samples included); the exit code is 0 on PASS only. A step after the warm-up
tilts the line (a step in mid-run by 1.5 times its size over the window) and is judged as growth;
a step in the last tenth of the run is barely seen: the soak's length bounds what it can tell.
The key state must stay within two sessions' bound and the flooder must have been refused.

Still printed, not judged: the growth between two single looks (the start and the end, as held
and after the bench's own ``malloc_trim(0)``), split into history, key state and the rest; a look
after a trim of the bench's own also shows what a trim cannot give back (memory in use, pages
pinned between live chunks, and the thread arenas' top chunks, which ``malloc_trim`` leaves alone).

Run: ``python -m bench soak --timeout 2400`` (30 sim minutes at time scale 2 take about 16 wall
minutes, more than the runner's default 900 s); ``AMRD_SOAK_SIM_MINUTES=5 AMRD_SOAK_TIME_SCALE=2
python -m bench soak`` for a shorter one.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import ctypes
import gc
import os
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

from amrd import allocator
from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parents[1]

ATTACKER = textwrap.dedent('''
    import asyncio, math, random, signal, sys, time
    from amrd.bus import Bus, BusError
    async def main(endpoint, seconds, mode):
        rng = random.Random(7)
        sent = {"garbage": 0, "new_keys": 0, "oversized": 0, "goals": 0}
        topics = ["cmd/keyboard", "cmd/vel/teleop", "cmd/wheels", "scan", "pose", "odom", "map", "path",
                  "tf/map_odom", "health/amcl", "mcu/feedback", "amcl/pose"]
        bad_goals = [{"op": "set", "x": math.nan, "y": 1.0}, {"op": "set", "x": "3", "y": 2.0},
                     {"op": "set", "x": 1e9, "y": -1e9}, {"op": "set"}, {"op": "fly"}, {"x": 1.0, "y": 2.0}]
        with Bus.client(endpoint) as bus:
            t_end = time.monotonic() + seconds
            i = 0
            while time.monotonic() < t_end:
                i += 1
                if mode == "keys":  # a new topic each round: the daemon closes this session over its bound
                    bus.publish_bytes(f"junk/{i}", b"x")
                    sent["new_keys"] += 1
                    if i % 50 == 0:
                        print(" ".join(f"{k}={v}" for k, v in sent.items()), flush=True)
                    await asyncio.sleep(0.025)
                    continue
                bus.publish_bytes(rng.choice(topics), rng.randbytes(rng.randint(0, 300)))
                sent["garbage"] += 1
                if i % 200 == 0:
                    bus.publish_bytes(rng.choice(["scan", "cmd/keyboard"]), b"\\0" * (5 << 20))
                    sent["oversized"] += 1
                if i % 4 == 0:
                    try:
                        await bus.query("goal", rng.choice(bad_goals), timeout=0.5)
                    except BusError:
                        pass
                    sent["goals"] += 1
                if i % 50 == 0:
                    print(" ".join(f"{k}={v}" for k, v in sent.items()), flush=True)
                await asyncio.sleep(0.005)
    # terminate() ends the session cleanly (a killed one leaves zenoh state behind: key_cost measures that)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    asyncio.run(main(sys.argv[1], float(sys.argv[2]), sys.argv[3]))
''')


KEY_CLIENT = textwrap.dedent('''
    import sys, time
    from amrd.bus import Bus
    with Bus.client(sys.argv[1]) as bus:
        keep = []
        for i in range(int(sys.argv[2])):
            if sys.argv[3] == "declared":
                bus.publish_bytes(f"junk/{i}", b"x")   # amrd's Bus: a put and a liveliness token per key
            elif sys.argv[3] == "raw":   # a zenoh program declaring a publisher per key
                keep.append(bus._session.declare_publisher(f"{bus.prefix}/raw/{i}"))
                keep[-1].put(b"x")
            else:
                bus._session.put(f"{bus.prefix}/junk/{i}", b"x")   # a bare put
            time.sleep(0.0005)
        print("done", flush=True)
        sys.stdin.readline()   # keep the session open until measured
''')


async def key_cost(n: int = 4000, access: bool = False) -> dict[str, float]:
    """The daemon-side memory (glibc malloc in use in this process) that one client's ``n`` distinct
    keys cost while its session is open, kB per key: declared publishers vs bare puts, and what
    is left once the session has closed. ``access``: with access control on (the loopback session
    an operator, whose role allows none of these keys)."""
    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    # the session bound off: what zenoh itself keeps per key
    bus_config: dict = {"listen": [endpoint], "multicast_scouting": False, "limits": {"max_declarations_per_session": 0}}
    if access:
        bus_config["access"] = {"enabled": True, "local_role": "operator"}
    out = {}
    with Bus(config_from_dict({"bus": bus_config})):
        await asyncio.sleep(0.5)
        for how in ("put", "declared", "killed", "raw_killed"):
            r0 = resources()
            mode = {"killed": "declared", "raw_killed": "raw"}.get(how, how)
            p = subprocess.Popen([sys.executable, "-c", KEY_CLIENT, endpoint, str(n), mode], env=env,
                                 text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            await asyncio.to_thread(p.stdout.readline)
            await asyncio.sleep(1.0)
            # malloc in use, not RSS: an earlier session's freed pages would hide the growth
            out[how] = (resources()["malloc_mb"] - r0["malloc_mb"]) * 1e6 / 1024 / n
            if how.endswith("killed"):  # SIGKILL: the session ends without undeclaring anything
                p.kill()
                p.wait(timeout=20)
            else:
                p.communicate("\n", timeout=20)
            await asyncio.sleep(1.0)  # the session has closed: what zenoh still holds (malloc in use; RSS keeps freed pages)
            out[f"{how}_after"] = (resources()["malloc_mb"] - r0["malloc_mb"]) * 1e6 / 1024 / n
    return out


async def bounded_cost(n: int = 4000) -> dict[str, float]:
    """A client session declaring ``n`` topics against the daemon's default bound: the daemon's
    malloc growth (MB) while the refused client is still running, and its own counters."""
    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    with Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False}})) as bus:
        await asyncio.sleep(0.5)
        r0 = resources()
        p = subprocess.Popen([sys.executable, "-c", KEY_CLIENT, endpoint, str(n), "declared"], env=env,
                             text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        await asyncio.to_thread(p.stdout.readline)
        await asyncio.sleep(1.0)
        grown = resources()["malloc_mb"] - r0["malloc_mb"]
        p.kill()
        p.wait(timeout=20)
        assert bus.session_watch is not None
        return {"malloc_mb": grown, **bus.session_watch.stats()}


async def reconnect_cost(closes: int = 100, step: int = 25) -> dict:
    """What each closed reconnection of a banned client costs the daemon: the soak's topic flooder
    (an amrd client on a new topic every 25 ms) against a bound of 20 topics, its reconnections
    closed by the session watch; the daemon's malloc in use every ``step`` closes from the 10th
    on (kB per close), and once the flooder has gone."""
    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    cfg = config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False,
                                    "limits": {"max_declarations_per_session": 20, "refused_session_ban_s": 3600.0}}})
    points: list[tuple[int, float]] = []
    with Bus(cfg) as bus:
        watch = bus.session_watch
        assert watch is not None
        p = subprocess.Popen([sys.executable, "-c", ATTACKER, endpoint, "3600", "keys"], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
        try:
            t_end = time.monotonic() + 15 + closes * 3.0  # a banned client retries about once a second
            while watch.kept_out < 10 and time.monotonic() < t_end:
                await asyncio.sleep(0.1)
            c0, m0, t0 = watch.kept_out, resources()["malloc_mb"], time.monotonic()
            while watch.kept_out < c0 + closes and time.monotonic() < t_end:
                await asyncio.sleep(0.1)
                if watch.kept_out >= c0 + step * (len(points) + 1):
                    points.append((watch.kept_out - c0, resources()["malloc_mb"] - m0))
            wall = time.monotonic() - t0
        finally:
            p.kill()
            p.wait(timeout=20)
        await asyncio.sleep(2.0)
        done = watch.kept_out - c0
        left = resources()["malloc_mb"] - m0
    return {"points": points, "closes": done, "wall_s": wall, "left_mb": left}


def malloc_trim() -> float:
    """glibc's ``malloc_trim(0)``: free memory at the top of every arena and whole free pages
    inside them back to the system; returns the RSS it released (MB)."""
    before = resources()["rss_mb"]
    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):
        return float("nan")
    return before - resources()["rss_mb"]


async def residual(sessions: int = 3, n: int = 4000) -> list[dict[str, float]]:
    """What the daemon keeps after each of ``sessions`` client sessions that declared ``n`` keys
    and closed: malloc in use and RSS against the start (MB), before and after
    ``malloc_trim(0)``, and the live Python objects that grew (by type). A leak grows with every
    session; allocator and zenoh caches that are reused do not."""
    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    out = []
    with Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False,
                                       "limits": {"max_declarations_per_session": 0}}})):
        await asyncio.sleep(0.5)
        malloc_trim()
        r0, o0 = resources(), object_counts()
        for _ in range(sessions):
            p = subprocess.Popen([sys.executable, "-c", KEY_CLIENT, endpoint, str(n), "declared"], env=env,
                                 text=True, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
            await asyncio.to_thread(p.stdout.readline)
            await asyncio.sleep(1.0)
            peak = resources()
            p.communicate("\n", timeout=20)
            await asyncio.sleep(1.0)
            r1 = resources()
            trimmed = malloc_trim()
            r2, o2 = resources(), object_counts()
            grown = sorted(((k, c - o0.get(k, 0)) for k, c in o2.items() if c > o0.get(k, 0)), key=lambda g: -g[1])[:4]
            out.append({"peak_malloc": peak["malloc_mb"] - r0["malloc_mb"], "malloc": r1["malloc_mb"] - r0["malloc_mb"],
                        "rss": r1["rss_mb"] - r0["rss_mb"], "free": r1["malloc_free_mb"], "trimmed": trimmed,
                        "rss_trimmed": r2["rss_mb"] - r0["rss_mb"], "objects": ", ".join(f"{k} +{c}" for k, c in grown) or "none"})
    return out


LARGE_CLIENT = textwrap.dedent('''
    import sys, time
    from amrd.bus import Bus
    with Bus.client(sys.argv[1]) as bus:
        time.sleep(0.3)
        bus.publish_bytes("scan", b"\\0" * (5 << 20))   # over the scan limit: dropped, but it had to arrive
        time.sleep(0.5)
''')


async def client_restart_cost(n: int = 4) -> float:
    """Resident memory (MB) the daemon keeps per local client process that sent it one large
    message and exited (zenoh's shared memory, when on, maps each such client's pool for good)."""
    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    with Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False}})) as bus:
        sub = bus.subscribe("scan", None, maxsize=1)
        await asyncio.sleep(0.5)
        await asyncio.to_thread(subprocess.run, [sys.executable, "-c", LARGE_CLIENT, endpoint], env=env, timeout=60)
        r0 = resources()["rss_mb"]  # after a first client: the daemon's own lazily made state is in
        for _ in range(n):
            await asyncio.to_thread(subprocess.run, [sys.executable, "-c", LARGE_CLIENT, endpoint], env=env, timeout=60)
        await asyncio.sleep(0.5)
        sub.close()
        return (resources()["rss_mb"] - r0) / n


def resources(world=None) -> dict[str, float]:
    """Resident memory, threads, fds, the sim's history and the allocator's view (MB): ``malloc_mb``
    is what glibc's malloc has handed out and not had back (Python's large objects, numpy's arrays,
    zenoh's and numba's native state), ``malloc_free_mb`` what it holds free without returning it
    to the system; ``py_mb`` the Python allocations tracemalloc sees (NaN when not tracing)."""
    status = Path("/proc/self/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    out = {"rss_mb": int(fields["VmRSS"].split()[0]) / 1024.0, "threads": int(fields["Threads"]),
           "fds": len(os.listdir("/proc/self/fd")), "hist_mb": history_mb(world) if world is not None else float("nan"),
           "py_mb": tracemalloc.get_traced_memory()[0] / 1e6 if tracemalloc.is_tracing() else float("nan")}
    out.update(malloc_stats())
    return out


def malloc_stats() -> dict[str, float]:
    """glibc's ``mallinfo2`` summed over every arena (NaN on another C library)."""
    return allocator.mallinfo()


_HEAP_MAX = 64 << 20  # glibc's thread-arena heaps: 64 MiB reservations aligned to their size (64-bit)


def memory_map() -> dict[str, float]:
    """Resident memory by kind of mapping (MB), from /proc/self/smaps: the main arena's brk heap,
    thread arenas' heaps (64 MiB-aligned reservations), thread stacks (below a guard page), the
    other anonymous mappings (malloc's mapped chunks, Python's object arenas, numba's code),
    files (libraries, pages of code touched), and the count of thread-arena heaps."""
    out = {"map_heap_mb": 0.0, "map_arenas_mb": 0.0, "map_stacks_mb": 0.0, "map_anon_mb": 0.0, "map_file_mb": 0.0,
           "map_arena_heaps": 0.0}
    prev_end, prev_guard, arena_end = -1, False, -1
    kind = ""
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split(None, 5)
            if "-" in head[0] and len(head) >= 5 and not head[0].endswith(":"):
                lo, hi = (int(x, 16) for x in head[0].split("-"))
                perms, path = head[1], (head[5].strip() if len(head) > 5 else "")
                if path == "[heap]":
                    kind = "map_heap_mb"
                elif path.startswith("/") or (path and not path.startswith("[")):
                    kind = "map_file_mb"
                elif path:
                    kind = "map_stacks_mb" if path.startswith("[stack") else "map_anon_mb"
                elif lo % _HEAP_MAX == 0 and perms.startswith("rw"):
                    kind, arena_end = "map_arenas_mb", lo + _HEAP_MAX
                    out["map_arena_heaps"] += 1
                elif lo < arena_end:
                    kind = "map_arenas_mb"
                elif perms.startswith("rw") and prev_guard and prev_end == lo:
                    kind = "map_stacks_mb"
                else:
                    kind = "map_anon_mb"
                prev_guard, prev_end = perms.startswith("---") and not path, hi
            elif line.startswith("Rss:") and kind:
                out[kind] += int(line.split()[1]) / 1024.0
    return out


def pymalloc_stats() -> dict[str, float]:
    """Python's object allocator (its own 1 MiB arenas, outside malloc): arenas held, and the
    bytes in allocated blocks, in free blocks of used pools, and in empty pools (MB)."""
    import re
    import tempfile

    with tempfile.TemporaryFile("w+") as tmp:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            os.dup2(tmp.fileno(), 2)
            sys._debugmallocstats()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read()

    def num(label: str) -> float:
        m = re.search(r"^# " + re.escape(label) + r"\s*=\s*([\d,]+)", text, re.M)
        return float(m.group(1).replace(",", "")) if m else float("nan")

    return {"py_arenas": num("arenas allocated current"), "py_alloc_mb": num("bytes in allocated blocks") / 1e6,
            "py_avail_mb": num("bytes in available blocks") / 1e6,
            "py_empty_mb": (lambda m: float(m.group(1).replace(",", "")) / 1e6 if m else float("nan"))(
                re.search(r"unused pools \* \d+ bytes\s*=\s*([\d,]+)", text))}


def arena_report() -> dict[str, Any]:
    """glibc's per-arena report summed: how many arenas, the main one's and the thread arenas'
    system bytes, in use, free (fastbins + bins), free chunk counts; mapped chunks."""
    info = allocator.malloc_info()
    main = [a for a in info.arenas if a.index == 0]
    rest = [a for a in info.arenas if a.index != 0]

    def tot(xs: list, attr: str) -> float:
        return sum(getattr(a, attr) for a in xs)

    return {"arenas": len(info.arenas),
            "main_sys_mb": tot(main, "system_bytes") / 1e6, "main_used_mb": tot(main, "in_use_bytes") / 1e6,
            "main_free_mb": (tot(main, "free_bytes") + tot(main, "fast_free_bytes")) / 1e6,
            "main_free_chunks": tot(main, "free_chunks") + tot(main, "fast_free_chunks"),
            "thr_sys_mb": tot(rest, "system_bytes") / 1e6, "thr_used_mb": tot(rest, "in_use_bytes") / 1e6,
            "thr_free_mb": (tot(rest, "free_bytes") + tot(rest, "fast_free_bytes")) / 1e6,
            "thr_free_chunks": tot(rest, "free_chunks") + tot(rest, "fast_free_chunks"),
            "mmapped_mb": info.mmapped_bytes / 1e6, "mmapped_chunks": info.mmapped_chunks,
            "top_thr": sorted(((a.index, a.system_bytes / 1e6, (a.free_bytes + a.fast_free_bytes) / 1e6, a.free_chunks)
                               for a in rest), key=lambda t: -t[1])[:4]}


def detail() -> dict[str, Any]:
    """A look's full memory picture: RSS by kind of mapping, glibc per arena, Python's allocator."""
    fields = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines() if ":" in line)
    return {"rss_anon_mb": int(fields["RssAnon"].split()[0]) / 1024.0, "rss_file_mb": int(fields["RssFile"].split()[0]) / 1024.0,
            **memory_map(), **arena_report(), **pymalloc_stats()}


def object_counts() -> collections.Counter[str]:
    """Live objects the garbage collector tracks, by type (cheap enough for three looks per soak)."""
    gc.collect()
    return collections.Counter(type(o).__qualname__ for o in gc.get_objects())


def history_mb(world) -> float:
    """Bytes the sim's truth history holds (capped at sim.truth_history_s; it grows up to that)."""
    return world.history.nbytes / 1e6


class AttackerLog:
    """The attacker's running counts (it prints them every 50 rounds), read on a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.last: dict[str, int] = {}
        self.line = ""
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                counts = {k: int(v) for k, v in (kv.split("=", 1) for kv in line.split())}
            except ValueError:
                continue
            self.last, self.line = counts, line.strip()

    def join(self, timeout: float) -> None:
        self._thread.join(timeout)


async def recover(clock) -> None:
    """A look blocks the event loop for a moment (the garbage collector's walk over every object,
    ``malloc_trim``): the pose it held up arrives again before the next leg starts, so a leg is
    not refused for a stale pose the bench itself caused."""
    await clock.sleep(3.0)


async def after_trims(daemon, world, clock, sim0: float, out: list[dict], poll_s: float = 0.2) -> None:
    """One sample per trim of the daemon's own: sim minutes since the start look, the resident
    memory the daemon read right after its trim, the sim's history and the topics remote sessions
    held open then (read within ``poll_s`` of the trim: the history grows ~1 MB a sim minute)."""
    trimmer = daemon.trimmer
    seen = trimmer.trims
    while True:
        await asyncio.sleep(poll_s)
        if trimmer.trims != seen:
            seen = trimmer.trims
            watch = daemon.bus.session_watch
            out.append({"t_min": (clock.now() - sim0) / 60.0, "rss_mb": trimmer.last_rss_after_bytes / 2**20,  # MiB, as resources()
                        "hist_mb": history_mb(world),
                        "live_topics": max(watch.counts().values(), default=0) if watch is not None else 0})


async def soak(args: argparse.Namespace) -> dict:
    from amrd.cli import sim as sim_cli
    from amrd.log import configure_logging
    from amrd.simulation import drive_to_goal, sim_daemon

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)  # the sim config exactly as `amrd sim --listen E --time-scale S` builds it
    ns = parser.parse_args(["--listen", endpoint, "--time-scale", str(args.time_scale)])
    config = sim_cli.build_config(ns).model_copy(update={"allocator": args.allocator.model_dump()})
    configure_logging("error", "console", stream=sys.stderr)
    legs = [(3.8, 2.8), (config.sim.start.x_m, config.sim.start.y_m)]
    outcomes: dict[str, int] = {}
    attacker = log = flooder = flood_log = None
    trim_task: asyncio.Task[None] | None = None
    looks: list[dict] = []  # start, warm-up, middle, end: resources, the attacker's counts, objects, a tracemalloc snapshot
    trims: list[dict] = []  # one per trim of the daemon's own from the start look on: the series judged

    def look(name: str, world) -> None:
        # "held": memory as the daemon holds it under its own allocator policy (what is judged);
        # then the bench's own malloc_trim(0): what is left is in use or pinned between live chunks
        held, pre = resources(world), detail()
        malloc_trim()
        watch = run.daemon.bus.session_watch
        looks.append({"name": name, "held": held, "res": resources(world), "pre": pre, "detail": detail(),
                      "sent": dict(log.last) if log else {},
                      "flood": dict(flood_log.last) if flood_log else {},
                      "watch": watch.stats() if watch is not None else {},
                      "live_topics": max(watch.counts().values(), default=0) if watch is not None else 0,
                      "objects": object_counts(),
                      "snap": tracemalloc.take_snapshot() if tracemalloc.is_tracing() else None})

    async with sim_daemon(config) as run:
        clock, world, daemon = run.clock, run.world, run.daemon
        try:
            # warm-up legs (numba, localization) until one succeeds: the start look comes after every
            # service runs (on a loaded machine a first start can time out and be restarted)
            for _attempt in range(4):
                first = await drive_to_goal(run, legs[0], timeout_s=240.0)
                first_key = first.outcome if first.outcome == "succeeded" else f"{first.outcome} ({first.reason})"
                outcomes[f"warm-up {first_key}"] = outcomes.get(f"warm-up {first_key}", 0) + 1
                print(f"  warm-up leg {first_key}" + (f": {first.detail}" if first.detail else ""), flush=True)
                if first.outcome == "succeeded":
                    break
                await clock.sleep(10.0)
            wall_budget = args.sim_minutes * 60.0 / max(args.time_scale, 1e-9) * 3 + 120
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
            attacker = subprocess.Popen([sys.executable, "-c", ATTACKER, endpoint, str(wall_budget), "garbage"], env=env,
                                        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            log = AttackerLog(attacker)
            # a second client publishing on ever new topics: refused over bus.limits.max_declarations_per_session
            flooder = subprocess.Popen([sys.executable, "-c", ATTACKER, endpoint, str(wall_budget), "keys"], env=env,
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            flood_log = AttackerLog(flooder)
            await clock.sleep(3.0 * args.time_scale)  # the attacker's session is up: its link counts at the start
            look("start", world)
            await recover(clock)
            start, sim0, wall0 = looks[0]["held"], clock.now(), time.monotonic()
            samples = [(0.0, start)]
            trim_task = asyncio.get_running_loop().create_task(after_trims(run.daemon, world, clock, sim0, trims),
                                                               name="soak-trims")
            k = 1
            while clock.now() - sim0 < args.sim_minutes * 60.0 and time.monotonic() - wall0 < wall_budget:
                r = await drive_to_goal(run, legs[k % 2], timeout_s=240.0)
                key = r.outcome if r.outcome == "succeeded" else f"{r.outcome} ({r.reason})"
                outcomes[key] = outcomes.get(key, 0) + 1
                samples.append(((clock.now() - sim0) / 60.0, resources(world)))
                t_min, x = samples[-1]
                if r.outcome != "succeeded":
                    print(f"    why: {r.detail or '-'} (true pose {world.state.x:.2f}, {world.state.y:.2f}; monitor stops {r.stops})",
                          flush=True)
                # one line per leg: a soak cut short by the runner's timeout still shows its trend
                print(f"  leg {k} {key}: sim {t_min:.1f} min, RSS {x['rss_mb']:.1f} MB (history {x['hist_mb']:.1f}, "
                      f"malloc {x['malloc_mb']:.1f} + {x['malloc_free_mb']:.1f} free), threads {x['threads']}, fds {x['fds']}",
                      flush=True)
                names = [x["name"] for x in looks]
                if "warm-up" not in names and t_min >= args.warmup_minutes:
                    look("warm-up", world)  # what the warm-up added, shown (see the rule)
                    await recover(clock)
                elif "middle" not in names and t_min >= args.sim_minutes / 2:
                    look("middle", world)
                    await recover(clock)
                k += 1
                if r.collision:  # the world holds the robot where it touched: every later leg would end at once
                    print(f"  soak ended early at sim {t_min:.1f} min: the robot touched an obstacle ({r.detail})", flush=True)
                    break
            trim_task.cancel()  # the end look's trim of the bench's own is not one of the daemon's
            look("end", world)
            end, sim_s, wall_s = looks[-1]["held"], clock.now() - sim0, time.monotonic() - wall0
            status = daemon.daemon_health()["counters"]
            health = daemon.health()
        finally:
            if trim_task is not None:
                trim_task.cancel()
            for p in (attacker, flooder):
                if p is not None:
                    p.terminate()
        after = after_trim = None
        if attacker is not None:
            for p, lg in ((attacker, log), (flooder, flood_log)):
                if p is None or lg is None:
                    continue
                try:
                    await asyncio.to_thread(p.wait, 10)
                except subprocess.TimeoutExpired:
                    p.kill()
                lg.join(5.0)
            # zenoh keeps a few kB per key a live session declared (its publishers and liveliness
            # tokens) until that session ends: memory once the attacker has gone, the daemon still driving
            await clock.sleep(5.0 * args.time_scale)
            after = resources(world)
            trimmed = malloc_trim()
            after_trim = {**resources(world), "trimmed": trimmed}
    return {"start": start, "end": end, "sim_s": sim_s, "wall_s": wall_s, "outcomes": outcomes,
            "sent": log.line if log else "", "flood": flood_log.line if flood_log else "", "samples": samples,
            "counters": status, "health": health, "looks": looks, "after": after, "after_trim": after_trim, "trims": trims}


def split_growth(looks: list[dict], kb_per_key: float, which: str = "held") -> dict[str, float]:
    """Resident memory growth from the first look to the last, split into the sim's history,
    zenoh's state for the topics remote sessions hold open at the end (the session watch's
    count, at most its bound per session; ``kb_per_key`` each, measured by ``key_cost``) and the
    rest (MB); ``which``: memory as the daemon held it, or ``res``, after the bench's own trim."""
    a, b = looks[0][which], looks[-1][which]
    rss = b["rss_mb"] - a["rss_mb"]
    hist = b["hist_mb"] - a["hist_mb"]
    keys = looks[-1].get("live_topics", 0) - looks[0].get("live_topics", 0)
    zenoh_keys = keys * kb_per_key / 1024.0
    malloc = b["malloc_mb"] - a["malloc_mb"]
    free = b["malloc_free_mb"] - a["malloc_free_mb"]
    # the history is one allocation of its whole capacity, in malloc in use from the first look
    # (its pages become resident as it fills): only the resident growth has it to take out
    return {"rss": rss, "hist": hist, "keys": keys, "zenoh_keys": zenoh_keys, "rest": rss - hist - zenoh_keys,
            "malloc": malloc, "malloc_rest": malloc - zenoh_keys, "free": free}


def trend_verdict(t_min: list[float], y_mb: list[float], run_minutes: float, warmup_minutes: float, limit_mb: float,
                  confidence: float = 0.95) -> dict[str, Any]:
    """The soak's rule on a series (sim minutes, MB): the least-squares line through the samples
    from ``warmup_minutes`` on, its slope times ``run_minutes`` as the run's growth, and that
    growth's two-sided interval at ``confidence`` with the effective sample size of the residuals'
    lag-1 autocorrelation (n (1 - r) / (1 + r), r > 0 only). PASS when the interval's top is within
    ``limit_mb``, FAIL when its bottom is beyond it, INCONCLUSIVE otherwise or with fewer than three
    effective samples. Also the warm-up step: the line at ``warmup_minutes`` less the first sample."""
    import numpy as np
    from scipy import stats

    t, y = np.asarray(t_min, dtype=float), np.asarray(y_mb, dtype=float)
    keep = np.isfinite(t) & np.isfinite(y)
    t, y = t[keep], y[keep]
    post = t >= warmup_minutes
    tp, yp = t[post], y[post]
    out: dict[str, Any] = {"n": int(len(tp)), "n_eff": float(len(tp)), "r1": float("nan"), "slope": float("nan"),
                           "growth": float("nan"), "low": float("nan"), "high": float("nan"), "step": float("nan"),
                           "whole": float(y[-1] - y[0]) if len(y) >= 2 else float("nan"), "verdict": "INCONCLUSIVE"}
    if len(tp) < 3 or np.ptp(tp) <= 0:
        return out
    tm = tp.mean()
    sxx = float(((tp - tm) ** 2).sum())
    slope = float(((tp - tm) * (yp - yp.mean())).sum() / sxx)
    intercept = float(yp.mean() - slope * tm)
    resid = yp - (intercept + slope * tp)
    order = np.argsort(tp)
    e = resid[order]
    denom = float((e ** 2).sum())
    # a series on its line to rounding has no serial correlation to speak of
    r1 = float((e[1:] * e[:-1]).sum() / denom) if denom > 1e-18 * max(1.0, float((yp ** 2).sum())) else 0.0
    n = len(tp)
    n_eff = n * (1 - r1) / (1 + r1) if r1 > 0 else float(n)
    out.update(slope=slope, growth=slope * run_minutes, r1=r1, n_eff=n_eff,
               step=float(intercept + slope * warmup_minutes - y[np.argmin(t)]))
    if n_eff < 3:
        return out
    se = float(np.sqrt(denom / (n_eff - 2) / sxx))
    half = float(stats.t.ppf(0.5 + confidence / 2, n_eff - 2)) * se * run_minutes
    low, high = slope * run_minutes - half, slope * run_minutes + half
    out.update(low=low, high=high, verdict="PASS" if high <= limit_mb else "FAIL" if low > limit_mb else "INCONCLUSIVE")
    return out


def _top_growth(before: tracemalloc.Snapshot, after: tracemalloc.Snapshot, n: int = 12) -> list[str]:
    """The allocation sites (by call stack) whose live Python memory grew most between two snapshots."""
    skip = [tracemalloc.Filter(False, tracemalloc.__file__), tracemalloc.Filter(False, "<frozen importlib._bootstrap*>")]
    diffs = after.filter_traces(skip).compare_to(before.filter_traces(skip), "traceback")
    out = []
    for d in diffs[:n]:
        where = " <- ".join(f"{Path(f.filename).name}:{f.lineno}" for f in list(d.traceback)[::-1][:5])
        out.append(f"{d.size_diff / 1e6:+.2f} MB ({d.count_diff:+d} blocks) {where}")
    return out


def main(argv: list[str] | None = None) -> int:
    from amrd.log import configure_logging

    p = argparse.ArgumentParser(prog="bench_soak")
    # python -m bench runs main() without arguments: the environment sets a shorter soak
    p.add_argument("--sim-minutes", type=float, default=float(os.environ.get("AMRD_SOAK_SIM_MINUTES", "30")))
    p.add_argument("--time-scale", type=float, default=float(os.environ.get("AMRD_SOAK_TIME_SCALE", "2")))
    p.add_argument("--tracemalloc", type=int, default=int(os.environ.get("AMRD_SOAK_TRACEMALLOC", "0")),
                   help="trace Python allocations with this many frames and print the sites that grew (slow)")
    p.add_argument("--rest-limit-mb", type=float, default=float(os.environ.get("AMRD_SOAK_REST_LIMIT_MB", "8")),
                   help="fail when the growth over the run (the trend of RSS after the daemon's trims, less the sim's history and zenoh's key state) may exceed this")
    p.add_argument("--warmup-minutes", type=float, default=float(os.environ.get("AMRD_SOAK_WARMUP_MINUTES", "5")),
                   help="sim minutes after the start look left out of the rule's fit (their step is printed apart)")
    p.add_argument("--measure-only", action="store_true", help="the measurements on fresh sessions only, no soak")
    from amrd.config.allocator import AllocatorConfig

    shipped = AllocatorConfig()
    for name in AllocatorConfig.model_fields:
        kind = type(getattr(shipped, name))
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=getattr(shipped, name),
                       help=f"the daemon's allocator.{name} (default: the shipped {getattr(shipped, name)}; 0: glibc's own)")
    p.add_argument("--glibc-defaults", action="store_true", help="every allocator setting 0: glibc's own policy, no trim")
    args = p.parse_args(argv if argv is not None else [])
    if args.glibc_defaults:
        for name in AllocatorConfig.model_fields:
            setattr(args, name, type(getattr(shipped, name))(0))
    args.allocator = AllocatorConfig(**{name: getattr(args, name) for name in AllocatorConfig.model_fields})
    # the daemon's policy, applied as its start does, but before this process's first sessions
    # (the measurements below): the arena cap binds only arenas made after it
    policy = allocator.apply_policy(args.allocator.arena_max, args.allocator.mmap_threshold_kb * 1024,
                                    args.allocator.trim_threshold_kb * 1024)
    if args.tracemalloc:
        tracemalloc.start(args.tracemalloc)
    print(f"== soak: the simulated daemon driving loops for {args.sim_minutes:g} sim minutes at time scale "
          f"{args.time_scale:g}, with garbage and a goal flood from another process")
    print(f"  malloc policy: {args.allocator.model_dump()} (glibc took: arena_max {policy.arena_max}, mmap threshold "
          f"{policy.mmap_threshold_bytes} B, trim threshold {policy.trim_threshold_bytes} B; refused {policy.refused or 'none'}; "
          f"{policy.arenas_before} arena(s) before)")
    configure_logging("error", "console", stream=sys.stderr)
    kc = asyncio.run(key_cost())
    ka = asyncio.run(key_cost(access=True))
    print(f"  zenoh state per distinct key a live client session uses, daemon side: {kc['declared']:.1f} kB "
          f"through amrd's Bus.client (a put and a liveliness token), {kc['put']:.1f} kB for a bare put; with access control "
          f"on and the keys outside the client's role: {ka['declared']:.1f} / {ka['put']:.1f} kB; once the session "
          f"has closed: {kc['declared_after']:.2f} / {kc['put_after']:.2f} kB, after it was killed (SIGKILL): "
          f"{kc['killed_after']:.2f} kB per Bus.client key, {kc['raw_killed_after']:.2f} kB per key a zenoh program "
          f"had declared a publisher on (kept for good)")
    rc = asyncio.run(reconnect_cost())
    print(f"  a banned amrd client's closed reconnections: {rc['closes']} in {rc['wall_s']:.0f} s, daemon malloc in use "
          + ", ".join(f"{c}: {m:+.2f} MB" for c, m in rc["points"])
          + (f"; {(rc['points'][-1][1] - rc['points'][0][1]) * 1e6 / 1024 / max(rc['points'][-1][0] - rc['points'][0][0], 1):+.1f} "
             f"kB per close after the first {rc['points'][0][0]}" if len(rc["points"]) > 1 else "")
          + f" ({rc['left_mb']:+.2f} MB once it has gone)")
    b = asyncio.run(bounded_cost())
    print(f"  with the daemon's session bound ({b['bound']} topics): a client publishing on 4000 new topics was refused "
          f"{b['refused']} time(s), its reconnections closed {b['kept_out']}; daemon malloc in use {b['malloc_mb']:+.1f} MB "
          f"(unbounded: {4000 * kc['declared'] / 1024:.1f} MB)")
    for i, x in enumerate(asyncio.run(residual()), 1):
        print(f"  after client session {i} (4000 keys) closed: malloc in use {x['malloc']:+.2f} MB against the start "
              f"(peak {x['peak_malloc']:+.1f}), RSS {x['rss']:+.1f} MB with {x['free']:.1f} MB free in malloc's arenas; "
              f"malloc_trim(0) gave back {x['trimmed']:.1f} MB (RSS then {x['rss_trimmed']:+.1f}); Python objects grown: {x['objects']}")
    print(f"  kept by the daemon per local client process that sent a 5 MB message and exited: {asyncio.run(client_restart_cost()):.1f} MB")
    if args.measure_only:
        return 0
    r = asyncio.run(soak(args))
    s, e = r["start"], r["end"]
    print(f"  ran {r['sim_s'] / 60:.1f} sim min in {r['wall_s'] / 60:.1f} wall min; legs: "
          + ", ".join(f"{k} {v}" for k, v in sorted(r["outcomes"].items())))
    print(f"  attacker sent: {r['sent'] or '(no report)'}; the topic flooder: {r['flood'] or '(no report)'}")
    w = r["looks"][-1].get("watch", {})
    print(f"  session bound {w.get('bound')} topics: {w.get('refused')} session(s) refused, {w.get('kept_out')} reconnection(s) "
          f"closed, {w.get('banned')} banned at the end; last: {w.get('last_refused') or '-'}")
    decode = sum(v for k, v in r["counters"].items() if k.endswith(".decode_errors") and isinstance(v, int))
    print(f"  daemon counted {decode} malformed or oversized payloads; services: "
          + ", ".join(f"{n} {h['state']}/{h['restarts']}r" for n, h in r["health"].items()))
    print(f"  threads {s['threads']} -> {e['threads']}; open file descriptors {s['fds']} -> {e['fds']}")
    print("  the daemon's allocator counters: " + ", ".join(f"{k.removeprefix('allocator.')} {v}" for k, v in r["counters"].items()
                                                         if k.startswith("allocator.")))
    print("  | look | RSS MB (after the bench's trim) | sim history MB | malloc in use MB | glibc free MB (after trim) "
          "| arenas | threads | fds | flooder's topics (open) |")
    print("  | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for x in r["looks"]:
        h, m = x["held"], x["res"]
        print(f"  | {x['name']} | {h['rss_mb']:.1f} ({m['rss_mb']:.1f}) | {h['hist_mb']:.1f} | {h['malloc_mb']:.1f} | "
              f"{h['malloc_free_mb']:.1f} ({m['malloc_free_mb']:.1f}) | {x['detail']['arenas']} | {h['threads']} | {h['fds']} | "
              f"{x['flood'].get('new_keys', 0)} ({x.get('live_topics', 0)}) |")
    print(f"  legs succeeded: {r['outcomes'].get('succeeded', 0)} of {sum(v for k, v in r['outcomes'].items() if not k.startswith('warm-up'))}")
    for x in r["looks"]:
        for when in ("pre", "detail"):
            d = x[when]
            print(f"  {x['name']:>6} {'before' if when == 'pre' else 'after'} trim: RSS anon {d['rss_anon_mb']:.1f} + file {d['rss_file_mb']:.1f} MB; "
                  f"resident in brk heap {d['map_heap_mb']:.1f}, thread-arena heaps {d['map_arenas_mb']:.1f} ({d['map_arena_heaps']:.0f}), "
                  f"stacks {d['map_stacks_mb']:.1f}, other anon {d['map_anon_mb']:.1f}, files {d['map_file_mb']:.1f}; glibc {d['arenas']} arenas: "
                  f"main {d['main_sys_mb']:.1f} MB (used {d['main_used_mb']:.1f}, free {d['main_free_mb']:.1f} in {d['main_free_chunks']} chunks), "
                  f"threads' {d['thr_sys_mb']:.1f} MB (used {d['thr_used_mb']:.1f}, free {d['thr_free_mb']:.1f} in {d['thr_free_chunks']} chunks), "
                  f"mapped {d['mmapped_mb']:.1f} MB in {d['mmapped_chunks']}; pymalloc {d['py_arenas']:.0f} arenas, "
                  f"{d['py_alloc_mb']:.1f} MB in blocks, {d['py_avail_mb']:.1f} free blocks, {d['py_empty_mb']:.1f} empty pools; "
                  f"biggest thread arenas (nr, MB, free MB, free chunks): {d['top_thr']}")
    if r["after"] is not None:
        a = r["after"]
        t = r["after_trim"]
        print(f"  5 s after the attackers' sessions closed: RSS {a['rss_mb']:.1f} MB, malloc in use {a['malloc_mb']:.1f} MB "
              f"(+{a['malloc_free_mb']:.1f} free), threads {a['threads']}, fds {a['fds']}; after malloc_trim(0): RSS "
              f"{t['rss_mb']:.1f} MB (gave back {t['trimmed']:.1f}), malloc in use {t['malloc_mb']:.1f} MB")
    step = max(1, len(r["samples"]) // 8)
    print("  over time (sim min: RSS MB, of it sim history MB / threads / fds): " + "  ".join(
        f"{t:.1f}: {x['rss_mb']:.0f},{x['hist_mb']:.1f}/{x['threads']}/{x['fds']}" for t, x in r["samples"][::step] + r["samples"][-1:]))
    for before, after in zip(r["looks"], r["looks"][1:]):
        grown = [(n, c - before["objects"].get(n, 0)) for n, c in after["objects"].items()]
        grown = sorted((g for g in grown if g[1] > 0), key=lambda g: -g[1])[:8]
        print(f"  objects grown {before['name']} -> {after['name']}: " + (", ".join(f"{n} +{c}" for n, c in grown) or "none"))
        if before["snap"] is not None and after["snap"] is not None:
            for line in _top_growth(before["snap"], after["snap"], n=8):
                print(f"    grew: {line}")
    t = split_growth(r["looks"], kc["declared"], "res")
    print(f"  after the bench's own malloc_trim(0) at each look (not judged): RSS {t['rss']:+.1f} MB = sim history {t['hist']:+.1f} "
          f"+ zenoh key state {t['zenoh_keys']:+.1f} + the rest {t['rest']:+.1f} MB")
    g = split_growth(r["looks"], kc["declared"])
    bound = int(w.get("bound") or 0)
    key_budget = 2 * bound * kc["declared"] / 1024.0  # two client sessions, each at most its bound
    ok_keys = bound > 0 and g["zenoh_keys"] <= key_budget and (w.get("refused") or 0) >= 1
    print(f"  growth {r['looks'][0]['name']} -> {r['looks'][-1]['name']} between two single looks as held (not judged): RSS "
          f"{g['rss']:+.1f} MB = sim history {g['hist']:+.1f} MB + zenoh key state {g['zenoh_keys']:+.1f} MB ({g['keys']:+d} topics "
          f"open x {kc['declared']:.1f} kB; bounded at {key_budget:.1f} MB: {bound} per session) + the rest {g['rest']:+.1f} MB "
          f"(malloc in use {g['malloc']:+.1f} MB, of it beyond the key state {g['malloc_rest']:+.1f} MB; free memory glibc keeps "
          f"{g['free']:+.1f} MB)")
    for a, b in zip(r["looks"], r["looks"][1:]):
        if a["name"] in ("start", "warm-up"):
            print("  " + what_grew(a, b))
    series = rest_series(r["trims"], kc["declared"])
    trend = trend_verdict([x[0] for x in series], [x[1] for x in series], r["sim_s"] / 60.0, args.warmup_minutes,
                          args.rest_limit_mb)
    step = max(1, len(series) // 12)
    print(f"  RSS just after each of the daemon's {len(series)} trims, less the history and the key state (sim min: MB): "
          + "  ".join(f"{t:.1f}: {y:.1f}" for t, y in series[::step] + series[-1:]))
    print(f"  the rule: {trend['n']} samples after the {args.warmup_minutes:g}-min warm-up (warm-up step {trend['step']:+.1f} MB, "
          f"the whole series' first to last {trend['whole']:+.1f} MB); slope {trend['slope'] * 60:+.2f} MB per sim hour, lag-1 "
          f"autocorrelation {trend['r1']:.2f} (effective samples {trend['n_eff']:.1f}); growth over the run's "
          f"{r['sim_s'] / 60:.1f} sim min {trend['growth']:+.1f} MB, 95 % interval [{trend['low']:+.1f}, {trend['high']:+.1f}] "
          f"against {args.rest_limit_mb:g} MB: {trend['verdict']}; key state bounded and the flooder refused: "
          f"{'yes' if ok_keys else 'NO'}")
    ok = trend["verdict"] == "PASS" and ok_keys
    print(f"  verdict: {'PASS' if ok else 'FAIL' if trend['verdict'] == 'FAIL' or not ok_keys else 'INCONCLUSIVE'}")
    return 0 if ok else 1


def rest_series(trims: list[dict], kb_per_key: float) -> list[tuple[float, float]]:
    """The series the rule judges: (sim minutes, resident MB right after a trim of the daemon's
    own less the sim's history and zenoh's state for the topics remote sessions held open)."""
    return [(x["t_min"], x["rss_mb"] - x["hist_mb"] - x["live_topics"] * kb_per_key / 1024.0) for x in trims]


def what_grew(a: dict, b: dict) -> str:
    """One look to the next, each after a trim of the bench's own: RSS less the history, with
    malloc in use, glibc's free memory, Python's object arenas (1 MiB each) and the rest
    (mapped code and files, stacks, pages pinned between live chunks), and the live objects that
    grew by type: what a warm-up consists of."""
    x, y = a["res"], b["res"]
    rss = (y["rss_mb"] - y["hist_mb"]) - (x["rss_mb"] - x["hist_mb"])
    malloc = y["malloc_mb"] - x["malloc_mb"]  # the history is one allocation of its capacity: in use from the start
    free = y["malloc_free_mb"] - x["malloc_free_mb"]
    py = (b["detail"]["py_arenas"] - a["detail"]["py_arenas"]) * 2**20 / 1e6
    anon = b["detail"]["rss_anon_mb"] - a["detail"]["rss_anon_mb"]
    files = b["detail"]["rss_file_mb"] - a["detail"]["rss_file_mb"]
    grown = sorted(((n, c - a["objects"].get(n, 0)) for n, c in b["objects"].items() if c > a["objects"].get(n, 0)),
                   key=lambda g: -g[1])[:6]
    return (f"{a['name']} -> {b['name']} (each after the bench's trim): RSS less history {rss:+.1f} MB (anonymous {anon:+.1f}, "
            f"files {files:+.1f}); malloc in use {malloc:+.1f} MB, glibc free {free:+.1f} MB, Python's object "
            f"arenas {py:+.1f} MB; objects grown: " + (", ".join(f"{n} +{c}" for n, c in grown) or "none"))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
