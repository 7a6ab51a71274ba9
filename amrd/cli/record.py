"""``amrd record [--connect EP] [--robot ID] [--topics PATTERN ...] (--out FILE.mcap | --folder DIR)``:
record the bus to MCAP (raw msgpack channels for an exact replay, plus ROS 2 views; see
``amrd/record/mcap_file.py``), as ``ros2 bag record`` does. SIGINT or SIGTERM ends it cleanly
(summary and index written). ``--out``: one file, written as ``FILE.mcap.part`` and renamed to
``FILE.mcap`` on that clean stop; a killed recorder or a full disk leaves the ``.part``, readable up
to its last chunk (``amrd replay``, ``mcap``'s reader). ``--folder``: a rolling flight recorder
(``amrd.record.rotating``: a new file past ``--rotate-size-mb`` or ``--rotate-period-s``, the oldest
beyond ``--max-files`` deleted, paused below ``--min-free-mb`` of free disk); the daemon's
``recorder`` service runs it so as its child process. ``--status-period-s``: one JSON line a period
on stdout (the recording's state and counters; the service reads it into its health).
Exit codes: 0 done, 1 cannot connect or cannot write (full disk, with ``--out``), 2 bad arguments
(a topic pattern that matches nothing, a bad config)."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from typing import Any

from .. import allocator
from ..config.allocator import AllocatorConfig
from ..config.recorder import RecorderConfig
from .client_args import add_client_arguments, open_client_bus, stop_on_signals
from .tool_config import add_config_argument, tool_config

_REC = RecorderConfig()  # the option defaults are the recorder section's (what the service passes)
_ALLOC = AllocatorConfig()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    p.add_argument("--topics", nargs="+", default=["**"], metavar="PATTERN",
                   help="relative topics to record, zenoh wildcards allowed ('health/*', 'mcu/**'); default everything")
    p.add_argument("--allow-unknown", action="store_true", help="accept a topic pattern that matches no amrd topic")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", "-o", help="MCAP file to write (FILE.part until the recording is stopped cleanly)")
    where.add_argument("--folder", help="rolling flight recorder: rotating MCAP files in this folder (created if missing)")
    p.add_argument("--file-prefix", default=_REC.file_prefix, help="with --folder: file names <prefix>_<UTC date-time>.mcap")
    p.add_argument("--rotate-size-mb", type=float, default=_REC.rotate_size_mb, help="with --folder: a new file past this size (MB)")
    p.add_argument("--rotate-period-s", type=float, default=_REC.rotate_period_s, help="with --folder: a new file after this long (s)")
    p.add_argument("--max-files", type=int, default=_REC.max_files, help="with --folder: keep at most this many files (0: all)")
    p.add_argument("--min-free-mb", type=float, default=_REC.min_free_mb,
                   help="with --folder: pause while the disk has less free space (MB)")
    # how the paused reason names the floor: the daemon's service says its config key
    p.add_argument("--min-free-name", default="--min-free-mb", help=argparse.SUPPRESS)
    p.add_argument("--disk-check-period-s", type=float, default=_REC.disk_check_period_s, help="with --folder: free-space check period (s)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default=_REC.compression,
                   help=f"chunk compression (default {_REC.compression})")
    p.add_argument("--chunk-size-kib", type=int, default=_REC.chunk_size_kib, help="uncompressed chunk size (KiB)")
    p.add_argument("--chunk-period-s", type=float, default=_REC.chunk_period_s,
                   help="close a chunk at least this often (s): what a killed recorder can lose")
    p.add_argument("--no-ros-views", action="store_true", help="raw bus channels only, no ROS 2 views")
    add_config_argument(p, "the laser mount of /tf_static")
    p.add_argument("--laser-mount", nargs=3, type=float, metavar=("X_M", "Y_M", "THETA_RAD"),
                   help="the laser's mount on base_link for /tf_static (overrides --config)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--status-period-s", type=float, default=0.0,
                   help="print the recording's state as one JSON line on stdout this often (s; 0: never)")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by this much (nice)")
    p.add_argument("--trim-period-s", type=float, default=_ALLOC.trim_period_s,
                   help="give free malloc pages back to the system (malloc_trim) this often (s; 0: never; the daemon's "
                        "allocator.trim_period_s; glibc's arena cap and thresholds come from MALLOC_ARENA_MAX etc.)")
    p.add_argument("--stop-with-parent", action="store_true",
                   help="stop cleanly when the parent process is gone (a daemon's child that must not outlive it)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def _argument_errors(args: argparse.Namespace) -> list[str]:
    errors = []
    if args.chunk_size_kib < 1 or not args.chunk_period_s > 0:
        errors.append("--chunk-size-kib must be >= 1 and --chunk-period-s > 0")
    if args.folder is not None and not (args.rotate_size_mb > 0 and args.rotate_period_s > 0 and args.max_files >= 0
                                        and args.min_free_mb >= 0 and args.disk_check_period_s > 0):
        errors.append("--rotate-size-mb, --rotate-period-s and --disk-check-period-s must be > 0, "
                      "--max-files and --min-free-mb >= 0")
    if args.status_period_s < 0 or args.nice < 0:
        errors.append("--status-period-s and --nice must be >= 0")
    if not 0 <= args.trim_period_s < float("inf"):
        errors.append(f"--trim-period-s must be a finite number >= 0, got {args.trim_period_s}")
    return errors


def run(args: argparse.Namespace) -> int:
    from ..record.topics import TopicPatternError, check_patterns

    try:
        patterns = check_patterns(args.topics, allow_unknown=args.allow_unknown)
    except TopicPatternError as exc:
        print(f"amrd record: {exc}", file=sys.stderr)
        return 2
    for error in _argument_errors(args):
        print(f"amrd record: {error}", file=sys.stderr)
        return 2
    cfg = tool_config(args.config, "amrd record")
    if cfg is None:
        return 2
    if args.nice:
        os.nice(args.nice)
    return asyncio.run(_record(args, patterns, cfg))


def _sink(args: argparse.Namespace, patterns: list[str], cfg: Any) -> Any:
    """The McapRecorder (``--out``) or RotatingRecorder (``--folder``) the options ask for."""
    import amrd

    from ..record.mcap_file import McapRecorder
    from ..record.rotating import RotatingRecorder

    mount = tuple(args.laser_mount) if args.laser_mount else (cfg.robot.laser.x_m, cfg.robot.laser.y_m,
                                                               cfg.robot.laser.theta_rad)
    kwargs = {"compression": args.compression, "chunk_size_bytes": args.chunk_size_kib * 1024,
              "chunk_period_s": args.chunk_period_s, "ros_views": not args.no_ros_views, "laser_mount": mount,
              "metadata": {"robot_id": args.robot, "key_prefix": args.prefix, "endpoint": args.connect,
                           "topics": " ".join(patterns), "amrd_version": amrd.__version__}}
    if args.out is not None:
        return McapRecorder(args.out, **kwargs)
    if not args.no_ros_views:
        from ..record import ros2

        ros2.warm_up()  # seconds of imports and code generation, before the first message
    return RotatingRecorder(args.folder, prefix=args.file_prefix, rotate_size_bytes=int(args.rotate_size_mb * 1e6),
                            rotate_period_s=args.rotate_period_s, max_files=args.max_files,
                            min_free_bytes=int(args.min_free_mb * 1e6), disk_check_period_s=args.disk_check_period_s,
                            recorder_kwargs=kwargs, floor_setting=args.min_free_name)


def _status(sink: Any, stats: Any, trimmer: Any = None) -> dict[str, Any]:
    """The recording's state as the status line carries it (RotatingRecorder.status() keys, the
    same for a single file), plus the subscriptions' counters and this process's memory."""
    from ..record.rotating import RotatingRecorder

    if isinstance(sink, RotatingRecorder):
        out = sink.status()
    else:
        s = sink.stats
        out = {"state": "recording", "reason": "", "file": str(sink.file_path), "file_bytes": sink.size_bytes(),
               "messages": s.messages}
    out.update(received=stats.received, drops=stats.drops + stats.pending_drops(), lost=stats.lost())
    if trimmer is not None and allocator.available():
        out.update(rss_mb=round(allocator.rss_bytes() / 1e6, 3), malloc_arenas=trimmer.arenas, malloc_trims=trimmer.trims)
    return out


async def _report_status(sink: Any, stats: Any, period_s: float, trimmer: Any) -> None:
    while True:
        sys.stdout.write(json.dumps(_status(sink, stats, trimmer)) + "\n")
        sys.stdout.flush()
        await asyncio.sleep(period_s)


async def _trim_forever(trimmer: allocator.Trimmer) -> None:
    """The daemon's periodic trim, in this process (its arenas keep what was freed otherwise)."""
    while True:
        await asyncio.sleep(min(trimmer.period_s, allocator.STATS_PERIOD_S) if trimmer.period_s > 0 else allocator.STATS_PERIOD_S)
        trimmer.maybe_trim()


