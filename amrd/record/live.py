"""Record from a live bus: raw subscriptions on the topic patterns into a sink (an
``McapRecorder`` or a ``RotatingRecorder``), for ``amrd record`` (its own process; the daemon's
``recorder`` service runs it as a child process, so the recording never shares the daemon's GIL).

Messages are taken as raw bytes (no decode on zenoh's thread) and handed to one writer thread,
which decodes them for the ROS 2 views, serialises and compresses: the event loop only moves
bytes. Each subscription's queue is large enough to ride out a slow disk for seconds; what still
overflows is counted as ``drops``; what a congested link dropped before it reached the recorder
(a topic whose ``bus.qos`` drops) as ``lost`` (the gaps in each publisher's sequence numbers).
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

QUEUE_MESSAGES = 20000


class Sink(Protocol):
    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None: ...
    def flush(self) -> None: ...


@dataclass
class LiveStats:
    received: int = 0
    drops: int = 0  # overflows of the subscriptions already closed
    written: int = 0
    subscriptions: list[Any] = field(default_factory=list)  # the open ones
    bus: Any = None

    def pending_drops(self) -> int:
        """Overflows so far of the subscriptions still open."""
        return sum(s.drops for s in self.subscriptions)

    def lost(self) -> int:
        """Messages the publishers sent that never reached this recorder (sequence gaps: dropped
        by a congested link, ``bus.qos``), over every topic recorded."""
        return 0 if self.bus is None else sum(int(t.get("lost", 0)) for t in self.bus.topic_stats().values())


async def record_bus(bus: Any, patterns: list[str], sink: Sink, stop: asyncio.Event,
                     *, on_ready: Callable[[], None] | None = None, stats: LiveStats | None = None,
                     flush_period_s: float = 1.0) -> LiveStats:
    """Write every message of ``patterns`` to ``sink`` until ``stop`` is set; then write what
    the subscriptions already hold and return. An exception of the sink (``RecordingError``: a
    full disk) ends the recording and propagates."""
    stats = stats if stats is not None else LiveStats()
    stats.bus = bus
    loop = asyncio.get_running_loop()
    items: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
    failed = asyncio.Event()
    errors: list[BaseException] = []

    def writer() -> None:
        while True:
            try:
                item = items.get(timeout=flush_period_s)
            except queue.Empty:
                item = ()  # type: ignore[assignment]  # a quiet bus still gets its last chunk onto the disk
            try:
                if item is None:
                    sink.flush()
                    return
                if item == ():
                    sink.flush()
                    continue
                sink.write(*item)
                stats.written += 1
            except BaseException as exc:  # noqa: BLE001 - handed to the loop, which raises it
                errors.append(exc)
                loop.call_soon_threadsafe(failed.set)
                return

    thread = threading.Thread(target=writer, name="amrd-recorder-writer", daemon=True)
    thread.start()
    subs = [bus.subscribe(p, None, maxsize=QUEUE_MESSAGES) for p in patterns]
    stats.subscriptions = subs

    async def pump(sub: Any) -> None:
        # ends when the subscription is closed and drained
        async for topic, payload in sub.items():
            stats.received += 1
            items.put((topic, payload, time.time_ns()))

    tasks = [asyncio.ensure_future(pump(s)) for s in subs]
    waits = [asyncio.ensure_future(stop.wait()), asyncio.ensure_future(failed.wait())]
    if on_ready is not None:
        on_ready()
    try:
        await asyncio.wait({*waits, *tasks}, return_when=asyncio.FIRST_COMPLETED)
        for s in subs:
            s.close()
        for r in await asyncio.gather(*tasks, return_exceptions=True):
            if isinstance(r, BaseException) and not isinstance(r, asyncio.CancelledError):
                raise r
    finally:
        for w in waits:
            w.cancel()
        stats.subscriptions = []
        for s in subs:
            stats.drops += s.drops
            s.close()
        for t in tasks:
            t.cancel()
        items.put(None)  # the writer ends after what is queued
        await asyncio.to_thread(thread.join)
    if errors:
        raise errors[0]
    return stats
