"""Logging set-up: structlog everywhere, one line per event.

* stdout is not a terminal (systemd/journald, a pipe, a test): JSON lines with an ISO-8601 UTC
  timestamp, ``level``, ``event``, the bound context (``service=...``) and the traceback as text.
* stdout is a terminal: structlog's coloured console renderer.

The standard ``logging`` module (asyncio's "Task exception was never retrieved", libraries) is
routed through the same renderer so the journal never mixes formats.
"""

from __future__ import annotations

import logging
import sys
from typing import IO, Any

import structlog

LEVELS = {"debug": logging.DEBUG, "info": logging.INFO, "warning": logging.WARNING, "error": logging.ERROR}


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
