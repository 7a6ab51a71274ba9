"""``amrd record [--connect EP] [--robot ID] [--topics PATTERN ...] --out FILE.mcap``: record the
bus to MCAP (raw msgpack channels for an exact replay, plus ROS 2 views; see
``amrd/record/mcap_file.py``), as ``ros2 bag record`` does. SIGINT or SIGTERM ends it cleanly
(summary and index written). The file is written as ``FILE.mcap.part`` and renamed to
``FILE.mcap`` on that clean stop; a killed recorder or a full disk leaves the ``.part``, readable up
to its last chunk (``amrd replay``, ``mcap``'s reader). Exit codes: 0 done, 1 cannot connect or cannot write (full disk),
2 bad arguments (a topic pattern that matches nothing, a bad config)."""

from __future__ import annotations

import argparse
import asyncio
import sys

from .client_args import add_client_arguments, open_client_bus, stop_on_signals


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    p.add_argument("--topics", nargs="+", default=["**"], metavar="PATTERN",
                   help="relative topics to record, zenoh wildcards allowed ('health/*', 'mcu/**'); default everything")
    p.add_argument("--allow-unknown", action="store_true", help="accept a topic pattern that matches no amrd topic")
    p.add_argument("--out", "-o", required=True, help="MCAP file to write (FILE.part until the recording is stopped cleanly)")
    p.add_argument("--compression", choices=("zstd", "lz4", "none"), default="zstd", help="chunk compression (default zstd)")
    p.add_argument("--chunk-size-kib", type=int, default=1024, help="uncompressed chunk size (KiB)")
    p.add_argument("--chunk-period-s", type=float, default=1.0,
                   help="close a chunk at least this often (s): what a killed recorder can lose")
    p.add_argument("--no-ros-views", action="store_true", help="raw bus channels only, no ROS 2 views")
    p.add_argument("--config", help="daemon config for the laser mount of /tf_static (defaults otherwise)")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from ..record.topics import TopicPatternError, check_patterns

    try:
        patterns = check_patterns(args.topics, allow_unknown=args.allow_unknown)
    except TopicPatternError as exc:
        print(f"amrd record: {exc}", file=sys.stderr)
        return 2
    if args.chunk_size_kib < 1 or not args.chunk_period_s > 0:
        print("amrd record: --chunk-size-kib must be >= 1 and --chunk-period-s > 0", file=sys.stderr)
        return 2
    from ..config import AmrdConfig, ConfigError, load_config

    try:
        cfg = load_config(args.config) if args.config else AmrdConfig()
    except ConfigError as exc:
        print(f"amrd record: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_record(args, patterns, cfg))


async def _record(args: argparse.Namespace, patterns: list[str], cfg) -> int:
    import amrd

    from ..record.live import LiveStats, record_bus
    from ..record.mcap_file import McapRecorder, RecordingError

    bus = open_client_bus(args, "amrd record")
    if bus is None:
        return 1
    stop = stop_on_signals()
    loop = asyncio.get_running_loop()
    if args.duration_s is not None:
        loop.call_later(args.duration_s, stop.set)
    mount = cfg.robot.laser
    stats = LiveStats()
    try:
        recorder = McapRecorder(args.out, compression=args.compression, chunk_size_bytes=args.chunk_size_kib * 1024,
                                chunk_period_s=args.chunk_period_s, ros_views=not args.no_ros_views,
                                laser_mount=(mount.x_m, mount.y_m, mount.theta_rad),
                                metadata={"robot_id": args.robot, "key_prefix": args.prefix, "endpoint": args.connect,
                                          "topics": " ".join(patterns), "amrd_version": amrd.__version__})
    except RecordingError as exc:
        bus.close()
        print(f"amrd record: {exc}", file=sys.stderr)
        return 1

    def ready() -> None:
        if not args.quiet:
            print(f"amrd record: recording {' '.join(patterns)} of {args.prefix}/{args.robot} at {args.connect} "
                  f"-> {recorder.file_path} (Ctrl-C to stop)", file=sys.stderr, flush=True)

    code = 0
    try:
        await record_bus(bus, patterns, recorder, stop, on_ready=ready, stats=stats,
                         flush_period_s=args.chunk_period_s)
        recorder.close()
    except RecordingError as exc:
        print(f"amrd record: {exc}", file=sys.stderr)
        code = 1
    finally:
        bus.close()
    s = recorder.stats
    if not args.quiet or code:
        topics = ", ".join(f"{t} {n}" for t, n in sorted(s.per_topic.items()))
        print(f"amrd record: {s.messages} messages ({s.ros_messages} ROS 2 view messages) -> {recorder.file_path}; "
              f"dropped {stats.drops}, undecodable {s.decode_errors}, view errors {s.conversion_errors}"
              + (f"; {topics}" if topics else "") + (f"; last error: {s.last_error}" if s.last_error else ""),
              file=sys.stderr)
    return code
