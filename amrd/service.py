"""The service interface every coroutine service implements (Nav2: one server per capability).

Lifecycle, driven by the supervisor in ``amrd.daemon``:
  ``await svc.start()``  open devices, declare subscriptions/queryables, warm up numba kernels.
  ``await svc.run()``    the main loop. Returning means the service is done; raising is a crash
                         (logged with its traceback, restarted with exponential backoff).
  ``await svc.stop()``   release everything; motor paths send zero duty cycles here. Called
                         after ``run`` ends or is cancelled, and also after a failed ``start``.

Services never contain numerics: they move messages between the bus, drivers and the pure
algorithm modules.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Coroutine
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:  # pragma: no cover
    from .bus import Bus
    from .clock import Clock
    from .config import AmrdConfig


class HealthCounters:
    """Counters and gauges a service exposes on ``health/<name>``."""

    def __init__(self) -> None:
        self.counters: dict[str, Any] = {}
        self.state: str = "starting"
        self.last_error: str = ""
        self.last_error_time: float = 0.0
        self.degraded_reason: str = ""

    def inc(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    def set(self, key: str, value: Any) -> None:
        self.counters[key] = value

    def error(self, text: str) -> None:
        """Record a non-fatal error (bad input, a retry) without changing the state."""
        self.last_error = text
        self.last_error_time = time.time()
        self.inc("errors")

    def degrade(self, reason: str) -> None:
        """Mark the service as running but not delivering (e.g. LiDAR unplugged, pose untrusted)."""
        self.degraded_reason = reason

    def recover(self) -> None:
        self.degraded_reason = ""


@dataclasses.dataclass
class ServiceContext:
    """What a service gets from the daemon."""

    name: str
    config: AmrdConfig
    bus: Bus
    clock: Clock
    log: Any  # structlog BoundLogger bound with service=<name>
    health: HealthCounters
    extras: dict[str, Any] = dataclasses.field(default_factory=dict)  # e.g. sim handles (I2C target)


class Service:
    """Base class. Subclasses set ``kind`` (the registry name) and override the coroutines."""

    kind: ClassVar[str] = ""
    # A critical service that ends up ``failed`` puts the daemon in its safe state (motors
    # stopped, state ``degraded``); READY=1 waits until every critical service runs. Services
    # whose loss cannot make motion unsafe (a recorder, a test helper) set this False;
    # ``supervisor.critical`` in the config overrides it per service.
    critical: ClassVar[bool] = True

    def __init__(self, ctx: ServiceContext) -> None:
        self.ctx = ctx
        self.name = ctx.name
        self.config = ctx.config
        self.bus = ctx.bus
        self.clock = ctx.clock
        self.log = ctx.log
        self.health = ctx.health
        self._helpers: list[asyncio.Task[None]] = []

    # --- helper tasks: loops a service's run() keeps going beside its own ---------------------
    def spawn(self, coro: Coroutine[Any, Any, None]) -> asyncio.Task[None]:
        """Run ``coro`` beside ``run()``; ``check_helpers`` raises its error, ``cancel_helpers``
        ends it (call it in ``run()``'s ``finally``)."""
        task = asyncio.create_task(coro)
        self._helpers.append(task)
        return task

    def check_helpers(self) -> None:
        """Raise the error of a helper that failed, so the supervisor restarts the service."""
        for t in self._helpers:
            if t.done() and not t.cancelled() and t.exception() is not None:
                raise t.exception()  # type: ignore[misc]

    async def cancel_helpers(self) -> None:
        for t in self._helpers:
            t.cancel()
        await asyncio.gather(*self._helpers, return_exceptions=True)
        self._helpers = []

    async def run_ticks(self, step: Callable[[float], None], period_s: float) -> None:
        """``step(now)`` every ``period_s`` of the clock until cancelled, raising a failed
        helper's error first; the helpers end with it (a periodic ``run()``'s body)."""
        try:
            while True:
                self.check_helpers()
                step(self.clock.now())
                await self.clock.sleep(period_s)
        finally:
            await self.cancel_helpers()

    async def start(self) -> None:
        return None

    async def run(self) -> None:
        raise NotImplementedError

    async def stop(self) -> None:
        return None
