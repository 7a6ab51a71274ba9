"""``amrd emulate lidar``: one emulated RPLIDAR A3 alone on a pseudo-terminal, on a fixed scene,
its pty path printed so any RPLIDAR client can open it."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

from ..clock import Clock
from ..config.sim import SimLidarConfig, SimPhysicsConfig
from ..paths import resolve_data_path
from ..sim.lidar_emulator import LidarEmulator, ScanSource
from ..sim.lidar_scenes import circular_room_source, map_scene_source

DEFAULT_MAP = "etc/maps/seed_room.yaml"


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        f"Emulated RPLIDAR A3 on a pseudo-terminal. Scene: a fixed laser pose in a map (default the shipped "
        f"{DEFAULT_MAP}) or, with --circle, a circular room (--room-radius). Open the printed path at "
        "256000 baud with any RPLIDAR client.")
    parser.add_argument("--link", help="also create this stable symlink to the pty (like a udev /dev/rplidar)")
    parser.add_argument("--map", default=DEFAULT_MAP, help="map YAML for the scene (default: the shipped seed room)")
    parser.add_argument("--pose", nargs=3, type=float, default=(0.0, 0.0, 0.0), metavar=("X", "Y", "THETA"),
                        help="laser pose in the map (m, m, rad); default 0 0 0")
    parser.add_argument("--circle", action="store_true", help="a circular room around the laser instead of a map")
    parser.add_argument("--room-radius", type=float, default=4.0, help="radius of the circular room (m)")
    parser.add_argument("--scan-rate", type=float, default=None, help="rotation rate (Hz, 5-20)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="sim seconds per wall second")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the sensor noise")
    parser.add_argument("--health", choices=["good", "warning", "error"], default="good", help="reported health")


def scene(args: argparse.Namespace) -> tuple[ScanSource, str]:
    """The scan source the options ask for and its description; ``ValueError`` (a ``MapError``
    for a map that cannot be read) names what was wrong."""
    if args.circle:
        return circular_room_source(args.room_radius), f"circular room, radius {args.room_radius} m"
    path = resolve_data_path(args.map)
    pose = (float(args.pose[0]), float(args.pose[1]), float(args.pose[2]))
    return (map_scene_source(path, pose, occupied_threshold=SimPhysicsConfig().obstacle_threshold),
            f"map {path} at pose {pose}")


def cli_main(args: argparse.Namespace) -> int:
    cfg = SimLidarConfig()
    if args.scan_rate is not None:
        try:
            cfg = SimLidarConfig(**{**cfg.model_dump(), "scan_rate_hz": float(args.scan_rate)})
        except ValueError as exc:
            print(f"amrd emulate lidar: --scan-rate: {exc}", file=sys.stderr)
            return 2
    try:
        clock = Clock(args.time_scale)
        source, description = scene(args)
    except (ValueError, OSError) as exc:
        print(f"amrd emulate lidar: {exc}", file=sys.stderr)
        return 2

    async def main() -> None:
        emu = LidarEmulator(cfg, source, clock, seed=args.seed, link=args.link)
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGHUP):
            loop.add_signal_handler(sig, task.cancel)  # so the pty link is removed on kill
        emu.set_health({"good": 0, "warning": 1, "error": 2}[args.health], 0x0 if args.health == "good" else 0x8001)
        print(emu.path, flush=True)
        print(f"RPLIDAR {emu.info.model_name} fw {emu.info.firmware_str} emulated on {emu.path} (256000 baud); "
              f"scene: {description}; Ctrl-C to stop", file=sys.stderr, flush=True)
        try:
            await emu.run()
        finally:
            emu.close()

    try:
        asyncio.run(main())
    except (KeyboardInterrupt, asyncio.CancelledError):
        pass
    return 0
