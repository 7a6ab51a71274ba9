"""Logging set-up: structlog everywhere, one line per event.

* stdout is not a terminal (systemd/journald, a pipe, a test): JSON lines with an ISO-8601 UTC
  timestamp, ``level``, ``event``, the bound context (``service=...``) and the traceback as text.
* stdout is a terminal: structlog's coloured console renderer.
* the stream is the journal (systemd sets ``JOURNAL_STREAM`` to its device:inode): each line
  starts with its syslog priority, ``<3>`` error ... ``<7>`` debug (sd-daemon(3)), so
  ``journalctl -u amrd -p err`` filters; journald strips the prefix, ``-o cat`` still shows JSON.

The standard ``logging`` module (asyncio's "Task exception was never retrieved", libraries) is
routed through the same renderer so the journal never mixes formats.
"""

from __future__ import annotations

import io
import logging
import os
import sys
from typing import IO, Any

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


# syslog priorities of sd-daemon(3)'s "<N>" line prefix
SYSLOG_PRIORITY = {"critical": 2, "exception": 3, "error": 3, "warning": 4, "warn": 4, "info": 6, "debug": 7}


def stream_is_journal(stream: IO[str]) -> bool:
    """True when ``stream`` is the journal's stream socket: systemd's ``JOURNAL_STREAM`` names its
    device and inode (the check systemd.exec(5) asks for: a child with stdout redirected to a
    file inherits the variable but not the socket)."""
    value = os.environ.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(v) for v in value.split(":"))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError, io.UnsupportedOperation):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


class JournalPriority:
    """Wraps the final renderer: ``<N>`` + the rendered line, N from the event's level."""

    def __init__(self, renderer: Any) -> None:
        self.renderer = renderer

    def __call__(self, logger: Any, method: str, event_dict: dict[str, Any]) -> str:
        level = str(event_dict.get("level") or method).lower()
        return f"<{SYSLOG_PRIORITY.get(level, 6)}>{self.renderer(logger, method, event_dict)}"


def _renderer(fmt: str, stream: IO[str]) -> Any:
    if fmt == "auto":
        isatty = getattr(stream, "isatty", None)
        fmt = "console" if isatty is not None and isatty() else "json"
    if fmt == "json":
        return structlog.processors.JSONRenderer(), True
    if fmt == "console":
        return structlog.dev.ConsoleRenderer(colors=getattr(stream, "isatty", lambda: False)()), False
    raise ValueError(f"log format must be auto, json or console, got {fmt!r}")


def configure_logging(level: str = "info", fmt: str = "auto", stream: IO[str] | None = None) -> None:
    """Configure structlog and stdlib logging. ``stream`` defaults to stdout (journald reads it);
    CLIs whose stdout is their output (amrctl) pass stderr."""
    if level not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)}, got {level!r}")
    stream = stream or sys.stdout
    renderer, is_json = _renderer(fmt, stream)
    if stream_is_journal(stream):
        renderer = JournalPriority(renderer)
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.stdlib.add_log_level,
        structlog.stdlib.add_logger_name,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    if is_json:
        # A traceback becomes one "exception" string field; the line stays one JSON object.
        shared.append(structlog.processors.format_exc_info)
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
    formatter = structlog.stdlib.ProcessorFormatter(
        foreign_pre_chain=shared,
        processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
    )
    handler = logging.StreamHandler(stream)
    handler.setFormatter(formatter)
    root = logging.getLogger()
    for h in list(root.handlers):
        if getattr(h, "_amrd", False):
            root.removeHandler(h)
    handler._amrd = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.setLevel(LEVELS[level])


def get_logger(name: str = "amrd", **bound: Any) -> Any:
    return structlog.get_logger(name).bind(**bound) if bound else structlog.get_logger(name)


class ChangeSummary:
    """Rate limit for a state that may flicker (a safety hold on a starved machine): the first
    change is logged in full at once, later ones within ``period_s`` of the last line are only
    counted, and one summary line carries them (how many changes, into which states) once the
    period has passed. ``change`` and ``due`` take the caller's clock; nothing here logs.

    ``change(now, state)`` -> True when this change gets its own line now (then ``take()`` gives
    the changes it also stands for); ``due(now)`` -> True when counted changes wait for their
    summary (then ``take()``); ``pending()`` at the end (a goal's end) for the last summary."""

    __slots__ = ("period_s", "changes", "_last_line", "_counted", "_into")

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self.changes = 0          # every change seen, logged or not
        self._last_line = -float("inf")
        self._counted = 0         # changes since the last line, not logged one by one
        self._into: dict[str, int] = {}

    def change(self, now: float, state: str) -> bool:
        self.changes += 1
        if now - self._last_line >= self.period_s:
            self._last_line = now
            return True
        self._counted += 1
        self._into[state] = self._into.get(state, 0) + 1
        return False

    def due(self, now: float) -> bool:
        return self._counted > 0 and now - self._last_line >= self.period_s

    def pending(self) -> int:
        return self._counted

    def take(self, now: float) -> tuple[int, dict[str, int]]:
        """The changes counted since the last line and the states they went into; a line is
        written now."""
        out = (self._counted, dict(self._into))
        self._counted, self._into = 0, {}
        self._last_line = now
        return out
