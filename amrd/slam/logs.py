"""Scan logs: one ``ScanSource`` per file format, and the time ordering real logs need.

A ``ScanSource`` yields ``LogScan`` records in FILE order, each naming where it came from
(``where``: the line of a CARMEN log, ``@offset`` of a recording frame). A new format (an MCAP
recording, a ROS bag) is one subclass: ``sniff`` recognises the file by its first bytes, and
``SCAN_SOURCES`` lists the classes ``open_scan_source`` tries in order. Every reading error
raises ``LogError`` naming the file and the place.

``TimeOrdered`` turns any source into stamp order: logs recorded through a middleware hold
scans up to about a second out of order and exact duplicates. It reorders within a window
(``slam.log_reorder_window_s``), drops exact duplicates (same stamp and readings), counts both,
and refuses a record stamped earlier than a scan it has already handed on (``LogError`` naming
that record). ``read_log`` = the source for a file, time-ordered.

CARMEN (gzip or plain text, one message per line):
  ``ODOM x y theta tv rv accel ipc_ts host logger_ts``
  ``FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta ipc_ts host logger_ts`` -- no angles in
      the line: the first beam is at -90 deg, the step 1 deg for 180/181 beams, 0.5 deg for
      360/361 (CARMEN's convention); ranges at the sensor maximum mean "no return".
  ``ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r_1 .. r_n
      m rem_1 .. rem_m laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv fsd ssd
      turn_axis ipc_ts host logger_ts``
  ``#`` comments, ``PARAM`` and other message types are skipped. The odometry of a scan is the
  robot pose carried in its own line; the laser mount is the difference between the laser and
  robot poses of that line. ``ipc_ts`` is the stamp (the clock of the benchmark relations).

amrd recording (``.amrdlog``): the bytes ``AMRDLOG1`` then frames, each a 4-byte little-endian
length followed by one encoded bus message (``amrd.messages``): ``LaserScan`` frames (laser
frame), optionally ``Pose`` frames with ``frame_id`` 'odom' (the odometry, applied to the scans
that follow). ``write_recording`` writes this format; ``amrd lidar capture`` can produce it.
"""

from __future__ import annotations

import abc
import dataclasses
import gzip
import heapq
import itertools
import math
import os
import struct
from collections.abc import Iterable, Iterator
from typing import ClassVar

import numpy as np

from ..fsutil import atomic_writer
from ..geometry import between

RECORDING_MAGIC = b"AMRDLOG1"
_MAX_FRAME = 64 * 1024 * 1024
_NO_RETURN_FRACTION = 0.999  # a reading >= 99.9 % of the max range is "no return"


class LogError(ValueError):
    def __init__(self, path: str, where: str, problem: str) -> None:
        self.path = path
        self.where = where
        self.problem = problem
        super().__init__(f"{path}:{where}: {problem}")


@dataclasses.dataclass
class LogScan:
    stamp: float
    ranges: np.ndarray  # float64, m; inf = no return
    angles: np.ndarray  # float64, rad CCW in the laser frame
    odom: tuple[float, float, float] | None = None  # robot pose from the log's odometry
    laser_pose: tuple[float, float, float] | None = None  # base_link -> laser, when the log says
    time_offsets: np.ndarray | None = None
    where: str = ""  # the record's place in its file (line number, or @byte offset)


def _open_text(path: str):
    with open(path, "rb") as fh:
        head = fh.read(2)
    if head == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, encoding="utf-8", errors="replace")


def carmen_beam_angles(n: int) -> np.ndarray:
    """CARMEN's implicit FLASER beam angles: first at -90 deg, 1 deg steps for 180/181 beams,
    0.5 deg for 360/361, otherwise spread over 180 deg."""
    if n in (180, 181):
        step = math.radians(1.0)
    elif n in (360, 361):
        step = math.radians(0.5)
    else:
        step = math.pi / max(n - 1, 1)
    return -0.5 * math.pi + step * np.arange(n, dtype=np.float64)


