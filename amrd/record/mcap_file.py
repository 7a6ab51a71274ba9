"""Bus recordings in MCAP: the writer (bus payloads in, one MCAP file out) and the reader.

One file carries two kinds of channel:

* a **raw channel** per bus topic (its relative topic, e.g. ``scan``, ``health/amcl``):
  ``message_encoding`` ``msgpack``, no schema (msgpack is self-describing, and amrd's payloads
  name their own schema in ``_s``), channel metadata ``amrd.key`` (the full key expression).
  Each message is the payload exactly as it crossed the bus, ``log_time`` when the recorder
  received it and ``publish_time`` the message's own ``stamp`` (the publisher's clock) when it has
  one. Replay reads these.
* the **ROS 2 views** (``/scan``, ``/map``, ``/tf``, ...; see ``ros2.py``): schema encoding
  ``ros2msg``, message encoding ``cdr``, for tools without amrd.

Chunks are compressed (zstd or lz4) and indexed; the summary (statistics, chunk and message
indexes) is written on ``close()``. Chunks are also closed every ``chunk_period_s``, so a
recorder killed at any moment leaves a file whose complete chunks ``read_bus_messages`` still
reads (the index and summary are then missing, and it reads the file sequentially).

The file is written as ``NAME.mcap.part`` and renamed to ``NAME.mcap`` when ``close()`` has
written the summary (``amrd.fsutil.PartFile``): a ``.mcap`` is always complete, a ``.mcap.part``
is one that was cut off (killed, full disk) and still reads up to its last chunk.
"""

from __future__ import annotations

import errno
import json
import math
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from ..fsutil import PartFile, part_path
from ..messages import DecodeError, decode_any
from . import ros2

if TYPE_CHECKING:
    from ..config.recorder import RecorderConfig

RAW_ENCODING = "msgpack"
METADATA_NAME = "amrd"
COMPRESSIONS = ("zstd", "lz4", "none")


class RecordingError(RuntimeError):
    """A recording cannot be written or read (the text says which file and why)."""


@dataclass
class RecorderStats:
    messages: int = 0  # bus messages written (raw channels)
    ros_messages: int = 0  # ROS 2 view messages written
    decode_errors: int = 0  # payloads recorded raw but with no view (not a valid amrd message)
    conversion_errors: int = 0
    bytes_in: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    last_error: str = ""


def _compression(name: str) -> Any:
    from mcap.writer import CompressionType

    try:
        return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]
    except KeyError:
        raise RecordingError(f"unknown compression {name!r}; one of {', '.join(COMPRESSIONS)}") from None


def mcap_options(recorder_cfg: RecorderConfig) -> dict[str, Any]:
    """``McapRecorder``'s writer keywords from a ``recorder`` section: compression, chunk size and
    period, ROS 2 views."""
    return {"compression": recorder_cfg.compression, "chunk_size_bytes": recorder_cfg.chunk_size_kib * 1024,
            "chunk_period_s": recorder_cfg.chunk_period_s, "ros_views": recorder_cfg.ros_views}