def _watch_parent(ppid: int, stop: asyncio.Event) -> None:
    # a killed parent re-parents us: then stop as on SIGTERM (the file keeps its summary)
    if os.getppid() != ppid:
        stop.set()
    else:
        asyncio.get_running_loop().call_later(0.5, _watch_parent, ppid, stop)


async def _record(args: argparse.Namespace, patterns: list[str], cfg: Any) -> int:
    from ..record.live import LiveStats, record_bus
    from ..record.mcap_file import RecordingError

    bus = open_client_bus(args, "amrd record")
    if bus is None:
        return 1
    stop = stop_on_signals()
    loop = asyncio.get_running_loop()
    if args.duration_s is not None:
        loop.call_later(args.duration_s, stop.set)
    stats = LiveStats()
    try:
        sink = await asyncio.to_thread(_sink, args, patterns, cfg)
    except RecordingError as exc:
        bus.close()
        print(f"amrd record: {exc}", file=sys.stderr)
        return 1
    where = sink.file_path if args.out is not None else sink.folder
    if args.stop_with_parent:
        _watch_parent(os.getppid(), stop)
    reporter: asyncio.Task[None] | None = None
    trimmer = allocator.Trimmer(args.trim_period_s)
    trimmer.note_arenas()
    trimming = loop.create_task(_trim_forever(trimmer), name="malloc-trim") if allocator.available() else None

    def ready() -> None:
        nonlocal reporter
        if not args.quiet:
            print(f"amrd record: recording {' '.join(patterns)} of {args.prefix}/{args.robot} at {args.connect} "
                  f"-> {where} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        if args.status_period_s > 0:
            reporter = asyncio.ensure_future(_report_status(sink, stats, args.status_period_s, trimmer))

    code = 0
    try:
        await record_bus(bus, patterns, sink, stop, on_ready=ready, stats=stats, flush_period_s=args.chunk_period_s)
        await asyncio.to_thread(sink.close)
    except RecordingError as exc:
        print(f"amrd record: {exc}", file=sys.stderr)
        code = 1
    finally:
        if reporter is not None:
            reporter.cancel()
        if trimming is not None:
            trimming.cancel()
        bus.close()
    if args.status_period_s > 0:
        print(json.dumps({**_status(sink, stats, trimmer), "state": "stopped"}), flush=True)
    if args.out is not None and (not args.quiet or code):
        s = sink.stats
        topics = ", ".join(f"{t} {n}" for t, n in sorted(s.per_topic.items()))
        print(f"amrd record: {s.messages} messages ({s.ros_messages} ROS 2 view messages) -> {sink.file_path}; "
              f"dropped {stats.drops}, lost on the way {stats.lost()}, undecodable {s.decode_errors}, "
              f"view errors {s.conversion_errors}"
              + (f"; {topics}" if topics else "") + (f"; last error: {s.last_error}" if s.last_error else ""),
              file=sys.stderr)
    elif args.folder is not None and not args.quiet:
        st = sink.status()
        print(f"amrd record: {st['messages']} messages into {st['files_opened']} file(s) in {sink.folder}; "
              f"skipped {st['skipped']}, dropped {stats.drops}, lost on the way {stats.lost()}"
              + (f"; {st['reason']}" if st["reason"] else ""),
              file=sys.stderr)
    return code