def _floats(path, lineno, tokens, what):
    try:
        return [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise LogError(path, str(lineno), f"{what}: {bad!r} is not a number") from None


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def read_number_rows(path: str | os.PathLike[str], n_fields: int, *, exact: bool, count_error: str) -> np.ndarray:
    """The first ``n_fields`` numbers of every line of a whitespace-separated text file, as an
    (N, n_fields) float64 array (``#`` comments and blank lines skipped): trajectories and the
    benchmark relations. A line with fewer fields (or, ``exact``, another count) raises
    ValueError ``path:line: `` + ``count_error`` formatted with ``n`` (the count found)."""
    p = os.fspath(path)
    rows = []
    with open(p, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            if len(tok) < n_fields or (exact and len(tok) != n_fields):
                raise ValueError(f"{p}:{lineno}: " + count_error.format(n=len(tok)))
            try:
                rows.append([float(t) for t in tok[:n_fields]])
            except ValueError:
                raise ValueError(f"{p}:{lineno}: not numbers: {line.strip()!r}") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, n_fields)


def _finite(path, lineno, vals, what):
    for v in vals:
        if not math.isfinite(v):
            raise LogError(path, str(lineno), f"{what}: non-finite value {v}")
    return vals


def _no_return(ranges: np.ndarray, max_range: float | None) -> np.ndarray:
    r = ranges.copy()
    r[~np.isfinite(r) | (r <= 0.0)] = np.inf
    if max_range is None:
        max_range = float(np.max(r[np.isfinite(r)])) if np.isfinite(r).any() else 0.0
        # FLASER has no max range field; readings at the sensor limit cluster at the maximum
        # of the log (50 m / 81.9 m); only treat it as "no return" when it is a plausible limit
        if max_range < 20.0:
            return r
    r[r >= _NO_RETURN_FRACTION * max_range] = np.inf
    return r


class ScanSource(abc.ABC):
    """A log of laser scans, yielded in file order (``TimeOrdered`` sorts them)."""

    #: short name for messages and ``--format`` style options
    kind: ClassVar[str] = ""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)

    @classmethod
    @abc.abstractmethod
    def sniff(cls, path: str, head: bytes) -> bool:
        """Whether the file (its name, its first 16 bytes) is of this format."""

    @abc.abstractmethod
    def __iter__(self) -> Iterator[LogScan]:
        """The scans in file order, each with ``where`` set; ``LogError`` on bad content."""


class CarmenLog(ScanSource):
    """A CARMEN log. ``max_range_m``: readings at or beyond it are "no return" (FLASER lines do
    not carry the sensor's range; by default the largest reading seen in the line, when >= 20 m,
    is taken as the sensor maximum)."""

    kind = "carmen"

    def __init__(self, path: str | os.PathLike[str], max_range_m: float | None = None) -> None:
        super().__init__(path)
        self.max_range_m = max_range_m

    @classmethod
    def sniff(cls, path: str, head: bytes) -> bool:
        return True  # plain or gzip text: the fallback, tried last

    def __iter__(self) -> Iterator[LogScan]:
        p = self.path
        try:
            fh = _open_text(p)
        except FileNotFoundError:
            raise LogError(p, "0", "log file does not exist") from None
        except OSError as exc:
            raise LogError(p, "0", f"cannot read: {exc.strerror}") from None
        with fh:
            try:
                for lineno, line in enumerate(fh, 1):
                    tok = line.split()
                    if not tok or tok[0].startswith("#"):
                        continue
                    kind = tok[0]
                    if kind == "FLASER":
                        scan = _parse_flaser(p, lineno, tok, self.max_range_m)
                    elif kind == "ROBOTLASER1":
                        scan = _parse_robotlaser1(p, lineno, tok)
                    else:
                        continue  # ODOM, PARAM, other sensors: the scan lines carry their own odometry
                    scan.where = str(lineno)
                    yield scan
            except (EOFError, gzip.BadGzipFile, OSError) as exc:
                raise LogError(p, "?", f"corrupt or truncated file: {exc}") from None


def _parse_flaser(p, lineno, tok, max_range_m) -> LogScan:
    try:
        n = int(tok[1])
    except (IndexError, ValueError):
        raise LogError(p, str(lineno), f"FLASER: beam count {tok[1] if len(tok) > 1 else ''!r} is not an integer") from None
    if n < 1 or n > 100000:
        raise LogError(p, str(lineno), f"FLASER: beam count {n} out of range")
    need = 2 + n + 6 + 3
    if len(tok) < need:
        raise LogError(p, str(lineno), f"FLASER: {len(tok)} fields, expected {need} for {n} beams")
    ranges = np.array(_floats(p, lineno, tok[2:2 + n], "FLASER range"))
    poses = _finite(p, lineno, _floats(p, lineno, tok[2 + n:2 + n + 6], "FLASER pose"), "FLASER pose")
    stamp = _finite(p, lineno, _floats(p, lineno, [tok[2 + n + 6]], "FLASER timestamp"), "FLASER timestamp")[0]
    laser = (poses[0], poses[1], poses[2])
    robot = (poses[3], poses[4], poses[5])
    return LogScan(stamp, _no_return(ranges, max_range_m), carmen_beam_angles(n), odom=robot,
                   laser_pose=between(robot, laser))


