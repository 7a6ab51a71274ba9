"""Scan log readers: CARMEN logs (the public 2D SLAM benchmark format) and amrd recordings.

Both yield ``LogScan`` records in time order. Every reading error raises ``LogError`` naming the
file and the line (CARMEN) or the frame offset (recordings).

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

import dataclasses
import gzip
import math
import os
import struct
from typing import Iterable, Iterator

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


def _open_text(path: str):
    with open(path, "rb") as fh:
        head = fh.read(2)
    if head == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")
    return open(path, "rt", encoding="utf-8", errors="replace")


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


def read_carmen(path: str | os.PathLike[str], max_range_m: float | None = None) -> Iterator[LogScan]:
    """Yield the scans of a CARMEN log. ``max_range_m``: readings at or beyond it are "no
    return" (FLASER lines do not carry the sensor's range; by default the largest reading seen
    in the line, when >= 20 m, is taken as the sensor maximum)."""
    p = os.fspath(path)
    try:
        fh = _open_text(p)
    except FileNotFoundError:
        raise LogError(p, "0", "log file does not exist") from None
    except OSError as exc:
        raise LogError(p, "0", f"cannot read: {exc.strerror}") from None
    last_stamp = -math.inf
    with fh:
        try:
            for lineno, line in enumerate(fh, 1):
                tok = line.split()
                if not tok or tok[0].startswith("#"):
                    continue
                kind = tok[0]
                if kind == "FLASER":
                    scan = _parse_flaser(p, lineno, tok, max_range_m)
                elif kind == "ROBOTLASER1":
                    scan = _parse_robotlaser1(p, lineno, tok)
                else:
                    continue  # ODOM, PARAM, other sensors: the scan lines carry their own odometry
                if scan.stamp < last_stamp:
                    raise LogError(p, str(lineno), f"timestamp {scan.stamp} goes back in time (previous {last_stamp})")
                last_stamp = scan.stamp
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


def read_recording(path: str | os.PathLike[str]) -> Iterator[LogScan]:
    from ..messages.base import DecodeError, decode_any
    from ..messages.types import LaserScan, Pose

    p = os.fspath(path)
    try:
        fh = open(p, "rb")
    except FileNotFoundError:
        raise LogError(p, "0", "recording does not exist") from None
    except OSError as exc:
        raise LogError(p, "0", f"cannot read: {exc.strerror}") from None
    odom = None
    last = -math.inf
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
            if msg.stamp < last:
                raise LogError(p, f"@{off}", f"frame {frame - 1}: stamp {msg.stamp} goes back in time")
            last = msg.stamp
            yield LogScan(float(msg.stamp), msg.range.astype(np.float64), msg.angle.astype(np.float64), odom=odom,
                          time_offsets=msg.time_offset.astype(np.float64))


def read_log(path: str | os.PathLike[str], max_range_m: float | None = None) -> Iterator[LogScan]:
    """Dispatch on content: an amrd recording by its header, otherwise a CARMEN log."""
    p = os.fspath(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(len(RECORDING_MAGIC))
    except FileNotFoundError:
        raise LogError(p, "0", "log file does not exist") from None
    if head == RECORDING_MAGIC:
        return read_recording(p)
    return read_carmen(p, max_range_m)
