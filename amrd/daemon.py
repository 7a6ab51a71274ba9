"""The daemon: one bus, the configured services under supervision, health, status, systemd.

    daemon = Daemon(config)
    await daemon.start()   # open the bus, start services in config order, READY=1
    await daemon.wait()    # until SIGTERM/SIGINT or request_stop()
    await daemon.stop()    # STOPPING=1, stop services in reverse order, close the bus

``run_daemon(config)`` does all of that with signal handlers and returns the exit code.

Services start one after the other, each ``start()`` awaited before the next begins, because
later services depend on earlier ones (the sim world creates the pseudo-terminals the LiDAR and
MCU drivers open). They stop in reverse order, so the motor path (i2c_writer, last) sends its zero
duty cycles while everything upstream still exists. A service whose first start fails does not
hold the others back: it is restarted with backoff in the background.

Safe state: a *critical* service (``Service.critical``, overridden by ``supervisor.critical``)
that ends up ``failed`` stops the motors -- the arbiter's latched stop (``cmd/stop``
``engage``) when the arbiter runs, otherwise the motor stage itself is stopped (its ``stop()``
writes zero duty cycles and clears the enables), and when the motor stage is what failed, the
MCU's own DC watchdog stops the wheels after ``mcu.firmware.command_timeout_s``. The daemon's
state becomes ``degraded`` (status reply, ``health/daemon``, systemd ``STATUS=``) and, with
``systemd.stop_watchdog_on_critical_failure``, the WATCHDOG=1 pings stop so that systemd
restarts the daemon. READY=1 is sent only once every critical service runs.
"""

from __future__ import annotations

import asyncio
import importlib
import os
import signal
import time
from typing import Any

import structlog

from . import allocator
from .bus import Bus, BusError, Queryable
from .clock import Clock
from .config import AmrdConfig
from .messages.queries import Refusal, StatusReply, StatusRequest, StopRequest
from .messages.types import Health
from .sdnotify import SdNotifier
from .service import Service, ServiceContext
from .supervisor import ServiceRunner, make_context

_log = structlog.get_logger("amrd.daemon")

DAEMON_HEALTH_NAME = "daemon"


def load_service_class(name: str) -> type[Service]:
    """Import the class registered under ``name`` in ``amrd.services.REGISTRY``."""
    from .services import REGISTRY

    try:
        target = REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown service {name!r}; known: {', '.join(sorted(REGISTRY))}") from None
    module_name, _, class_name = target.partition(":")
    module = importlib.import_module(module_name)
    cls = getattr(module, class_name, None)
    if cls is None:
        raise ImportError(f"{module_name} has no class {class_name!r} (REGISTRY entry {name!r})")
    if not (isinstance(cls, type) and issubclass(cls, Service)):
        raise TypeError(f"{target} is not a Service subclass")
    return cls


class _FailedImport(Service):
    """Stands in for a service whose module cannot be imported: every start raises the import
    error, so it is reported (and eventually marked failed) like any other crash."""

    kind = "unavailable"
    error: BaseException

    async def start(self) -> None:
        raise self.error

    async def run(self) -> None:  # pragma: no cover - start always raises
        raise self.error


