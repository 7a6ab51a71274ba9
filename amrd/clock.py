"""Time source for every service.

All algorithm timing uses message stamps taken from this clock, so the simulation can run
faster (or slower) than real time: a ``Clock`` with ``scale=2`` advances two seconds per
wall-clock second and its ``sleep`` waits half as long. On the robot the scale is 1.
"""

from __future__ import annotations

import asyncio
import time


class Clock:
    """Monotonic clock, optionally scaled. ``now()`` is in seconds (sim seconds when scaled)."""

    def __init__(self, scale: float = 1.0) -> None:
        if not (scale > 0.0) or scale != scale or scale == float("inf"):
            raise ValueError(f"clock scale must be a finite number > 0, got {scale!r}")
        self.scale = float(scale)
        self._t0_wall = time.monotonic()
        # Stamps start near the wall epoch so logs from several processes line up.
        self._t0 = time.time()

    def now(self) -> float:
        return self._t0 + (time.monotonic() - self._t0_wall) * self.scale

    def wall_to_clock(self, dt_wall: float) -> float:
        return dt_wall * self.scale

    def clock_to_wall(self, dt: float) -> float:
        return dt / self.scale

    async def sleep(self, dt: float) -> None:
        """Sleep ``dt`` clock seconds."""
        await asyncio.sleep(max(0.0, dt) / self.scale)

    async def sleep_until(self, t: float) -> None:
        await self.sleep(t - self.now())


class Rate:
    """Fixed-rate loop helper that does not drift: ``await rate.wait()`` each iteration."""

    def __init__(self, clock: Clock, hz: float) -> None:
        if not hz > 0:
            raise ValueError(f"rate must be > 0 Hz, got {hz!r}")
        self.clock = clock
        self.period = 1.0 / hz
        self._next = clock.now() + self.period

    async def wait(self) -> None:
        now = self.clock.now()
        if self._next < now - self.period:  # fell far behind: do not try to catch up in a burst
            self._next = now
        await self.clock.sleep_until(self._next)
        self._next += self.period
