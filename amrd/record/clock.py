"""A daemon clock that follows a replayed recording (ROS's ``use_sim_time`` with ``/clock``).

``amrd replay`` publishes ``clock`` (``ClockTick``: the recorded daemon's time and the replay
rate); ``RecordedClock`` interpolates between ticks with the monotonic clock, so services that
compare message stamps with ``clock.now()`` (stale-pose and blind-scan timeouts) judge recorded
messages as they were judged live. Before the first tick it counts from 0 (as ROS time does before
``/clock``): the first tick is a jump forward, which ``Rate`` loops take as having fallen behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

from ..clock import Clock
from ..messages.types import ClockTick


class RecordedClock(Clock):
    def __init__(self) -> None:
        super().__init__(1.0)
        self._tick_stamp = 0.0
        self._tick_mono = time.monotonic()
        self.scale = 1.0
        self.ticks = 0
        self._task: asyncio.Task[None] | None = None
        self._sub: Any = None

    def now(self) -> float:
        return self._tick_stamp + (time.monotonic() - self._tick_mono) * self.scale

    def on_tick(self, tick: ClockTick) -> None:
        self._tick_stamp = tick.stamp
        self._tick_mono = time.monotonic()
        self.scale = tick.rate
        self.ticks += 1

    def follow(self, bus: Any) -> None:
        """Follow ``clock`` on ``bus`` (call on the event loop)."""
        self._sub = bus.subscribe("clock", ClockTick, maxsize=1)

        async def run() -> None:
            async for tick in self._sub:
                self.on_tick(tick)

        self._task = asyncio.ensure_future(run())

    async def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


async def run_on_recorded_clock(config: Any) -> int:
    """``amrd run --recorded-clock``: the daemon on a ``RecordedClock`` following its own bus."""
    from ..bus import Bus, BusError
    from ..daemon import run_daemon
    from ..log import get_logger

    clock = RecordedClock()
    try:
        bus = Bus(config)
    except BusError as exc:
        get_logger("amrd.run").error("cannot start the daemon", error=str(exc))
        return 1
    clock.follow(bus)
    try:
        return await run_daemon(config, clock=clock, bus=bus)
    finally:
        await clock.close()
        bus.close()
