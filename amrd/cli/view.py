"""``amrd view [--connect EP] [--robot ID] [--port 8765]``: a live Foxglove view of the robot
(``amrd/record/viewer.py``): open Foxglove, "Open connection", Foxglove WebSocket,
``ws://HOST:PORT``, and load ``docs/foxglove-layout.json``. SIGINT/SIGTERM end it.
Exit codes: 0 done, 1 cannot connect or serve, 2 bad config."""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys

from ..bus import DEFAULT_ENDPOINT


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", "-e", default=os.environ.get("AMRD_CONNECT", DEFAULT_ENDPOINT), metavar="ENDPOINT",
                   help=f"daemon endpoint (default $AMRD_CONNECT or {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", "-r", default=os.environ.get("AMRD_ROBOT", "amr1"), metavar="ID", help="robot id (default amr1)")
    p.add_argument("--prefix", default="amr", help="key prefix (bus.key_prefix of the daemon)")
    p.add_argument("--cert", default=os.environ.get("AMRD_CERT"), metavar="FILE",
                   help="this client's certificate for a tls/ endpoint (amrd certs issue; default $AMRD_CERT)")
    p.add_argument("--key", default=os.environ.get("AMRD_KEY"), metavar="FILE", help="its private key (default $AMRD_KEY)")
    p.add_argument("--ca", default=os.environ.get("AMRD_CA"), metavar="FILE",
                   help="the CA that signed the robot's certificate (default $AMRD_CA)")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server listens on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765, Foxglove's)")
    p.add_argument("--config", help="daemon config for the footprint and the laser mount (defaults otherwise)")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from ..config import AmrdConfig, ConfigError, load_config

    try:
        cfg = load_config(args.config) if args.config else AmrdConfig()
    except ConfigError as exc:
        print(f"amrd view: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_view(args, cfg))


async def _view(args: argparse.Namespace, cfg) -> int:
    from ..bus import Bus, BusError
    from ..record.viewer import FoxgloveBridge

    try:
        bus = Bus.client(args.connect, robot_id=args.robot, key_prefix=args.prefix, cert_file=args.cert,
                         key_file=args.key, ca_file=args.ca)
    except BusError as exc:
        print(f"amrd view: {exc}", file=sys.stderr)
        return 1
    fp, laser = cfg.robot.footprint, cfg.robot.laser
    try:
        bridge = FoxgloveBridge(bus, host=args.host, port=args.port, footprint=(fp.front_m, fp.rear_m, fp.half_width_m),
                                laser_mount=(laser.x_m, laser.y_m, laser.theta_rad), name=f"amrd {args.robot}")
    except Exception as exc:  # the SDK raises its own error types (port in use, bad host)
        bus.close()
        print(f"amrd view: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 1
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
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
