"""``amrd replay FILE.mcap [--connect EP] [--rate R] [--start S] [--end S] [--topics P ...] [--loop]``:
publish a recording's bus messages at the recorded pace (``amrd/record/replay.py``), with the
recording's time on ``clock`` for a daemon run with ``amrd run --recorded-clock``. Replay only
the topics the receiving daemon does not produce itself (for a scan matcher: ``--topics scan``).
Exit codes: 0 done, 1 cannot connect or read the file, 2 bad arguments."""

from __future__ import annotations

import argparse
import asyncio
import sys

from .client_args import add_client_arguments, open_client_bus, stop_on_signals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="MCAP recording made by amrd record (or the recorder service)")
    add_client_arguments(p, connect_help="daemon endpoint to publish to")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed (2 = twice as fast)")
    p.add_argument("--start", type=float, default=None, metavar="S", help="begin S seconds into the recording")
    p.add_argument("--end", type=float, default=None, metavar="S", help="end S seconds into the recording")
    p.add_argument("--topics", nargs="+", default=None, metavar="PATTERN", help="only these topics (zenoh wildcards)")
    p.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    p.add_argument("--no-clock", action="store_true", help="do not publish the recording's time on 'clock'")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from ..record.mcap_file import RecordingError, recording_topics
    from ..record.topics import TopicPatternError, check_patterns, matches

    if not args.rate > 0:
        print(f"amrd replay: --rate must be > 0, got {args.rate}", file=sys.stderr)
        return 2
    try:
        present = recording_topics(args.file)
    except RecordingError as exc:
        print(f"amrd replay: {exc}", file=sys.stderr)
        return 1
    if args.topics:
        try:
            check_patterns(args.topics, allow_unknown=True)
        except TopicPatternError as exc:
            print(f"amrd replay: {exc}", file=sys.stderr)
            return 2
        for pat in args.topics:
            if not any(matches(pat, t) for t in present):
                print(f"amrd replay: topic pattern {pat!r} matches no topic of {args.file} "
                      f"(it has: {', '.join(sorted(present))})", file=sys.stderr)
                return 2
    return asyncio.run(_replay(args))


async def _replay(args: argparse.Namespace) -> int:
    from ..record.mcap_file import RecordingError
    from ..record.replay import replay

    # every recorded message is delivered: a congested link makes the replay late, never lossy
    bus = open_client_bus(args, "amrd replay", block=True)
    if bus is None:
        return 1
    stop = stop_on_signals()

    def started(span_s: float) -> None:
        if not args.quiet:
            print(f"amrd replay: {args.file} ({span_s:.1f} s at rate {args.rate}) -> {args.prefix}/{args.robot} "
                  f"at {args.connect}", file=sys.stderr, flush=True)

    try:
        stats = await replay(bus, args.file, rate=args.rate, start_s=args.start, end_s=args.end, topics=args.topics,
                             loop=args.loop, publish_clock=not args.no_clock, stop=stop, on_start=started)
    except (RecordingError, ValueError) as exc:
        print(f"amrd replay: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, RecordingError) else 2
    finally:
        bus.close()
    if not args.quiet:
        topics = ", ".join(f"{t} {n}" for t, n in sorted(stats.per_topic.items()))
        print(f"amrd replay: {stats.published} messages in {stats.duration_s:.1f} s ({stats.loops} pass(es))"
              + (f"; {topics}" if topics else "") + (f"; {stats.problem}" if stats.problem else ""), file=sys.stderr)
    return 0
