"""``amrd run --config FILE [--log-level L]``: run the daemon until SIGTERM/SIGINT."""

from __future__ import annotations

import argparse
import asyncio
import sys

from amrd.config import ConfigError, load_config
from amrd.log import LEVELS, configure_logging, get_logger


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", "-c", required=True, metavar="FILE", help="YAML config (see etc/amrd.yaml)")
    parser.add_argument("--log-level", choices=list(LEVELS), default=None, help="overrides logging.level of the config")
    parser.add_argument("--log-format", choices=["auto", "json", "console"], default=None,
                        help="overrides logging.format (auto: JSON lines unless stdout is a terminal)")
    parser.add_argument("--recorded-clock", action="store_true",
                        help="the daemon's clock follows 'clock' from amrd replay (a daemon without drivers on a recording)")


def needs_simulated_world(config) -> list[str]:
    """What in ``config`` exists only inside ``amrd sim`` (the world is built there, before the
    daemon, and handed to the services in-process); empty for a robot config."""
    why = []
    if "sim_world" in config.services:
        why.append("service sim_world runs the simulated world")
    if config.mcu.i2c.backend == "sim" and "i2c_writer" in config.services:
        why.append("mcu.i2c.backend: sim (the simulated I2C bus)")
    return why


def run(args: argparse.Namespace) -> int:
    from amrd.paths import resolve_data_path

    try:
        config = load_config(resolve_data_path(args.config))
    except ConfigError as exc:
        print(f"amrd: {exc}", file=sys.stderr)
        return 2
    sim_only = needs_simulated_world(config)
    if sim_only:
        print(f"amrd run: {args.config} needs the simulated world ({'; '.join(sim_only)}): "
              f"run it with `amrd sim --config {args.config}`", file=sys.stderr)
        return 2
    configure_logging(args.log_level or config.logging.level, args.log_format or config.logging.format)
    import zenoh

    # zenoh's own (Rust) log on stderr only when asked: RUST_LOG=zenoh=info amrd run ...
    zenoh.try_init_log_from_env()
    log = get_logger("amrd.run")
    log.info("amrd_starting", config=args.config, robot_id=config.robot_id, services=config.services)
    from amrd.daemon import run_daemon  # after logging: imports the service modules lazily

    if args.recorded_clock:
        from amrd.record.clock import run_on_recorded_clock

        return asyncio.run(run_on_recorded_clock(config))
    return asyncio.run(run_daemon(config))