class McapRecorder:
    """Writes bus payloads (and their ROS 2 views) to one MCAP file.

    ``write(topic, payload, log_time_ns)`` is synchronous and costs the views' conversion; the
    caller decides on which thread. An ``OSError`` while writing (a full disk) propagates once as
    ``RecordingError`` naming the file; the recorder is then closed and refuses further writes.
    """

    def __init__(self, path: str | os.PathLike[str], *, compression: str, chunk_size_bytes: int, chunk_period_s: float,
                 ros_views: bool, laser_mount: tuple[float, float, float] | None = None,
                 metadata: dict[str, str] | None = None) -> None:
        """The writer's settings are the ``recorder`` section's (``mcap_options(section)`` gives
        them as keywords; ``amrd record`` passes its options, whose defaults are the section's)."""
        from mcap.writer import Writer

        self.path = Path(path)
        self.ros_views = ros_views
        self.laser_mount = laser_mount
        self.chunk_period_s = float(chunk_period_s)
        self.stats = RecorderStats()
        self._raw_channels: dict[str, int] = {}
        self._ros_channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._static_tf_written = False
        self._closed = False
        self._last_flush = time.monotonic()
        if ros_views:
            ros2.warm_up()
        try:
            # streamed to NAME.part, renamed to NAME by a clean close(): a NAME.mcap is always whole
            self._part = PartFile(self.path)
        except OSError as exc:
            raise RecordingError(f"cannot create {part_path(self.path)}: {exc.strerror or exc}") from None
        self._file: BinaryIO = self._part.file
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=_compression(compression))
            self._writer.start(profile="ros2", library="amrd")
            if metadata:
                self._writer.add_metadata(METADATA_NAME, {str(k): str(v) for k, v in metadata.items()})
        except OSError as exc:
            self._fail(exc)
        except RecordingError:
            self._part.abandon()
            raise

    # --- writing -----------------------------------------------------------------------------
    def write(self, topic: str, payload: bytes, log_time_ns: int | None = None) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: the recording is closed")
        log_time_ns = time.time_ns() if log_time_ns is None else int(log_time_ns)
        msg = None
        try:
            msg = decode_any(payload)
        except DecodeError as exc:
            self.stats.decode_errors += 1
            self.stats.last_error = f"{topic}: {exc}"
        publish_ns = log_time_ns
        stamp = getattr(msg, "stamp", None)
        if isinstance(stamp, float) and math.isfinite(stamp) and stamp >= 0:
            publish_ns = int(round(stamp * 1e9))
        try:
            ch = self._raw_channels.get(topic)
            if ch is None:
                ch = self._writer.register_channel(topic=topic, message_encoding=RAW_ENCODING, schema_id=0,
                                                   metadata={"amrd.key": topic})
                self._raw_channels[topic] = ch
            self._writer.add_message(ch, log_time=log_time_ns, data=payload, publish_time=publish_ns)
            self.stats.messages += 1
            self.stats.bytes_in += len(payload)
            self.stats.per_topic[topic] = self.stats.per_topic.get(topic, 0) + 1
            if self.ros_views and msg is not None:
                self._write_views(topic, msg, log_time_ns, publish_ns)
            now = time.monotonic()
            if now - self._last_flush >= self.chunk_period_s:
                self.flush()
        except OSError as exc:
            self._fail(exc)

    def _write_views(self, topic: str, msg: Any, log_time_ns: int, publish_ns: int) -> None:
        try:
            views = ros2.ros_views(topic, msg)
            if views and self.laser_mount is not None and not self._static_tf_written:
                views.append(ros2.laser_mount_tf(getattr(msg, "stamp", 0.0), *self.laser_mount))
                self._static_tf_written = True
            encoded = [(v, ros2.cdr_of(v)) for v in views]
        except Exception as exc:  # a conversion bug must not stop the raw recording
            self.stats.conversion_errors += 1
            self.stats.last_error = f"{topic}: ROS 2 view failed: {type(exc).__name__}: {exc}"
            return
        for name, doc in json_views(topic, msg):
            ch = self._ros_channels.get(name)
            if ch is None:
                ch = self._writer.register_channel(topic=name, message_encoding="json", schema_id=0)
                self._ros_channels[name] = ch
            self._writer.add_message(ch, log_time=log_time_ns, data=doc, publish_time=publish_ns)
            self.stats.ros_messages += 1
        for view, data in encoded:
            ch = self._ros_channels.get(view.topic)
            if ch is None:
                sid = self._schemas.get(view.typename)
                if sid is None:
                    sid = self._writer.register_schema(view.typename, "ros2msg", ros2.msgdef(view.typename).encode())
                    self._schemas[view.typename] = sid
                ch = self._writer.register_channel(topic=view.topic, message_encoding="cdr", schema_id=sid)
                self._ros_channels[view.topic] = ch
            self._writer.add_message(ch, log_time=log_time_ns, data=data, publish_time=publish_ns)
            self.stats.ros_messages += 1

    def flush(self) -> None:
        """End the chunk in progress and push it to the file (readable if the process dies now)."""
        if self._closed:
            return
        try:
            self._writer.flush()
        except OSError as exc:
            self._fail(exc)
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary (statistics, indexes) and the footer; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._part.close()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self._closed = True
        self._part.abandon()
        what = {errno.ENOSPC: "the disk is full", errno.EFBIG: "the file size limit is reached (the disk is full)"}.get(
            exc.errno or 0, exc.strerror or str(exc))
        raise RecordingError(f"cannot write {self._part.part_path}: {what}; it keeps what was written before "
                             "(readable up to its last complete chunk)") from None

    @property
    def file_path(self) -> Path:
        """The file on disk now: ``NAME.part`` while recording or after a failure, ``NAME`` once closed."""
        return self.path if self._part.committed else self._part.part_path

    @property
    def closed(self) -> bool:
        return self._closed

    def size_bytes(self) -> int:
        try:
            return self._file.tell()
        except (OSError, ValueError):
            return 0

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def json_views(topic: str, msg: Any) -> list[tuple[str, bytes]]:
    """The numbers Foxglove plots (wheel duty cycles, MCU feedback, navigation state) as JSON
    channels named as in ``amrd view`` (``/cmd/wheels``, ``/mcu/feedback``, ``/nav/status``), so one
    layout serves the live view and the recordings."""
    from ..messages import types as t

    if topic == "mcu/feedback" and isinstance(msg, t.McuFeedback):
        return [("/mcu/feedback", json.dumps(mcu_feedback_view(msg)).encode())]
    if topic in ("cmd/wheels", "nav/status") and isinstance(msg, t.Message):
        d = msg.to_dict()
        d.pop("schema", None)
        return [("/" + topic, json.dumps(d).encode())]
    return []


