"""The process's malloc policy (glibc): how many arenas, fixed thresholds, a periodic trim.

glibc gives each thread that allocates while another holds an arena its own arena, up to
8 x cores (zenoh's Rust runtime alone runs about 40 threads), and each arena keeps the memory
freed in it for reuse: a resident process that only grows although what it has in use does
not. Its mmap threshold also drifts up to the largest block freed so far (32 MB at most), so
after one large message every buffer up to that size is carved out of an arena instead of being
mapped and unmapped. ``apply_policy`` caps the arenas and fixes the thresholds with ``mallopt``
(in force only for arenas made afterwards: the daemon calls it before its bus opens, before
zenoh's threads exist); ``Trimmer`` gives free pages back with ``malloc_trim(0)`` at a period
(the health loop calls it) and counts what that released and cost, and the resident memory
right after it (the figure to watch for a leak: between two trims the arenas hold what was
freed since). ``child_environment`` gives a child process the same arena cap and thresholds as
glibc's environment variables, in force from its first allocation. On another C library (musl)
every call is a no-op and ``available()`` is false.

``malloc_info()`` reads glibc's per-arena report (``malloc_info(0, FILE*)``, XML): each arena's
size, free bytes in fastbins and in the other bins (the top chunk included) and their counts.
"""

from __future__ import annotations

import ctypes
import os
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
M_ARENA_TEST = -7
M_ARENA_MAX = -8

_PAGE = os.sysconf("SC_PAGE_SIZE")
# how often the health loop reads the arena count and malloc's totals when it does not trim
# (each read walks every arena's free lists under its lock)
STATS_PERIOD_S = 10.0


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]


def _libc() -> Any:
    try:
        libc = ctypes.CDLL(None)
        libc.mallinfo2.restype = _MallInfo2
        libc.malloc_trim.argtypes = [ctypes.c_size_t]
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.open_memstream.restype = ctypes.c_void_p
        libc.open_memstream.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_size_t)]
        libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
        libc.fclose.argtypes = [ctypes.c_void_p]
        libc.free.argtypes = [ctypes.c_void_p]
        return libc
    except (OSError, AttributeError):  # not glibc (musl has no mallinfo2 / malloc_info)
        return None


_LIBC = _libc()


def available() -> bool:
    """Whether this process runs on glibc's malloc (the policy applies)."""
    return _LIBC is not None


@dataclass(frozen=True)
class Arena:
    """One arena of glibc's report: bytes it has from the system, free bytes in fastbins and in
    the other bins (its top chunk included), and how many free chunks each holds."""

    index: int
    system_bytes: int
    fast_free_bytes: int
    fast_free_chunks: int
    free_bytes: int
    free_chunks: int

    @property
    def in_use_bytes(self) -> int:
        return self.system_bytes - self.fast_free_bytes - self.free_bytes


@dataclass(frozen=True)
class MallocInfo:
    arenas: list[Arena] = field(default_factory=list)
    mmapped_bytes: int = 0
    mmapped_chunks: int = 0


def malloc_info() -> MallocInfo:
    """glibc's per-arena report, parsed (empty on another C library)."""
    if _LIBC is None:
        return MallocInfo()
    buf, size = ctypes.c_void_p(), ctypes.c_size_t()
    stream = _LIBC.open_memstream(ctypes.byref(buf), ctypes.byref(size))
    if not stream:
        return MallocInfo()
    try:
        _LIBC.malloc_info(0, stream)
    finally:
        _LIBC.fclose(stream)
    try:
        text = ctypes.string_at(buf.value, size.value) if buf.value else b""
    finally:
        _LIBC.free(buf)
    root = ET.fromstring(text)
    arenas: list[Arena] = []
    for heap in root.findall("heap"):
        totals = {t.get("type"): t for t in heap.findall("total")}
        system = {s.get("type"): s for s in heap.findall("system")}
        arenas.append(Arena(index=int(heap.get("nr", len(arenas))),
                            system_bytes=int(system["current"].get("size", 0)),
                            fast_free_bytes=int(totals["fast"].get("size", 0)), fast_free_chunks=int(totals["fast"].get("count", 0)),
                            free_bytes=int(totals["rest"].get("size", 0)), free_chunks=int(totals["rest"].get("count", 0))))
    mmap = next((t for t in root.findall("total") if t.get("type") == "mmap"), None)
    return MallocInfo(arenas=arenas, mmapped_bytes=int(mmap.get("size", 0)) if mmap is not None else 0,
                      mmapped_chunks=int(mmap.get("count", 0)) if mmap is not None else 0)


def mallinfo() -> dict[str, float]:
    """glibc's totals over every arena (MB): in use (mapped chunks included), free and kept."""
    if _LIBC is None:
        return {"malloc_mb": float("nan"), "malloc_free_mb": float("nan")}
    m = _LIBC.mallinfo2()
    return {"malloc_mb": (m.uordblks + m.hblkhd) / 1e6, "malloc_free_mb": m.fordblks / 1e6}


def rss_bytes() -> int:
    """Resident memory of this process (what ``ps`` and systemd's MemoryCurrent see of it)."""
    with open("/proc/self/statm", "rb") as f:
        return int(f.read().split()[1]) * _PAGE


def trim() -> tuple[int, float, int]:
    """``malloc_trim(0)``: the top of every arena and every whole free page inside one back to
    the system; returns the resident bytes that released, the seconds it took and the resident
    bytes right after it (what the process holds: in use, or pinned between live chunks)."""
    if _LIBC is None:
        return 0, 0.0, 0
    before = rss_bytes()
    t0 = time.perf_counter()
    _LIBC.malloc_trim(0)
    took = time.perf_counter() - t0
    after = rss_bytes()
    return before - after, took, after


