"""Record from a live bus: raw subscriptions on the topic patterns into an ``McapRecorder``.

Shared by ``amrd record`` (its own process) and the daemon's ``recorder`` service. Messages are
taken as raw bytes (no decode on zenoh's thread: the recorder decodes once, for the views, when
it writes) into one bounded queue per pattern, large enough to ride out a slow disk for a few
seconds; what still overflows is counted as ``drops``.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any, Callable

from .mcap_file import McapRecorder

QUEUE_MESSAGES = 20000


@dataclass
class LiveStats:
    received: int = 0
    drops: int = 0


async def record_bus(bus: Any, patterns: list[str], get_recorder: Callable[[], McapRecorder], stop: asyncio.Event,
                     *, on_ready: Callable[[], None] | None = None, stats: LiveStats | None = None,
                     flush_period_s: float = 1.0) -> LiveStats:
    """Write every message of ``patterns`` to ``get_recorder()`` (called per message, so a caller
    can rotate files) until ``stop`` is set; then write what the subscriptions already hold and
    return. A ``RecordingError`` from the recorder (full disk) propagates."""
    stats = stats if stats is not None else LiveStats()
    subs = [bus.subscribe(p, None, maxsize=QUEUE_MESSAGES) for p in patterns]

    async def pump(sub: Any) -> None:
        # ends when the subscription is closed and drained
        async for topic, payload in sub.items():
            stats.received += 1
            get_recorder().write(topic, payload, time.time_ns())

    async def flusher() -> None:  # a quiet bus still gets its last chunk onto the disk
        while True:
            await asyncio.sleep(flush_period_s)
            get_recorder().flush()

    tasks = [asyncio.ensure_future(pump(s)) for s in subs]
    flush_task = asyncio.ensure_future(flusher())
    stopper = asyncio.ensure_future(stop.wait())
    if on_ready is not None:
        on_ready()
    try:
        done, _ = await asyncio.wait({stopper, flush_task, *tasks}, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            if t is not stopper and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]
        for s in subs:
            s.close()
        flush_task.cancel()
        for r in await asyncio.gather(*tasks, return_exceptions=True):
            if isinstance(r, BaseException) and not isinstance(r, asyncio.CancelledError):
                raise r
    finally:
        stopper.cancel()
        flush_task.cancel()
        for s in subs:
            stats.drops += s.drops
            s.close()
        for t in tasks:
            t.cancel()
    return stats
