"""Supervision of one service: start, run, crash handling, restart with backoff, stop.

A ``ServiceRunner`` owns one service name. Its supervise task runs the lifecycle

    build -> start() -> run() -> stop()

and treats any exception from the constructor, ``start()`` (or a start that outlives
``start_timeout_s``) or ``run()`` as a crash (the time numba spends compiling kernels during
``start()`` is not counted against ``start_timeout_s``, up to ``compile_timeout_s``: a cold
cache compiles for minutes under load, and that start is slow, not hung; health says
``compiling`` and ``start_compile_s`` meanwhile): it is logged with its traceback, ``stop()`` is
called on the crashed instance, everything the instance declared on the bus is undeclared, and a
*fresh* instance is built after an exponential backoff (``backoff_initial_s * backoff_factor**
(n-1)``, capped at ``backoff_max_s``, n = crashes within ``window_s``). More than
``max_restarts`` crashes within ``window_s`` mark the service ``failed`` (like systemd's
StartLimitBurst/StartLimitIntervalSec). A fresh instance per attempt means a crash cannot leave
half-updated state behind; the health counters carry over, so totals stay cumulative.

``run()`` returning normally means the service finished its job: it is stopped and not restarted.

States published on ``health/<name>``: starting, running, degraded (running, but the service said
it is not delivering), restarting, stopped, failed.
"""

from __future__ import annotations

import asyncio
import collections
import math
import threading
import time
import traceback
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import structlog
from numba.core import event as numba_event

from .bus import BusScope
from .config.core import SupervisorConfig
from .messages.types import Health
from .service import HealthCounters, Service, ServiceContext


class _StopRequested(Exception):
    """Internal: stop() interrupted a lifecycle step."""


def _plain_counter(value: Any) -> Any:
    """Counters go through msgpack: numpy scalars become Python, non-finite floats stay floats
    (msgpack carries them), anything else unknown becomes its str()."""
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain_counter(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain_counter(v) for k, v in value.items()}
    return str(value)