# glibc reads these at a process's start, before its first allocation (mallopt(3), "ENVIRONMENT"):
# what ``apply_policy`` sets, for a child process
_ENV = {"arena_max": ("MALLOC_ARENA_MAX", "glibc.malloc.arena_max"),
        "mmap_threshold_bytes": ("MALLOC_MMAP_THRESHOLD_", "glibc.malloc.mmap_threshold"),
        "trim_threshold_bytes": ("MALLOC_TRIM_THRESHOLD_", "glibc.malloc.trim_threshold")}


def child_environment(arena_max: int, mmap_threshold_bytes: int, trim_threshold_bytes: int,
                      base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child process that should run under the same policy as this one:
    ``base`` (default: this process's environment) with glibc's variables for each setting that
    is not 0 (0 leaves whatever the parent inherited, as ``apply_policy`` leaves glibc's own); the
    same settings in an inherited ``GLIBC_TUNABLES`` are dropped so that only ours is in force."""
    env = dict(os.environ if base is None else base)
    values = {"arena_max": arena_max, "mmap_threshold_bytes": mmap_threshold_bytes, "trim_threshold_bytes": trim_threshold_bytes}
    ours = {tunable for name, (_, tunable) in _ENV.items() if values[name] > 0}
    for name, (var, _) in _ENV.items():
        if values[name] > 0:
            env[var] = str(values[name])
    if ours and env.get("GLIBC_TUNABLES"):
        kept = [kv for kv in env["GLIBC_TUNABLES"].split(":") if kv.split("=", 1)[0] not in ours]
        if kept:
            env["GLIBC_TUNABLES"] = ":".join(kept)
        else:
            del env["GLIBC_TUNABLES"]
    return env


@dataclass
class Policy:
    """What ``apply_policy`` set: each mallopt that glibc took, and the arenas there were then
    (a cap set after more arenas exist leaves those in place)."""

    arena_max: int = 0
    mmap_threshold_bytes: int = 0
    trim_threshold_bytes: int = 0
    arenas_before: int = 0
    refused: list[str] = field(default_factory=list)


def apply_policy(arena_max: int, mmap_threshold_bytes: int, trim_threshold_bytes: int) -> Policy:
    """Cap the arenas and fix the thresholds (0: leave glibc's default). The cap binds only
    arenas not yet made, so this belongs before the process starts its threads."""
    policy = Policy(arenas_before=len(malloc_info().arenas))
    if _LIBC is None:
        return policy
    for param, value, name in ((M_ARENA_MAX, arena_max, "arena_max"), (M_MMAP_THRESHOLD, mmap_threshold_bytes, "mmap_threshold_bytes"),
                               (M_TRIM_THRESHOLD, trim_threshold_bytes, "trim_threshold_bytes")):
        if value <= 0:
            continue
        if _LIBC.mallopt(param, value) == 1:
            setattr(policy, name, value)
        else:
            policy.refused.append(name)
    return policy


class Trimmer:
    """``malloc_trim(0)`` at most every ``period_s`` (0: never), with its counts for health:
    calls, resident MB released in all and by the last call, the slowest call (ms)."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.trims = 0
        self.released_bytes = 0
        self.last_released_bytes = 0
        # resident memory right after the last trim: the figure to trend for a leak (a look at
        # any other moment also holds what was freed since the last trim, up to ~10 MB)
        self.last_rss_after_bytes = 0
        self.max_s = 0.0
        self.total_s = 0.0
        self._last = self._noted = time.monotonic()
        self.arenas = 0
        self.malloc_mb = float("nan")
        self.malloc_free_mb = float("nan")

    def note_arenas(self) -> None:
        """The arena count and malloc's totals (each walks every arena's free lists: read at
        a trim, not at every health message)."""
        self.arenas = len(malloc_info().arenas)
        m = mallinfo()
        self.malloc_mb, self.malloc_free_mb = m["malloc_mb"], m["malloc_free_mb"]

    def maybe_trim(self, now: float | None = None) -> bool:
        """Trim when the period is up (True); the arena count and malloc's totals are read
        then, and every ``STATS_PERIOD_S`` without trims."""
        now = time.monotonic() if now is None else now
        if _LIBC is None:
            return False
        if self.period_s <= 0 or now - self._last < self.period_s:
            if now - self._noted >= STATS_PERIOD_S:
                self._noted = now
                self.note_arenas()
            return False
        self._noted = now
        self._last = now
        released, took, after = trim()
        self.trims += 1
        self.last_released_bytes = released
        self.last_rss_after_bytes = after
        self.released_bytes += max(released, 0)
        self.total_s += took
        self.max_s = max(self.max_s, took)
        self.note_arenas()
        return True

    def counters(self) -> dict[str, float | int]:
        return {"arenas": self.arenas, "malloc_in_use_mb": round(self.malloc_mb, 3), "malloc_free_mb": round(self.malloc_free_mb, 3),
                "trims": self.trims, "trim_released_mb": round(self.released_bytes / 1e6, 3),
                "trim_last_released_mb": round(self.last_released_bytes / 1e6, 3),
                "rss_after_trim_mb": round(self.last_rss_after_bytes / 1e6, 3),
                "trim_ms_max": round(self.max_s * 1e3, 3),
                "trim_ms_mean": round(self.total_s * 1e3 / self.trims, 3) if self.trims else 0.0}
