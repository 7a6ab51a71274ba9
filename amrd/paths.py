"""Where amrd finds the data it ships: default configs, maps and scenarios live in the package
(``amrd/etc``, read with the package, so an installed wheel runs from any directory); the
repository's top-level ``etc`` is a link to that folder, so ``etc/sim.yaml`` reads the same in a
checkout."""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
DATA_DIR = PACKAGE_DIR / "etc"


def resolve_data_path(path: str | os.PathLike[str]) -> str:
    """A configured path: absolute as given; relative to the working directory when it exists
    there, else the shipped file of that name (``etc/maps/seed_room.yaml`` works from any
    directory and after a non-editable install); a path found in neither is returned as given,
    so the error that follows names what the user wrote."""
    p = Path(os.path.expanduser(os.fspath(path)))
    if p.is_absolute() or p.exists():
        return str(p)
    q = PACKAGE_DIR / p
    return str(q) if q.exists() else str(p)
