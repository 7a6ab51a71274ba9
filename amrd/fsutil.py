"""Crash-safe file writing: every file amrd or one of its tools writes goes through here.

``atomic_write_bytes(path, data)`` (and ``atomic_write_text``, ``atomic_writer``) write to a
temporary file in the same folder, ``fsync`` it, ``rename`` it over ``path`` and ``fsync`` the
folder, so a reader sees either the previous file whole or the new file whole -- never a
truncated one -- after a crash, a power cut or a full disk (the failed write raises and leaves
the previous file untouched). Maps, recordings, experiment runs, trajectories, certificates:
use these, never ``open(path, "w")`` on the destination itself.

A stream that is written for minutes (an MCAP recording, a LiDAR capture) cannot be held in a
temporary file until the end without losing it all on a kill: ``PartFile(path)`` streams to
``NAME.part`` beside ``NAME`` (readable as far as it got: MCAP's chunks, a capture's records) and
renames it to ``NAME`` only when it is closed cleanly, so a file named ``NAME`` is always whole and
a ``.part`` left behind says "this one was cut off".

A set of files that must change together (a map's YAML and its image) is written image first,
YAML last: the YAML names the image, so the pair a reader opens is always consistent as long as
each new image gets a new name or the old one stays valid until the YAML is replaced.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, BinaryIO

PART_SUFFIX = ".part"


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return  # some file systems do not open folders; the rename itself is still atomic
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike[str], mode: str = "wb", *, file_mode: int | None = None,
                  encoding: str | None = None, newline: str | None = None) -> Iterator[IO]:
    """``with atomic_writer(p) as fh: fh.write(...)``: ``p`` is replaced only if the block succeeds."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_writer mode must be 'w' or 'wb', got {mode!r}")
    dest = Path(path)
    folder = dest.parent if str(dest.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=folder)
    try:
        text = mode == "w"
        with os.fdopen(fd, mode, encoding=encoding if text else None, newline=newline if text else None) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        if file_mode is not None:
            os.chmod(tmp, file_mode)
        elif dest.exists():
            os.chmod(tmp, dest.stat().st_mode & 0o7777)
        else:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(folder)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, mode: int | None = None) -> None:
    with atomic_writer(path, "wb", file_mode=mode) as fh:
        fh.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, mode: int | None = None, encoding: str = "utf-8") -> None:
    with atomic_writer(path, "w", file_mode=mode, encoding=encoding) as fh:
        fh.write(text)


def part_path(path: str | os.PathLike[str]) -> Path:
    """Where ``PartFile(path)`` streams to until it is closed: ``NAME.part`` beside ``NAME``."""
    p = Path(path)
    return p.with_name(p.name + PART_SUFFIX)


class PartFile:
    """A binary stream written to ``NAME.part`` and renamed to ``NAME`` by a clean ``close()``.

    ``file`` is the open ``.part`` file (write to it, or hand it to a library's writer).
    ``close()`` flushes, fsyncs, renames over ``NAME`` and fsyncs the folder; ``abandon()`` (after
    a failed write, or when the writer is killed) closes it and leaves the ``.part`` as it is.
    An ``OSError`` from ``close()`` leaves the ``.part`` too, and propagates.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.part_path = part_path(self.path)
        self.file: BinaryIO = open(self.part_path, "wb")  # noqa: SIM115 - closed by close() or abandon()
        self.committed = False

    def close(self) -> None:
        if self.committed:
            return
        if self.file.closed:
            raise ValueError(f"{self.part_path} was abandoned; it cannot be committed")
        try:
            self.file.flush()
            os.fsync(self.file.fileno())
        except BaseException:
            self.abandon()
            raise
        self.file.close()
        os.replace(self.part_path, self.path)
        self.committed = True
        _fsync_dir(self.path.parent if str(self.path.parent) else Path("."))

    def abandon(self) -> None:
        with contextlib.suppress(OSError):
            self.file.close()

    def __enter__(self) -> PartFile:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abandon()
