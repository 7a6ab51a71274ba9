"""``amrd`` entry point: dispatches ``amrd <command> ...`` to ``amrd.cli.<module>``.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported only when their command runs, so ``amrd check-config`` does not pay for numba.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("amrd.cli.run", "run the daemon with a config file"),
    "check-config": ("amrd.cli.check_config", "validate a config file and print the resolved config"),
    "sim": ("amrd.cli.sim", "run the daemon in the embedded simulated world"),
    "emulate": ("amrd.cli.emulate", "run the LiDAR or MCU emulator alone on a pseudo-terminal"),
    "lidar": ("amrd.cli.lidar", "RPLIDAR tools: info, capture, decode"),
    "mcu": ("amrd.cli.mcu", "MCU tools: monitor the UART feedback"),
    "slam": ("amrd.cli.slam", "run the scan matcher offline over a recorded log"),
    "record": ("amrd.cli.record", "record the bus to an MCAP file (raw messages + ROS 2 views)"),
    "replay": ("amrd.cli.replay", "publish a recording's messages at the recorded pace"),
    "view": ("amrd.cli.view", "serve a live Foxglove view of the robot (Foxglove WebSocket)"),
    "plan": ("amrd.cli.plan", "plan a path on a map file and print it"),
    "experiment": ("amrd.cli.experiment", "reproduce the seed's final test and write a report"),
    "certs": ("amrd.cli.certs", "certificates for the bus's mutual TLS: init a CA, issue client certificates"),
    "warmup": ("amrd.cli.warmup", "compile every numba kernel into the cache (once, at install)"),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amrd", description="amrd: navigation daemon for an autonomous mobile robot")
    p.add_argument("--version", action="version", version=f"amrd {importlib.import_module('amrd').__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_mod, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser = build_parser()
        if argv and argv[0] not in ("-h", "--help", "--version"):
            parser.print_usage(sys.stderr)
            print(f"amrd: unknown command {argv[0]!r}; one of: {', '.join(COMMANDS)}", file=sys.stderr)
            return 2
        parser.parse_args(argv)
        parser.print_help()
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"amrd {name}", description=COMMANDS[name][1])
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # amrd mcu monitor | head: the reader left; end as a Unix tool does
        from .amrctl import stdout_gone

        return stdout_gone()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
