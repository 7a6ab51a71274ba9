"""``amrd check-config FILE``: print the resolved config (every default filled in) as YAML, or
the errors one per line (each naming its key path) and exit 1."""

from __future__ import annotations

import argparse
import sys

from amrd.config import ConfigError, dump_config, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="YAML config to validate")
    parser.add_argument("--quiet", "-q", action="store_true", help="print nothing when the config is valid")


def run(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.file)
    except ConfigError as exc:
        print(f"{exc.source}: invalid configuration ({len(exc.errors)} error{'s' if len(exc.errors) != 1 else ''}):", file=sys.stderr)
        for line in exc.errors:
            print(f"  {line}", file=sys.stderr)
        return 1
    if not args.quiet:
        sys.stdout.write(f"# {args.file}: valid; resolved configuration with every default\n")
        sys.stdout.write(dump_config(config))
    return 0
