"""systemd notify protocol (sd_notify(3)), without libsystemd.

The daemon runs as ``Type=notify``: it sends ``READY=1`` once every service has started,
``STATUS=...`` lines for ``systemctl status``, ``STOPPING=1`` when it begins to shut down and,
when the unit sets ``WatchdogSec=``, ``WATCHDOG=1`` at half of ``WATCHDOG_USEC``.

The watchdog pings come from a task on the daemon's own event loop, never from a thread: a loop
that is blocked (a stuck numba call, a blocking read) stops pinging and systemd restarts the
daemon -- which is the point of the watchdog.

Messages are datagrams on the AF_UNIX socket named by ``NOTIFY_SOCKET``; a name starting with
``@`` is in the abstract namespace (leading NUL byte). Sending never raises: a daemon must not
die because systemd went away; failures are logged once.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Mapping
from typing import Any

import structlog

_log = structlog.get_logger("amrd.sdnotify")


def _socket_address(name: str) -> str | bytes:
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name


class SdNotifier:
    """Sends notifications when ``NOTIFY_SOCKET`` is set; a silent no-op otherwise."""

    def __init__(self, env: Mapping[str, str] | None = None, *, enabled: bool = True, watchdog: bool = True) -> None:
        env = os.environ if env is None else env
        name = env.get("NOTIFY_SOCKET", "") if enabled else ""
        if name and not (name.startswith("/") or name.startswith("@")):
            _log.warning("sdnotify_bad_socket", notify_socket=name)
            name = ""
        self.socket_name = name
        self._address = _socket_address(name) if name else None
        self._sock: socket.socket | None = None
        self._failed = False
        self.sent: list[str] = []  # last few messages, for debugging and health
        self.watchdog_interval_s = self._watchdog_interval(env) if (enabled and watchdog) else None

    @staticmethod
    def _watchdog_interval(env: Mapping[str, str]) -> float | None:
        usec = env.get("WATCHDOG_USEC", "")
        if not usec:
            return None
        pid = env.get("WATCHDOG_PID", "")
        if pid and pid.isdigit() and int(pid) != os.getpid():
            return None  # the watchdog is meant for another process (our parent, say)
        try:
            value = int(usec)
        except ValueError:
            _log.warning("sdnotify_bad_watchdog_usec", watchdog_usec=usec)
            return None
        if value <= 0:
            return None
        # sd_watchdog_enabled(3): "send keep-alive notifications at half the timeout"
        return value / 2e6

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **fields: Any) -> bool:
        """Send ``KEY=value`` lines in one datagram; True when sent."""
        if self._address is None:
            return False
        lines = []
        for k, v in fields.items():
            text = str(v).replace("\n", " ")
            lines.append(f"{k.upper()}={text}")
        data = "\n".join(lines).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(data, self._address)
        except OSError as exc:
            if not self._failed:
                _log.warning("sdnotify_failed", notify_socket=self.socket_name, error=str(exc))
                self._failed = True
            return False
        self._failed = False
        self.sent = (self.sent + [data.decode()])[-16:]
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify(ready=1, **({"status": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(status=text)

    def stopping(self, status: str | None = None) -> bool:
        return self.notify(stopping=1, **({"status": status} if status else {}))

    def watchdog(self) -> bool:
        return self.notify(watchdog=1)

    async def run_watchdog(self) -> None:
        """Ping at half of WATCHDOG_USEC from this event loop until cancelled; returns at once
        when systemd did not ask for a watchdog."""
        interval = self.watchdog_interval_s
        if interval is None or self._address is None:
            return
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            self.watchdog()
            next_t += interval
            now = loop.time()
            if next_t < now:  # the loop was blocked: do not send a burst to catch up
                next_t = now + interval
            await asyncio.sleep(next_t - now)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