def _parse_robotlaser1(p, lineno, tok) -> LogScan:
    try:
        n = int(tok[8])
    except (IndexError, ValueError):
        raise LogError(p, str(lineno), "ROBOTLASER1: beam count is missing or not an integer") from None
    if n < 1 or n > 100000 or len(tok) < 9 + n + 1:
        raise LogError(p, str(lineno), f"ROBOTLASER1: truncated line for {n} beams")
    try:
        m = int(tok[9 + n])
    except ValueError:
        raise LogError(p, str(lineno), "ROBOTLASER1: remission count is not an integer") from None
    base = 9 + n + 1 + m
    if m < 0 or len(tok) < base + 12:
        raise LogError(p, str(lineno), f"ROBOTLASER1: {len(tok)} fields, expected {base + 12}")
    start, fov, res, max_range = _finite(p, lineno, _floats(p, lineno, tok[2:6], "ROBOTLASER1 header"), "ROBOTLASER1 header")
    ranges = np.array(_floats(p, lineno, tok[9:9 + n], "ROBOTLASER1 range"))
    poses = _finite(p, lineno, _floats(p, lineno, tok[base:base + 6], "ROBOTLASER1 pose"), "ROBOTLASER1 pose")
    stamp = _finite(p, lineno, _floats(p, lineno, [tok[base + 11]], "ROBOTLASER1 timestamp"), "ROBOTLASER1 timestamp")[0]
    angles = start + res * np.arange(n, dtype=np.float64)
    laser = (poses[0], poses[1], poses[2])
    robot = (poses[3], poses[4], poses[5])
    return LogScan(stamp, _no_return(ranges, max_range if max_range > 0 else None), angles, odom=robot,
                   laser_pose=between(robot, laser))


# --------------------------------------------------------------------------- amrd recordings
def write_recording(path: str | os.PathLike[str], messages: Iterable) -> int:
    """Write LaserScan (and odom Pose) messages as an amrd recording; returns the frame count."""
    n = 0
    with atomic_writer(path) as fh:
        fh.write(RECORDING_MAGIC)
        for msg in messages:
            payload = msg.encode()
            fh.write(struct.pack("<I", len(payload)))
            fh.write(payload)
            n += 1
    return n


class AmrdRecording(ScanSource):
    """An amrd recording (``write_recording``)."""

    kind = "amrdlog"

    @classmethod
    def sniff(cls, path: str, head: bytes) -> bool:
        return head.startswith(RECORDING_MAGIC)

    def __iter__(self) -> Iterator[LogScan]:
        from ..messages.base import DecodeError, decode_any
        from ..messages.types import LaserScan, Pose

        p = self.path
        try:
            fh = open(p, "rb")
        except FileNotFoundError:
            raise LogError(p, "0", "recording does not exist") from None
        except OSError as exc:
            raise LogError(p, "0", f"cannot read: {exc.strerror}") from None
        odom = None
        with fh:
            if fh.read(len(RECORDING_MAGIC)) != RECORDING_MAGIC:
                raise LogError(p, "0", "not an amrd recording (missing AMRDLOG1 header)")
            frame = 0
            while True:
                off = fh.tell()
                head = fh.read(4)
                if not head:
                    return
                if len(head) < 4:
                    raise LogError(p, f"@{off}", "truncated frame header")
                (size,) = struct.unpack("<I", head)
                if size == 0 or size > _MAX_FRAME:
                    raise LogError(p, f"@{off}", f"frame {frame}: implausible length {size}")
                payload = fh.read(size)
                if len(payload) < size:
                    raise LogError(p, f"@{off}", f"frame {frame}: truncated ({len(payload)} of {size} bytes)")
                try:
                    msg = decode_any(payload)
                except DecodeError as exc:
                    raise LogError(p, f"@{off}", f"frame {frame}: {exc}") from None
                frame += 1
                if isinstance(msg, Pose):
                    if msg.frame_id == "odom":
                        odom = (msg.x, msg.y, msg.theta)
                    continue
                if not isinstance(msg, LaserScan):
                    continue
                yield LogScan(float(msg.stamp), msg.range.astype(np.float64), msg.angle.astype(np.float64), odom=odom,
                              time_offsets=msg.time_offset.astype(np.float64), where=f"@{off}")