def mcu_feedback_view(msg: Any) -> dict[str, Any]:
    """An ``McuFeedback`` as the JSON Foxglove plots: ``{"stamp": s, <frame>: {<field>: value}}``
    (message path ``/mcu/feedback.omega_wheels.omega_right``)."""
    return {"stamp": msg.stamp, **msg.frames}


# --- reading ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BusRecord:
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclass
class ReadReport:
    """What ``read_bus_messages`` found: complete or cut short (the recorder was killed)."""

    complete: bool = True
    problem: str = ""


def read_bus_messages(path: str | os.PathLike[str], topics: list[str] | None = None, start_ns: int | None = None,
                      end_ns: int | None = None, report: ReadReport | None = None) -> Iterator[BusRecord]:
    """The raw bus messages of a recording in log-time order, optionally only ``topics`` (exact
    relative topics) within [start_ns, end_ns). A file without its summary (a killed recorder) is
    read sequentially up to its last complete chunk; ``report`` then says where it stopped."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, SeekingReader

    report = report if report is not None else ReadReport()
    path = Path(path)
    try:
        f = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise RecordingError(f"cannot open {path}: {exc.strerror or exc}") from None
    with f:
        try:
            reader: Any = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None:
                raise McapError("no summary")
        except Exception:  # noqa: BLE001 - anything short of a full summary: read sequentially
            f.seek(0)
            reader = NonSeekingReader(f)
            report.complete = False
        want = set(topics) if topics else None

        def accept(channel: Any) -> bool:
            return channel.message_encoding == RAW_ENCODING and (want is None or channel.topic in want)

        try:
            # a file without summary is read in file order (the recorder writes in arrival order):
            # sorting would read to the end first, and a cut-off file would yield nothing
            for _schema, channel, message in reader.iter_messages(starting_at=start_ns, ending_before=end_ns,
                                                                  log_time_order=report.complete):
                if accept(channel):
                    yield BusRecord(channel.topic, bytes(message.data), message.log_time, message.publish_time)
        except (McapError, EOFError, ValueError, struct.error) as exc:
            if report.complete:
                raise RecordingError(f"{path}: damaged recording: {type(exc).__name__}: {exc}") from None
            report.problem = f"the file ends inside a record ({type(exc).__name__}: {exc}): read up to the last complete chunk"


def decoded_bus_messages(path: str | os.PathLike[str], topics: list[str] | None = None) -> Iterator[tuple[str, Any]]:
    """``(where, message)`` for the raw messages of ``topics`` that decode (``where``: the topic
    and the message's position in it, for error texts); undecodable payloads are skipped."""
    counts: dict[str, int] = {}
    for rec in read_bus_messages(path, topics):
        i = counts[rec.topic] = counts.get(rec.topic, 0) + 1
        try:
            msg = decode_any(rec.payload)
        except DecodeError:
            continue
        yield f"{rec.topic}#{i}", msg


def recording_topics(path: str | os.PathLike[str]) -> dict[str, int]:
    """Message count per raw channel, from the summary (a complete file) or by reading it."""
    from mcap.reader import SeekingReader

    try:
        with open(path, "rb") as f:
            summary = SeekingReader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            per_channel = summary.statistics.channel_message_counts
            return {c.topic: per_channel.get(cid, 0) for cid, c in summary.channels.items()
                    if c.message_encoding == RAW_ENCODING}
    except OSError as exc:
        raise RecordingError(f"cannot open {path}: {exc.strerror or exc}") from None
    except Exception:  # noqa: BLE001 - no usable summary (a killed recorder): count by reading
        pass
    counts: dict[str, int] = {}
    for rec in read_bus_messages(path):
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    return counts


__all__ = ["BusRecord", "McapRecorder", "ReadReport", "RecorderStats", "RecordingError", "read_bus_messages",
           "recording_topics", "COMPRESSIONS", "RAW_ENCODING"]

