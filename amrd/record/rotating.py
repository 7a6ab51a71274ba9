"""A rolling flight recorder: ``McapRecorder`` files in a folder, a new one past a size or an age,
the oldest deleted beyond a count, and no recording while the disk's free space is under a floor.

Synchronous (the recording loop's writer thread calls it). It never raises on a full disk or a
failed write: it closes the file it was writing (whose chunks stay readable), pauses, and says why
in ``status()``; the next disk check that finds room again starts a new file. The file being
written is ``NAME.mcap.part`` until it is rotated or closed (see ``McapRecorder``).
"""

from __future__ import annotations

import os
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..fsutil import PART_SUFFIX, part_path
from .mcap_file import McapRecorder, RecordingError


class RotatingRecorder:
    def __init__(self, folder: str | os.PathLike[str], *, prefix: str, rotate_size_bytes: int, rotate_period_s: float,
                 max_files: int, min_free_bytes: int, disk_check_period_s: float, recorder_kwargs: dict[str, Any] | None = None,
                 free_bytes: Callable[[Path], int] | None = None, monotonic: Callable[[], float] = time.monotonic,
                 floor_setting: str = "recorder.min_free_mb") -> None:
        self.folder = Path(folder)
        self.floor_setting = floor_setting  # how the floor is named in the paused reason (config key or option)
        self.prefix = prefix
        self.rotate_size_bytes = int(rotate_size_bytes)
        self.rotate_period_s = float(rotate_period_s)
        self.max_files = int(max_files)
        self.min_free_bytes = int(min_free_bytes)
        self.disk_check_period_s = float(disk_check_period_s)
        self.recorder_kwargs = dict(recorder_kwargs or {})
        self._free_bytes = free_bytes or (lambda p: shutil.disk_usage(p).free)
        self._now = monotonic
        self._lock = threading.Lock()
        self.current: McapRecorder | None = None
        self._opened_at = 0.0
        self._last_check = -1e18
        self.paused_reason = ""
        self.files_opened = 0
        self.files_deleted = 0
        self.messages = 0
        self.skipped = 0  # messages not recorded while paused
        self.write_errors = 0
        self.free_bytes = -1
        self.last_file = ""
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"cannot create the recordings folder {self.folder}: {exc.strerror or exc}") from None

    # --- the sink interface ------------------------------------------------------------------
    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        with self._lock:
            self._check_disk()
            if self.paused_reason:
                self.skipped += 1
                return
            rec = self._recorder()
            if rec is None:
                self.skipped += 1
                return
            try:
                rec.write(topic, payload, log_time_ns)
                self.messages += 1
            except RecordingError as exc:
                self._pause_on_error(exc)

    def flush(self) -> None:
        with self._lock:
            self._check_disk()
            if self.current is not None:
                try:
                    self.current.flush()
                except RecordingError as exc:
                    self._pause_on_error(exc)

    def close(self) -> None:
        with self._lock:
            self._close_current()

    def status(self) -> dict[str, Any]:
        with self._lock:
            return {"state": "paused" if self.paused_reason else "recording", "reason": self.paused_reason,
                    "file": str(self.current.file_path) if self.current else self.last_file, "file_bytes": self.current.size_bytes() if self.current else 0,
                    "files_opened": self.files_opened, "files_deleted": self.files_deleted, "messages": self.messages,
                    "skipped": self.skipped, "write_errors": self.write_errors,
                    "free_mb": round(self.free_bytes / 1e6, 1) if self.free_bytes >= 0 else None}

    # --- internals ---------------------------------------------------------------------------
    def _check_disk(self, force: bool = False) -> None:
        now = self._now()
        if not force and now - self._last_check < self.disk_check_period_s:
            return
        self._last_check = now
        try:
            self.free_bytes = int(self._free_bytes(self.folder))
        except OSError as exc:
            self._pause(f"cannot read the free space of {self.folder}: {exc.strerror or exc}")
            return
        if self.free_bytes < self.min_free_bytes:
            self._pause(f"free disk space {self.free_bytes / 1e6:.0f} MB in {self.folder} is below the floor "
                        f"{self.floor_setting} = {self.min_free_bytes / 1e6:.0f} MB: recording stopped")
        elif self.paused_reason:
            self.paused_reason = ""  # room again: the next message opens a new file

    def _pause(self, reason: str) -> None:
        self._close_current()
        self.paused_reason = reason

    def _pause_on_error(self, exc: RecordingError) -> None:
        self.write_errors += 1
        self.current = None  # the recorder closed itself; its file keeps what was written
        self.paused_reason = str(exc)

    def _recorder(self) -> McapRecorder | None:
        rec = self.current
        if rec is not None and (rec.size_bytes() >= self.rotate_size_bytes or self._now() - self._opened_at >= self.rotate_period_s):
            self._close_current()
            rec = None
        if rec is None:
            name = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            path = self.folder / f"{self.prefix}_{name}.mcap"
            n = 1
            while path.exists() or part_path(path).exists():
                n += 1
                path = self.folder / f"{self.prefix}_{name}_{n}.mcap"
            try:
                rec = McapRecorder(path, **self.recorder_kwargs)
            except RecordingError as exc:
                self._pause_on_error(exc)
                return None
            self.current, self._opened_at = rec, self._now()
            self.files_opened += 1
            self.last_file = str(path)
            self._prune()
        return rec

    def _close_current(self) -> None:
        rec, self.current = self.current, None
        if rec is not None:
            try:
                rec.close()
            except RecordingError as exc:
                self.write_errors += 1
                self.paused_reason = self.paused_reason or str(exc)

    def _prune(self) -> None:
        if self.max_files <= 0:
            return
        # a .mcap.part (cut off by a crash or a full disk) is a recording too: it counts and ages out
        files = sorted([*self.folder.glob(f"{self.prefix}_*.mcap"), *self.folder.glob(f"{self.prefix}_*.mcap{PART_SUFFIX}")],
                       key=lambda p: (p.stat().st_mtime, p.name))
        for old in files[: max(0, len(files) - self.max_files)]:
            if self.current is not None and old in (self.current.path, part_path(self.current.path)):
                continue
            try:
                old.unlink()
                self.files_deleted += 1
            except OSError:
                pass