class Daemon:
    def __init__(self, config: AmrdConfig, *, clock: Clock | None = None, extras: dict[str, Any] | None = None,
                 bus: Bus | None = None) -> None:
        self.config = config
        scale = config.sim.time_scale if config.sim is not None else 1.0
        self.clock = clock or Clock(scale)
        self.extras: dict[str, Any] = extras if extras is not None else {}
        self.bus: Bus | None = bus
        self._owns_bus = bus is None
        self.runners: dict[str, ServiceRunner] = {}
        self.notifier = SdNotifier(enabled=config.systemd.notify, watchdog=config.systemd.watchdog)
        self.state = "created"
        self.stop_reason = ""
        self.started_at: float | None = None
        self._stop_event = asyncio.Event()
        self._tasks: list[asyncio.Task[None]] = []
        self._status_q: Queryable | None = None
        self._stopped = False
        self._start_lock = asyncio.Lock()
        self._last_summary = ""
        self.failed_critical: list[str] = []  # critical services that failed, in order
        self.motor_stop = ""  # how the safe state stopped the motors
        self._ready_sent = False
        self._watchdog_task: asyncio.Task[None] | None = None
        self._safe_tasks: set[asyncio.Task[None]] = set()
        self.malloc_policy: allocator.Policy | None = None
        self.trimmer = allocator.Trimmer(config.allocator.trim_period_s)

    # --- public API -----------------------------------------------------------------------
    async def start(self) -> None:
        async with self._start_lock:
            if self.state != "created":
                raise RuntimeError(f"Daemon.start() called twice (state {self.state})")
            self.state = "starting"
            self.started_at = time.monotonic()
            self.notifier.status("starting")
            self._apply_malloc_policy()
            if self.bus is None:
                self.bus = Bus(self.config)  # raises EndpointInUse / NotConnected
            _log.info("bus_open", mode=self.bus.mode, listen=self.bus.listen, connect=self.bus.connect, prefix=self.bus.prefix)
            self._status_q = self.bus.declare_queryable("status", self._handle_status, request=StatusRequest, owner=DAEMON_HEALTH_NAME)
            loop = asyncio.get_running_loop()
            self._watchdog_task = loop.create_task(self.notifier.run_watchdog(), name="sd-watchdog")
            self._tasks.append(self._watchdog_task)
            self._tasks.append(loop.create_task(self._publish_health_forever(), name="health"))
            for name in self.config.services:
                if self._stop_event.is_set():
                    break
                runner = self._build_runner(name)
                self.runners[name] = runner
                self.notifier.status(f"starting {name}")
                # A SIGTERM during a long start (numba warm-up) must not wait for it to finish.
                starting = asyncio.ensure_future(runner.start())
                stop_wait = asyncio.ensure_future(self._stop_event.wait())
                await asyncio.wait({starting, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
                stop_wait.cancel()
                if not starting.done():
                    starting.cancel()
                    break
                ok = starting.result()
                (_log.info if ok else _log.error)("service started" if ok else "service did not start",
                                                  service=name, state=runner.state)
            if self._stop_event.is_set():  # SIGTERM while starting: no READY=1, stop() follows
                _log.info("daemon_start_interrupted", started=list(self.runners))
                return
            if self.state == "starting":
                self.state = "running"
            failed = [n for n, r in self.runners.items() if r.state not in ("running", "degraded", "stopped")]
            # Every start() returned (numba kernels are warm): now systemd may consider us up,
            # unless a critical service is not running yet (then READY=1 waits for it).
            self._ready_if_critical_run()
            self._publish_health()
            _log.info("daemon_started", services=list(self.runners), not_running=failed, robot_id=self.config.robot_id,
                      ready=self._ready_sent, waiting_for=self._critical_not_running())

    async def wait(self) -> None:
        await self._stop_event.wait()

    def request_stop(self, reason: str = "") -> None:
        if not self._stop_event.is_set():
            self.stop_reason = reason or "requested"
            _log.info("daemon_stop_requested", reason=self.stop_reason)
        else:
            _log.warning("daemon_already_stopping", reason=reason,
                         note=f"each service gets supervisor.stop_timeout_s = {self.config.supervisor.stop_timeout_s:g} s")
        self._stop_event.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop_event.is_set()

    async def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self._stop_event.set()
        self.state = "stopping"
        self.notifier.stopping(status=f"stopping: {self.stop_reason or 'requested'}")
        _log.info("daemon_stopping", order=list(reversed(self.runners)))
        try:
            for name in reversed(list(self.runners)):
                runner = self.runners[name]
                t0 = time.monotonic()
                try:
                    await runner.stop()
                except Exception:  # one service's failure to stop must not keep the others running
                    _log.exception("service_stop_failed", service=name)
                _log.info("service_stopped", service=name, state=runner.state, took_s=round(time.monotonic() - t0, 3))
            for t in self._tasks + list(self._safe_tasks):
                t.cancel()
            await asyncio.gather(*self._tasks, *self._safe_tasks, return_exceptions=True)
            self._tasks.clear()
            if self.bus is not None and not self.bus.closed:
                try:
                    self._publish_health()  # last word: every service "stopped"
                except BusError:
                    pass
        finally:
            # Always close the session: a zenoh session left open hangs the process at exit.
            if self.bus is not None and not self.bus.closed:
                if self._status_q is not None:
                    self._status_q.close()
                if self._owns_bus:
                    self.bus.close()
            self.state = "stopped"
            self.notifier.close()
        _log.info("daemon_stopped", reason=self.stop_reason)

    def service(self, name: str) -> Service:
        runner = self.runners.get(name)
        if runner is None:
            raise KeyError(f"no service {name!r} in this daemon; running: {', '.join(self.runners) or 'none'}")
        if runner.instance is None:
            raise KeyError(f"service {name!r} has no instance yet (state {runner.state})")
        return runner.instance

    def health(self) -> dict[str, dict[str, Any]]:
        return {name: r.health_dict() for name, r in self.runners.items()}

    def daemon_health(self) -> dict[str, Any]:
        """Daemon-level counters: bus decode errors and drops per topic."""
        assert self.bus is not None
        counters: dict[str, Any] = {}
        for topic, st in self.bus.topic_stats().items():
            counters[f"bus.{topic}.received"] = st["received"]
            counters[f"bus.{topic}.drops"] = st["drops"]
            counters[f"bus.{topic}.decode_errors"] = st["decode_errors"]
        counters["bus.callback_errors"] = self.bus._callback_errors
        counters["bus.published"] = self.bus.published
        watch = getattr(self.bus, "session_watch", None)
        if watch is not None:  # remote sessions over bus.limits.max_declarations_per_session
            for k, v in watch.stats().items():
                counters[f"bus.sessions.{k}"] = v
        states = [r.state for r in self.runners.values()]
        for s in ("running", "restarting", "failed", "stopped"):
            counters[f"services.{s}"] = states.count(s)
        if self.started_at is not None:
            counters["uptime_s"] = round(time.monotonic() - self.started_at, 3)
        counters.update({f"allocator.{k}": v for k, v in self._allocator_counters().items()})
        last = ""
        for topic, st in self.bus.topic_stats().items():
            if st["last_error"]:
                last = f"{topic}: {st['last_error']}"
        if self.failed_critical:
            counters["degraded_reason"] = f"critical {', '.join(self.failed_critical)} failed; {self.motor_stop or 'stopping the motors'}"
        return {"state": self.state, "restarts": 0, "last_error": last, "counters": counters}

    # --- internals ------------------------------------------------------------------------
    def _apply_malloc_policy(self) -> None:
        """The allocator section, before the bus opens (zenoh's threads take their arenas then)."""
        cfg = self.config.allocator
        self.malloc_policy = allocator.apply_policy(cfg.arena_max, cfg.mmap_threshold_kb * 1024, cfg.trim_threshold_kb * 1024)
        self.trimmer.note_arenas()
        _log.info("malloc_policy", glibc=allocator.available(), arena_max=self.malloc_policy.arena_max,
                  arenas_before=self.malloc_policy.arenas_before, mmap_threshold_bytes=self.malloc_policy.mmap_threshold_bytes,
                  trim_threshold_bytes=self.malloc_policy.trim_threshold_bytes, refused=self.malloc_policy.refused,
                  trim_period_s=cfg.trim_period_s)

    def _allocator_counters(self) -> dict[str, Any]:
        if not allocator.available():
            return {}
        p = self.malloc_policy
        return {"rss_mb": round(allocator.rss_bytes() / 1e6, 3), "arena_max": p.arena_max if p is not None else 0,
                "mmap_threshold_kb": p.mmap_threshold_bytes // 1024 if p is not None else 0, **self.trimmer.counters()}

    def _build_runner(self, name: str) -> ServiceRunner:
        assert self.bus is not None
        scope = self.bus.scoped(name)
        ctx: ServiceContext = make_context(name, self.config, scope, self.clock, self.extras)
        try:
            cls = load_service_class(name)
            factory: Any = cls
        except Exception as exc:  # the import error is reported as the service's crash
            _log.error("service_load_failed", service=name, error=f"{type(exc).__name__}: {exc}")
            err = exc

            def factory(c: ServiceContext, _err: BaseException = err) -> Service:
                svc = _FailedImport(c)
                svc.error = _err
                return svc

        runner = ServiceRunner(name, factory, ctx, scope, self.config.supervisor, on_state=self._publish_one)
        runner.critical = bool(getattr(factory, "critical", True))  # type: ignore[attr-defined]
        return runner

    def _publish_one(self, runner: ServiceRunner) -> None:
        """A state change (crash, restart, failed) is published at once, not at the next period."""
        if self.bus is not None and not self.bus.closed:
            self.bus.publish(f"health/{runner.name}", runner.health_message(self.clock.now()))
        if self._stopped or self._stop_event.is_set():
            return
        if runner.state == "failed" and self.is_critical(runner.name) and runner.name not in self.failed_critical:
            task = asyncio.get_running_loop().create_task(self._enter_safe_state(runner), name=f"safe-state:{runner.name}")
            self._safe_tasks.add(task)
            task.add_done_callback(self._safe_tasks.discard)
        elif runner.state == "running" and self.state in ("running", "degraded"):
            self._ready_if_critical_run()

    # --- safe state -----------------------------------------------------------------------
    def is_critical(self, name: str) -> bool:
        override = self.config.supervisor.critical.get(name)
        if override is not None:
            return override
        runner = self.runners.get(name)
        return bool(getattr(runner, "critical", True)) if runner is not None else True

    def _critical_not_running(self) -> list[str]:
        return [n for n, r in self.runners.items() if self.is_critical(n) and r.state not in ("running", "degraded", "stopped")]

    def _ready_if_critical_run(self) -> None:
        if self._ready_sent or self.state not in ("running", "degraded"):
            return
        waiting = self._critical_not_running()
        summary = self._summary()
        self._last_summary = summary
        if waiting:
            self.notifier.status(f"{summary}; READY waits for critical {', '.join(waiting)}")
            return
        self._ready_sent = True
        self.notifier.ready(status=summary)
        _log.info("daemon_ready", robot_id=self.config.robot_id)

    async def _enter_safe_state(self, runner: ServiceRunner) -> None:
        name = runner.name
        self.failed_critical.append(name)
        self.state = "degraded"
        reason = f"critical service {name} failed: {runner.last_error or 'no error recorded'}"
        _log.error("safe_state_motors_stopped", reason=reason)
        how = await self._stop_motors(name, reason)
        self.motor_stop = how
        if self.config.systemd.stop_watchdog_on_critical_failure and self._watchdog_task is not None:
            self._watchdog_task.cancel()  # systemd's WatchdogSec= then restarts the daemon
        summary = self._summary()
        self._last_summary = summary
        self.notifier.status(summary)
        self._publish_health()
        _log.error("safe_state", reason=reason, motors=how,
                   watchdog="stopped" if self.config.systemd.stop_watchdog_on_critical_failure else "fed")

    def _hold_safe_state(self) -> None:
        """While degraded the arbiter's stop stays latched: a release on cmd/stop is undone."""
        if not self.failed_critical or not self.motor_stop.startswith("arbiter"):
            return
        arbiter = self.runners.get("arbiter")
        inst: Any = arbiter.instance if arbiter is not None else None
        if inst is not None and getattr(inst, "stop_latched", True) is False and callable(getattr(inst, "engage_stop", None)):
            _log.warning("safe state: the arbiter's stop was released while degraded; engaged again")
            inst.engage_stop(f"critical {', '.join(self.failed_critical)} failed")

    async def _stop_motors(self, failed: str, reason: str) -> str:
        """Stop the wheels by the highest stage that still works; says which."""
        assert self.bus is not None
        arbiter = self.runners.get("arbiter")
        if arbiter is not None and failed != "arbiter" and arbiter.state in ("running", "degraded"):
            engage = getattr(arbiter.instance, "engage_stop", None)
            if callable(engage):  # in-process: no bus round trip, nothing a remote can delay
                try:
                    engage(reason)
                    return "arbiter stop engaged"
                except Exception as exc:
                    _log.error("safe_state_engage_failed", error=f"{type(exc).__name__}: {exc}")
            try:
                reply = await self.bus.query("cmd/stop", StopRequest(op="engage", reason=reason), timeout=1.0)
                if reply.get("ok"):
                    return "arbiter stop engaged"
                _log.error("safe_state_stop_refused", reply=reply)
            except BusError as exc:
                _log.error("safe_state_stop_failed", error=str(exc))
        writer = self.runners.get("i2c_writer")
        if writer is not None and failed != "i2c_writer" and writer.state in ("running", "degraded", "restarting", "starting"):
            await writer.stop()  # its stop() writes zero duty cycles and clears the enables
            return "i2c_writer stopped (zero duty cycles)"
        if writer is None and arbiter is None:
            return "no motor stage in this daemon"
        timeout = self.config.mcu.firmware.command_timeout_s
        return f"motor path down: the MCU's DC watchdog stops the wheels within {timeout:g} s"

    def _publish_health(self) -> None:
        if self.bus is None or self.bus.closed:
            return
        stamp = self.clock.now()
        for name, runner in self.runners.items():
            try:
                self.bus.publish(f"health/{name}", runner.health_message(stamp))
            except Exception as exc:  # a bad counter value must not stop health for the others
                _log.warning("health_publish_failed", service=name, error=f"{type(exc).__name__}: {exc}")
        d = self.daemon_health()
        self.bus.publish(f"health/{DAEMON_HEALTH_NAME}", Health(stamp=stamp, service=DAEMON_HEALTH_NAME, state=d["state"],
                                                              restarts=0, last_error=d["last_error"], counters=d["counters"]))

    def _summary(self) -> str:
        """One line for systemd's STATUS= (shown by ``systemctl status amrd``)."""
        not_running = [f"{n} {r.state}" for n, r in self.runners.items() if r.state not in ("running", "degraded", "stopped")]
        degraded = [n for n, r in self.runners.items() if r.health_dict()["state"] == "degraded"]
        line = f"running {len(self.runners) - len(not_running)}/{len(self.runners)} services"
        if self.failed_critical:
            line = f"degraded: critical {', '.join(self.failed_critical)} failed, {self.motor_stop or 'stopping the motors'}; " + line
        if not_running:
            line += f"; {', '.join(not_running)}"
        if degraded:
            line += f"; degraded: {', '.join(degraded)}"
        return line

    async def _publish_health_forever(self) -> None:
        period = self.config.supervisor.health_period_s
        while True:
            await asyncio.sleep(period)
            try:
                self._hold_safe_state()
                self.trimmer.maybe_trim()
                self._publish_health()
                if self.state in ("running", "degraded") and self._ready_sent:
                    summary = self._summary()
                    if summary != self._last_summary:
                        self._last_summary = summary
                        self.notifier.status(summary)
            except Exception as exc:
                _log.warning("health_publish_failed", error=f"{type(exc).__name__}: {exc}")

    async def _handle_status(self, request: StatusRequest) -> StatusReply | Refusal:
        services = self.health()
        if request.service is not None:
            name = request.service
            if name not in services:
                return Refusal(error=f"status: no service {name!r}; running: {', '.join(services) or 'none'}",
                               reason="no_such_service", field="service")
            services = {name: services[name]}
        # the subscriptions' counts first, the daemon's per-topic totals after: zenoh's threads
        # go on counting meanwhile, and a total read first could be behind the counts it sums
        subscriptions = self.bus.subscription_stats() if self.bus is not None else []
        return StatusReply(robot_id=self.config.robot_id, pid=os.getpid(), state=self.state,
                           uptime_s=round(time.monotonic() - (self.started_at or time.monotonic()), 3),
                           services=services, daemon=self.daemon_health(), subscriptions=subscriptions,
                           queryables=self.bus.queryable_stats() if self.bus is not None else [])


async def run_daemon(config: AmrdConfig, *, clock: Clock | None = None, extras: dict[str, Any] | None = None,
                     bus: Bus | None = None) -> int:
    """Run until SIGTERM/SIGINT; 0 on a clean stop, 1 when the daemon could not start."""
    daemon = Daemon(config, clock=clock, extras=extras, bus=bus)
    loop = asyncio.get_running_loop()
    installed = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        try:
            loop.add_signal_handler(sig, daemon.request_stop, f"signal {sig.name}")
            installed.append(sig)
        except (NotImplementedError, RuntimeError):  # not the main thread
            pass
    try:
        try:
            await daemon.start()
        except BusError as exc:
            _log.error("daemon_start_failed", error=str(exc))
            return 1
        await daemon.wait()
        return 0
    finally:
        await daemon.stop()
        for sig in installed:
            loop.remove_signal_handler(sig)
