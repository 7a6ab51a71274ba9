"""``amrd emulate lidar|mcu``: run one emulator alone on a pseudo-terminal and print its path,
so a user can point their own client (or a real robot's MCU tools) at it."""

from __future__ import annotations

import argparse
import importlib

EMULATORS = {
    "lidar": "amrd.cli.emulate_lidar",
    "mcu": "amrd.sim.mcu_emulator",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="device", required=True, metavar="DEVICE")
    for name, mod in EMULATORS.items():
        p = sub.add_parser(name, help=f"run the {name} emulator")
        importlib.import_module(mod).add_cli_arguments(p)


def run(args: argparse.Namespace) -> int:
    return int(importlib.import_module(EMULATORS[args.device]).cli_main(args) or 0)