class CompileClock(numba_event.Listener):
    """Seconds numba has spent compiling in this process (any thread) while it is installed
    (``numba:compile`` fires on a cache miss only; nested compiles count once)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._since = 0.0
        self._total = 0.0

    def on_start(self, event: object) -> None:
        with self._lock:
            if self._depth == 0:
                self._since = time.monotonic()
            self._depth += 1

    def on_end(self, event: object) -> None:
        with self._lock:
            self._depth = max(0, self._depth - 1)
            if self._depth == 0:
                self._total += time.monotonic() - self._since

    @property
    def compiling(self) -> bool:
        return self._depth > 0

    def seconds(self) -> float:
        with self._lock:
            return self._total + (time.monotonic() - self._since if self._depth else 0.0)


class ServiceRunner:
    def __init__(self, name: str, factory: Callable[[ServiceContext], Service], ctx: ServiceContext,
                 scope: BusScope, config: SupervisorConfig,
                 on_state: Callable[[ServiceRunner], None] | None = None) -> None:
        self.name = name
        self.on_state = on_state  # called on every state change (the daemon publishes health at once)
        self.factory = factory
        self.ctx = ctx
        self.scope = scope
        self.cfg = config
        self.log = ctx.log
        self.instance: Service | None = None
        self.state = "starting"
        self.restarts = 0
        self.crash_count = 0
        self.last_error = ""
        self.last_error_time = 0.0
        self.started_at: float | None = None
        self._crash_times: collections.deque[float] = collections.deque()
        self._task: asyncio.Task[None] | None = None
        self._stop: asyncio.Future[None] | None = None
        self._first_attempt: asyncio.Event = asyncio.Event()
        self._compile: CompileClock | None = None  # while start() runs
        self.start_compile_s = 0.0  # numba's compiling during the last start()

    # --- public ---------------------------------------------------------------------------
    async def start(self) -> bool:
        """Start supervising; returns after the first start attempt (True if it succeeded)."""
        loop = asyncio.get_running_loop()
        self._stop = loop.create_future()
        self._task = loop.create_task(self._supervise(), name=f"supervise:{self.name}")
        waiter = loop.create_task(self._first_attempt.wait())
        await asyncio.wait({waiter, self._task}, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        return self.state in ("running", "degraded") or (self.state == "stopped" and not self.last_error)

    async def stop(self) -> None:
        """Stop the service (cancel its run, call its stop() within stop_timeout_s)."""
        if self._task is None:
            return
        if self._stop is not None and not self._stop.done():
            self._stop.set_result(None)
        # Cancelling run plus stop() each get stop_timeout_s; beyond that the task is abandoned.
        done, _ = await asyncio.wait({self._task}, timeout=2 * self.cfg.stop_timeout_s + 1.0)
        if not done:
            self.log.error("service_stop_abandoned", timeout_s=2 * self.cfg.stop_timeout_s + 1.0)
            self._task.cancel()
            self._set_state("stopped")
        self.scope.close()

    @property
    def task(self) -> asyncio.Task[None] | None:
        return self._task

    def health_dict(self) -> dict[str, Any]:
        h = self.ctx.health
        state = self.state
        if state == "running" and h.degraded_reason:
            state = "degraded"
        # The newest of the crash error and the service's own non-fatal error.
        last_error = self.last_error if self.last_error_time >= h.last_error_time else h.last_error
        counters: dict[str, Any] = {k: _plain_counter(v) for k, v in h.counters.items()}
        counters.update(self.scope.counters())
        counters["crashes"] = self.crash_count
        if h.degraded_reason:
            counters["degraded_reason"] = h.degraded_reason
        if self.started_at is not None and state in ("running", "degraded"):
            counters["uptime_s"] = round(time.monotonic() - self.started_at, 3)
        compile_clock = self._compile
        if compile_clock is not None:
            counters["compiling"] = compile_clock.compiling
            counters["start_compile_s"] = round(compile_clock.seconds(), 3)
        elif self.start_compile_s:
            counters["start_compile_s"] = round(self.start_compile_s, 3)
        return {"kind": getattr(self.instance, "kind", "") or self.name, "state": state, "restarts": self.restarts,
                "last_error": last_error, "counters": counters}

    def health_message(self, stamp: float) -> Health:
        d = self.health_dict()
        return Health(stamp=stamp, service=self.name, state=d["state"], restarts=d["restarts"],
                      last_error=d["last_error"], counters=d["counters"])

    # --- lifecycle ------------------------------------------------------------------------
    def _set_state(self, state: str) -> None:
        changed = state != self.state
        if changed:
            self.log.info("service_state", state=state, previous=self.state, restarts=self.restarts)
        self.state = state
        self.ctx.health.state = state
        if changed and self.on_state is not None:
            try:
                self.on_state(self)
            except Exception as exc:  # observers must not break supervision
                self.log.warning("service_state_observer_failed", error=f"{type(exc).__name__}: {exc}")

    async def _start(self, inst: Service) -> None:
        """``inst.start()`` within start_timeout_s plus the time numba compiles meanwhile."""
        clock = self._compile = CompileClock()
        try:
            with numba_event.install_listener("numba:compile", clock):
                await self._step(inst.start(), self.cfg.start_timeout_s, "start()", extra=clock)
        finally:
            self.start_compile_s = clock.seconds()
            self._compile = None
            if self.start_compile_s >= 1.0:
                self.log.info("service_start_compiled", compile_s=round(self.start_compile_s, 1),
                              note="numba compiled kernels its cache did not hold (amrd warmup fills it)")

    async def _step(self, coro: Coroutine[Any, Any, Any], timeout: float | None, what: str,
                    extra: CompileClock | None = None) -> Any:
        """Run one lifecycle step as its own task so stop() (or a timeout) can interrupt it;
        ``extra``: time that does not count against ``timeout`` (up to compile_timeout_s)."""
        assert self._stop is not None
        task = asyncio.ensure_future(coro)
        t0 = time.monotonic()
        done: set[Any] = set()
        allowance = 0.0
        while True:
            left = None
            if timeout is not None:
                allowance = min(extra.seconds(), self.cfg.compile_timeout_s) if extra is not None else 0.0
                left = timeout + allowance - (time.monotonic() - t0)
                if left <= 0:
                    break
            done, _ = await asyncio.wait({task, self._stop}, timeout=left, return_when=asyncio.FIRST_COMPLETED)
            if done or extra is None:
                break
        if task in done:
            try:
                return task.result()
            except asyncio.CancelledError:
                raise RuntimeError(f"{what} was cancelled from inside the service") from None
        task.cancel()
        await asyncio.wait({task}, timeout=self.cfg.stop_timeout_s)
        if not task.done():
            self.log.error("service_ignores_cancellation", step=what, timeout_s=self.cfg.stop_timeout_s)
        elif not task.cancelled() and task.exception() is not None and self._stop.done():
            self.log.warning("service_cancel_raised", step=what, error=repr(task.exception()))
        if self._stop.done():
            raise _StopRequested
        raise TimeoutError(f"{what} did not finish within {timeout:g} s"
                           + (f" (and {allowance:.1f} s of numba compiling)" if allowance else ""))

    async def _stop_instance(self, inst: Service | None) -> None:
        if inst is not None:
            task = asyncio.ensure_future(inst.stop())
            done, _ = await asyncio.wait({task}, timeout=self.cfg.stop_timeout_s)
            if not done:
                task.cancel()
                self.log.error("service_stop_timeout", timeout_s=self.cfg.stop_timeout_s)
            elif not task.cancelled() and task.exception() is not None:
                exc = task.exception()
                self.log.error("service_stop_failed", error=f"{type(exc).__name__}: {exc}",
                               traceback="".join(traceback.format_exception(exc)))
        # Whatever the instance declared goes, so the next instance can declare it again.
        self.scope.close()

    def _record_crash(self, exc: BaseException, where: str) -> bool:
        """Log the crash; True when the service may be restarted."""
        now = time.monotonic()
        self.crash_count += 1
        self._crash_times.append(now)
        while self._crash_times and now - self._crash_times[0] > self.cfg.window_s:
            self._crash_times.popleft()
        self.last_error = f"{where}: {type(exc).__name__}: {exc}"
        self.last_error_time = time.time()
        self.log.error("service_crashed", where=where, error=f"{type(exc).__name__}: {exc}",
                       exc_info=exc, crashes_in_window=len(self._crash_times), restarts=self.restarts)
        return len(self._crash_times) <= self.cfg.max_restarts

    def _backoff_s(self) -> float:
        n = max(1, len(self._crash_times))
        # exponent is bounded so factor**n cannot overflow for long-lived flapping services
        delay = self.cfg.backoff_initial_s * self.cfg.backoff_factor ** min(n - 1, 64)
        return min(self.cfg.backoff_max_s, delay) if math.isfinite(delay) else self.cfg.backoff_max_s

    async def _supervise(self) -> None:
        assert self._stop is not None
        try:
            while True:
                inst: Service | None = None
                where = "__init__"
                try:
                    self._set_state("starting")
                    inst = self.factory(self.ctx)
                    self.instance = inst
                    where = "start()"
                    await self._start(inst)
                    self.started_at = time.monotonic()
                    self._set_state("running")
                    self._first_attempt.set()
                    where = "run()"
                    await self._step(inst.run(), None, where)
                    self.log.info("service_finished")
                    await self._stop_instance(inst)
                    self._set_state("stopped")
                    return
                except _StopRequested:
                    await self._stop_instance(inst)
                    self._set_state("stopped")
                    return
                except Exception as exc:
                    may_restart = self._record_crash(exc, where)
                    await self._stop_instance(inst)
                    self.started_at = None
                    if not may_restart:
                        self._set_state("failed")
                        self.log.error("service_failed", crashes=len(self._crash_times),
                                       window_s=self.cfg.window_s, max_restarts=self.cfg.max_restarts)
                        return
                    delay = self._backoff_s()
                    self._set_state("restarting")
                    self._first_attempt.set()
                    self.log.info("service_restarting", delay_s=round(delay, 3))
                    done, _ = await asyncio.wait({self._stop}, timeout=delay)
                    if done:
                        self._set_state("stopped")
                        return
                    self.restarts += 1
        finally:
            self._first_attempt.set()


def make_context(name: str, config: Any, scope: BusScope, clock: Any, extras: dict[str, Any]) -> ServiceContext:
    return ServiceContext(name=name, config=config, bus=scope, clock=clock,  # type: ignore[arg-type]
                          log=structlog.get_logger("amrd.service").bind(service=name),
                          health=HealthCounters(), extras=extras)