# --------------------------------------------------------------------------- time order
class TimeOrdered:
    """The scans of ``source`` in stamp order. A record may arrive up to ``window_s`` (stamp
    time) after scans stamped later than it; it is put back in its place (``reordered`` counts
    such records). A record with the stamp and the readings of one already seen is dropped
    (``duplicates``). A record stamped earlier than a scan already handed on (more than
    ``window_s`` out of order) raises ``LogError`` naming both. Records with equal stamps keep
    their file order. Memory: the scans of one window."""

    def __init__(self, source: Iterable[LogScan], window_s: float, path: str = "") -> None:
        if not (window_s >= 0.0 and math.isfinite(window_s)):
            raise ValueError(f"reorder window must be a finite number >= 0 s, got {window_s!r}")
        self.source = source
        self.window_s = float(window_s)
        self.path = path or getattr(source, "path", "")
        self.reordered = 0
        self.duplicates = 0
        self.scans = 0  # handed on

    def __iter__(self) -> Iterator[LogScan]:
        pending: list[tuple[float, int, LogScan]] = []  # heap by (stamp, file order)
        seen: dict[tuple[float, bytes], float] = {}  # (stamp, digest of the record) of the last window
        seq = itertools.count()
        newest = -math.inf  # largest stamp read so far, and where it was
        newest_where = ""
        last_out: LogScan | None = None
        w = self.window_s
        for scan in self.source:
            key = (scan.stamp, _digest(scan))
            if key in seen:
                self.duplicates += 1
                continue
            if last_out is not None and scan.stamp < last_out.stamp:
                raise LogError(self.path, scan.where or "?",
                               f"timestamp {scan.stamp:g} is {newest - scan.stamp:.3f} s earlier than the scan at "
                               f"{newest_where or '?'} (stamp {newest:g}): more out of order than the reorder window "
                               f"of {w:g} s (slam.log_reorder_window_s)")
            seen[key] = scan.stamp
            if scan.stamp < newest:
                self.reordered += 1
            else:
                newest, newest_where = scan.stamp, scan.where
            heapq.heappush(pending, (scan.stamp, next(seq), scan))
            while pending and pending[0][0] < newest - w:
                last_out = heapq.heappop(pending)[2]
                self.scans += 1
                yield last_out
            if len(seen) > 4 * len(pending) + 64:
                horizon = newest - w
                seen = {k: t for k, t in seen.items() if t >= horizon}
        while pending:
            self.scans += 1
            yield heapq.heappop(pending)[2]


def _digest(scan: LogScan) -> bytes:
    """What makes two records the same scan: readings, beam angles and odometry."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(scan.ranges).tobytes())
    h.update(np.ascontiguousarray(scan.angles).tobytes())
    h.update(repr(scan.odom).encode())
    return h.digest()


#: the formats ``open_scan_source`` recognises, tried in order (the CARMEN text fallback last)
class McapRecording(ScanSource):
    """An MCAP recording of the bus (``amrd record``, the recorder service): its ``scan`` channel,
    and ``odom`` poses (frame 'odom') applied to the scans that follow, as in an amrd recording.
    A recording cut short (a killed recorder) is read to its last complete chunk."""

    kind = "mcap"

    @classmethod
    def sniff(cls, path: str, head: bytes) -> bool:
        return head.startswith(b"\x89MCAP0\r\n")

    def __iter__(self) -> Iterator[LogScan]:
        from ..messages.types import LaserScan, Pose
        from ..record.mcap_file import RecordingError, decoded_bus_messages

        odom = None
        try:
            for where, msg in decoded_bus_messages(self.path, ["scan", "odom"]):
                if isinstance(msg, Pose) and msg.frame_id == "odom":
                    odom = (msg.x, msg.y, msg.theta)
                elif isinstance(msg, LaserScan):
                    yield LogScan(float(msg.stamp), msg.range.astype(np.float64), msg.angle.astype(np.float64), odom=odom,
                                  time_offsets=msg.time_offset.astype(np.float64), where=where)
        except RecordingError as exc:
            raise LogError(self.path, "0", str(exc)) from None


SCAN_SOURCES: list[type[ScanSource]] = [AmrdRecording, McapRecording, CarmenLog]


def open_scan_source(path: str | os.PathLike[str], max_range_m: float | None = None) -> ScanSource:
    """The ``ScanSource`` for a file, recognised by its content."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except FileNotFoundError:
        raise LogError(p, "0", "log file does not exist") from None
    except OSError as exc:
        raise LogError(p, "0", f"cannot read: {exc.strerror}") from None
    for cls in SCAN_SOURCES:
        if cls.sniff(p, head):
            return CarmenLog(p, max_range_m) if cls is CarmenLog else cls(p)
    raise LogError(p, "0", "not a scan log of a known format")


def read_log(path: str | os.PathLike[str], max_range_m: float | None = None,
             reorder_window_s: float | None = None) -> TimeOrdered:
    """The scans of a log file (any ``SCAN_SOURCES`` format) in stamp order; the window
    defaults to ``slam.log_reorder_window_s``'s default."""
    if reorder_window_s is None:
        from ..config.slam import SlamConfig

        reorder_window_s = SlamConfig.model_fields["log_reorder_window_s"].default
    src = open_scan_source(path, max_range_m)
    return TimeOrdered(src, reorder_window_s, src.path)
