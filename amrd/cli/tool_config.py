"""The ``--config`` of a tool (``amrd slam``, ``record``, ``view``, ``amrctl snapshot``): the
file's config, or the defaults when none is given."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from ..config import AmrdConfig


def add_config_argument(p: argparse.ArgumentParser, uses: str) -> None:
    """The tool's ``--config``: a daemon config file, of which the tool reads ``uses``."""
    p.add_argument("--config", metavar="FILE", help=f"daemon config file for {uses} (defaults otherwise)")


def tool_config(path: str | None, prog: str) -> AmrdConfig | None:
    """The config at ``path`` (defaults when None); None after printing ``prog: <error>`` on
    stderr when the file cannot be read or is invalid (the caller exits with its usage code)."""
    from ..config import AmrdConfig, ConfigError, load_config

    try:
        return load_config(path) if path else AmrdConfig()
    except ConfigError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None
