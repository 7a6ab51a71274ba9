"""Replay a recording onto a bus at the recorded pace (``amrd replay``, like ``ros2 bag play``).

The raw channels' payloads are published exactly as recorded, each at its recorded arrival time
(``log_time``) scaled by ``rate``. With ``publish_clock`` the replayer also publishes ``clock``
(``ClockTick``) so a daemon run with ``--recorded-clock`` lives in the recording's time: the
recorded clock is ``log_time + offset``, the offset being the largest ``stamp - log_time`` of the
first seconds of the recording (a message is never received before it is stamped, so the least
delayed message is the best estimate of the publisher's clock at arrival).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..messages.types import ClockTick
from .mcap_file import ReadReport, RecordingError, read_bus_messages
from .topics import matches

OFFSET_WINDOW_NS = 5_000_000_000


@dataclass
class ReplayStats:
    published: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    clock_ticks: int = 0
    duration_s: float = 0.0
    complete_file: bool = True
    problem: str = ""


def recording_span(path: str | Path) -> tuple[int, int, float]:
    """(first log time, last log time, clock offset in seconds) of the raw channels; only the
    first seconds are read when the file has its summary."""
    last_from_summary = _summary_end_ns(path)
    first = last = None
    offset = None
    for rec in read_bus_messages(path, report=ReadReport()):
        if first is None:
            first = rec.log_time_ns
        last = rec.log_time_ns
        if rec.log_time_ns - first > OFFSET_WINDOW_NS:
            if last_from_summary is not None:
                break
            continue
        if rec.publish_time_ns != rec.log_time_ns:
            d = (rec.publish_time_ns - rec.log_time_ns) / 1e9
            offset = d if offset is None else max(offset, d)
    if first is None or last is None:
        raise RecordingError(f"{path}: no bus messages in the recording")
    if last_from_summary is not None:
        last = max(last, last_from_summary)
    return first, last, 0.0 if offset is None else offset


def _summary_end_ns(path: str | Path) -> int | None:
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
        return None if summary is None or summary.statistics is None else int(summary.statistics.message_end_time)
    except Exception:  # noqa: BLE001 - no summary (a killed recorder): the caller reads it all
        return None


async def replay(bus: Any, path: str | Path, *, rate: float = 1.0, start_s: float | None = None,
                 end_s: float | None = None, topics: list[str] | None = None, loop: bool = False,
                 publish_clock: bool = True, clock_period_s: float = 0.02, stop: asyncio.Event | None = None,
                 on_start: Callable[[float], None] | None = None) -> ReplayStats:
    if not rate > 0:
        raise ValueError(f"rate must be > 0, got {rate!r}")
    stop = stop or asyncio.Event()
    stats = ReplayStats()
    first_ns, last_ns, offset_s = recording_span(path)
    start_ns = first_ns + int((start_s or 0.0) * 1e9)
    end_ns = last_ns + 1 if end_s is None else first_ns + int(end_s * 1e9)
    if start_ns >= end_ns:
        raise ValueError(f"nothing to replay: --start {start_s} s is not before --end {end_s} s "
                         f"(the recording lasts {(last_ns - first_ns) / 1e9:.1f} s)")
    # position in the recording (log ns) as a function of the wall clock
    position = {"wall0": time.monotonic(), "log0": start_ns}

    def now_log_ns() -> int:
        return int(position["log0"] + (time.monotonic() - position["wall0"]) * rate * 1e9)

    async def clock_pump() -> None:
        while True:
            log_ns = min(now_log_ns(), end_ns)
            bus.publish("clock", ClockTick(stamp=log_ns / 1e9 + offset_s, rate=rate))
            bus.flush_remote()
            stats.clock_ticks += 1
            await asyncio.sleep(clock_period_s)

    clock_task = asyncio.ensure_future(clock_pump()) if publish_clock else None
    if on_start is not None:
        on_start((end_ns - start_ns) / 1e9)
    t_begin = time.monotonic()
    try:
        while not stop.is_set():
            position.update(wall0=time.monotonic(), log0=start_ns)
            report = ReadReport()
            for rec in read_bus_messages(path, start_ns=start_ns, end_ns=end_ns, report=report):
                if topics and not any(matches(p, rec.topic) for p in topics):
                    continue
                delay = (rec.log_time_ns - now_log_ns()) / 1e9 / rate
                if delay > 0:
                    try:
                        async with asyncio.timeout(delay):
                            await stop.wait()
                    except TimeoutError:
                        pass
                if stop.is_set():
                    break
                bus.publish_bytes(rec.topic, rec.payload)
                bus.flush_remote()  # the recorded pace is the point: nothing held for a batch (a peer bus)
                stats.published += 1
                stats.per_topic[rec.topic] = stats.per_topic.get(rec.topic, 0) + 1
            stats.complete_file, stats.problem = report.complete, report.problem
            stats.loops += 1
            if not loop:
                break
    finally:
        if clock_task is not None:
            clock_task.cancel()
            await asyncio.gather(clock_task, return_exceptions=True)
        stats.duration_s = time.monotonic() - t_begin
    return stats
