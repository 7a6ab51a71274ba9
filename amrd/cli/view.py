"""``amrd view [--connect EP] [--robot ID] [--port 8765]``: a live Foxglove view of the robot
(``amrd/record/viewer.py``): open Foxglove, "Open connection", Foxglove WebSocket,
``ws://HOST:PORT``, and load ``docs/foxglove-layout.json``. SIGINT/SIGTERM end it.
Exit codes: 0 done, 1 cannot connect or serve, 2 bad config."""

from __future__ import annotations

import argparse
import asyncio
import sys

from .client_args import add_client_arguments, open_client_bus, stop_on_signals
from .tool_config import add_config_argument, tool_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_client_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server listens on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's)")
    add_config_argument(p, "the footprint and the laser mount")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    cfg = tool_config(args.config, "amrd view")
    if cfg is None:
        return 2
    return asyncio.run(_view(args, cfg))


async def _view(args: argparse.Namespace, cfg) -> int:
    from ..record.viewer import FoxgloveBridge

    bus = open_client_bus(args, "amrd view")
    if bus is None:
        return 1
    fp, laser = cfg.robot.footprint, cfg.robot.laser
    try:
        bridge = FoxgloveBridge(bus, host=args.host, port=args.port, footprint=(fp.front_m, fp.rear_m, fp.half_width_m),
                                laser_mount=(laser.x_m, laser.y_m, laser.theta_rad), name=f"amrd {args.robot}")
    except Exception as exc:  # the SDK raises its own error types (port in use, bad host)
        bus.close()
        print(f"amrd view: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    if not args.quiet:
        print(f"amrd view: serving {args.prefix}/{args.robot} at {args.connect} on ws://{args.host}:{bridge.port} "
              "(Foxglove WebSocket; Ctrl-C to stop)", file=sys.stderr, flush=True)
    try:
        await bridge.run(stop)
    finally:
        bridge.close()
        bus.close()
    if not args.quiet:
        print(f"amrd view: sent {sum(bridge.sent.values())} messages, {bridge.errors} conversion errors"
              + (f" (last: {bridge.last_error})" if bridge.last_error else ""), file=sys.stderr)
    return 0
