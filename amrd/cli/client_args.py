"""The options every tool that talks to a running daemon shares (amrctl, ``amrd record``,
``amrd replay``, ``amrd view``), and the client session they open with them."""

from __future__ import annotations

import argparse
import asyncio
import os
import signal
import sys
from typing import TYPE_CHECKING

from ..bus import DEFAULT_ENDPOINT

if TYPE_CHECKING:
    from ..bus import Bus


def add_client_arguments(p: argparse.ArgumentParser, *, connect_help: str = "daemon endpoint") -> None:
    """``--connect/-e``, ``--robot/-r``, ``--prefix``, ``--cert``, ``--key``, ``--ca`` (each
    defaulting to its ``AMRD_*`` environment variable where it has one)."""
    p.add_argument("--connect", "-e", default=os.environ.get("AMRD_CONNECT", DEFAULT_ENDPOINT), metavar="ENDPOINT",
                   help=f"{connect_help} (default $AMRD_CONNECT or {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", "-r", default=os.environ.get("AMRD_ROBOT", "amr1"), metavar="ID", help="robot id (default amr1)")
    p.add_argument("--prefix", default="amr", help="key prefix (bus.key_prefix of the daemon)")
    p.add_argument("--cert", default=os.environ.get("AMRD_CERT"), metavar="FILE",
                   help="this client's certificate for a tls/ endpoint (amrd certs issue; default $AMRD_CERT)")
    p.add_argument("--key", default=os.environ.get("AMRD_KEY"), metavar="FILE", help="its private key (default $AMRD_KEY)")
    p.add_argument("--ca", default=os.environ.get("AMRD_CA"), metavar="FILE",
                   help="the CA that signed the robot's certificate (default $AMRD_CA)")


def open_client_bus(args: argparse.Namespace, prog: str, *, block: bool = False) -> Bus | None:
    """A client session from the options of ``add_client_arguments`` (``block``: see
    ``Bus.client``); None when it cannot be opened (nothing listens, a bad certificate), after
    saying why on stderr as ``prog``."""
    from ..bus import Bus, BusError

    try:
        return Bus.client(args.connect, robot_id=args.robot, key_prefix=args.prefix, cert_file=args.cert,
                          key_file=args.key, ca_file=args.ca, block=block)
    except BusError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return None


def stop_on_signals() -> asyncio.Event:
    """An event set by SIGINT or SIGTERM (the running loop's handlers): a tool's clean end."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    return stop
