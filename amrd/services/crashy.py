"""A service that crashes on purpose, for supervision tests and demonstrations.

Not for production configs. Its behaviour comes from ``ctx.extras["crashy"]`` (a dict, in-process
tests) or from environment variables (a daemon started as a subprocess), never from a config
section:

    crash_after_s / AMRD_CRASHY_AFTER_S   seconds of run() before it raises (default 1.0;
                                           "inf" or "never": it never crashes)
    crash_in      / AMRD_CRASHY_IN         "run" (default) or "start": where it raises
    topic         / AMRD_CRASHY_TOPIC      a topic it subscribes to and counts (default "crashy/in"),
                                           so the fuzz test has a subscriber to hit

Health counters: ``runs`` (start() calls), ``received`` (valid messages on the topic).
"""

from __future__ import annotations

import math
import os
from typing import Any

from amrd.messages import Message
from amrd.service import Service


class CrashyCrash(RuntimeError):
    """The deliberate crash."""


def _setting(extras: dict[str, Any], key: str, env: str, default: str) -> str:
    own = extras.get("crashy") or {}
    if key in own:
        return str(own[key])
    return os.environ.get(env, default)


class CrashyService(Service):
    kind = "crashy"
    critical = False  # a test helper; tests make it critical with supervisor.critical: {crashy: true}

    async def start(self) -> None:
        extras = self.ctx.extras
        text = _setting(extras, "crash_after_s", "AMRD_CRASHY_AFTER_S", "1.0").strip().lower()
        try:
            after = math.inf if text in ("inf", "never") else float(text)
        except ValueError:
            raise ValueError(f"crashy: crash_after_s must be a number of seconds or 'never', got {text!r}") from None
        if not after >= 0:
            raise ValueError(f"crashy: crash_after_s must be >= 0, got {after}")
        self.crash_after_s = after
        self.crash_in = _setting(extras, "crash_in", "AMRD_CRASHY_IN", "run")
        if self.crash_in not in ("run", "start"):
            raise ValueError(f"crashy: crash_in must be 'run' or 'start', got {self.crash_in!r}")
        self.topic = _setting(extras, "topic", "AMRD_CRASHY_TOPIC", "crashy/in")
        self.health.inc("runs")
        if self.crash_in == "start":
            raise CrashyCrash("crashing in start() on purpose")
        self.sub = self.bus.subscribe(self.topic, Message, maxsize=16)

    async def run(self) -> None:
        t_end = self.clock.now() + self.crash_after_s
        while True:
            remaining = t_end - self.clock.now()
            if remaining <= 0:
                raise CrashyCrash(f"crashing on purpose after {self.crash_after_s:g} s")
            try:
                await self.sub.get(timeout=min(remaining, 1.0) / self.clock.scale if math.isfinite(remaining) else 1.0)
            except TimeoutError:
                continue
            self.health.inc("received")

    async def stop(self) -> None:
        self.health.inc("stops")
