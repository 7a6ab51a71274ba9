"""Simulation benchmarks (figures and ratios, never pass/fail).

1. Ray casting against the true map, in beams per second, as a ratio to the RPLIDAR A3's
   16,000 samples/s (the rate the LiDAR emulator must sustain in real time): bulk casts of one
   revolution, and the emulator's way -- the world's ``scan_source`` called per packet batch of
   32 samples (pose interpolation included) -- on the seed room and on the 2048 x 2048 hospital.
2. The full daemon in simulation (``amrd sim --goal 3.8 2.8`` in-process: sim world, LiDAR
   emulator + driver at 15 Hz scans, scan matcher, AMCL, planner, controller, MCU link):
   process CPU time per wall second while driving, as a share of one core, and the real-time
   factor achieved.

Run: ``python -m bench sim`` or ``python bench/bench_sim.py [--no-daemon]``.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import resource
import sys
import time
from pathlib import Path

import numpy as np

from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parents[1]
A3_SAMPLES_PER_S = 16000.0


def _free_poses(world, n, rng):
    xmin, ymin, xmax, ymax = world.grid.bounds()
    out = []
    while len(out) < n:
        p = (rng.uniform(xmin, xmax), rng.uniform(ymin, ymax), rng.uniform(-math.pi, math.pi))
        try:
            world.physics.teleport(p)
        except ValueError:
            continue
        out.append(p)
    return out


def _open_spot(map_file: str) -> tuple[float, float]:
    """The first point (scanning from the map origin) with 0.7 m of free cells around it."""
    from amrd.maps.io import load_map

    grid = load_map(map_file).grid
    k = round(0.7 / grid.resolution)
    free = grid.data == 0
    for r in range(k, grid.height - k, k):
        for c in range(k, grid.width - k, k):
            if free[r - k:r + k, c - k:c + k].all():
                x, y = grid.cell_to_world(r, c)
                return float(x), float(y)
    raise ValueError(f"{map_file}: no open spot for the robot")


def bench_raycast(map_file: str, seconds: float = 1.0) -> dict:
    from amrd.clock import Clock
    from amrd.config import config_from_dict
    from amrd.sim.world import SimWorld

    sx, sy = _open_spot(map_file)
    cfg = config_from_dict({"sim": {"map_file": map_file, "start": {"x_m": sx, "y_m": sy, "theta_rad": 0.0}}})
    world = SimWorld(cfg, Clock())
    world.warm_up()
    rng = np.random.default_rng(3)
    poses = _free_poses(world, 64, rng)
    bearings = np.linspace(-math.pi, math.pi, 1600, endpoint=False)
    # bulk: one revolution per call
    n = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for p in poses:
            world.raycaster.scan(p, bearings, 25.0)
            n += len(bearings)
    bulk = n / (time.perf_counter() - t0)
    # the emulator's way: scan_source per 32-sample batch at increasing times
    world.teleport(poses[0])
    batch = bearings[:32]
    n = 0
    t = world.time
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(200):
            world.scan_source(batch, t)
            n += len(batch)
    batched = n / (time.perf_counter() - t0)
    return {"map": Path(map_file).stem, "cells": world.grid.width * world.grid.height, "bulk": bulk, "batched": batched}


def bench_physics_tick(ticks: int = 4000) -> float:
    """Seconds per physics tick (one 5 ms step: duty cycles -> wheels -> arc -> footprint check ->
    truth history), the robot driving a gentle arc in the seed room."""
    from amrd.clock import Clock
    from amrd.config import config_from_dict
    from amrd.sim.world import SimWorld

    class ArcDutyCycles:  # the MCU's motor interface only
        def motor_command(self):
            return (20.0, 19.0)

        def set_wheel_feedback(self, wr, wl):
            pass

    world = SimWorld(config_from_dict({"sim": {}}), Clock())
    world.warm_up()
    world.mcu = ArcDutyCycles()
    t = world.time
    t0 = time.perf_counter()
    for k in range(ticks):
        world.advance_to(t + 0.005 * (k + 1))
    return (time.perf_counter() - t0) / ticks


async def _drive(args) -> dict:
    from amrd.cli import sim as sim_cli
    from amrd.simulation import drive_to_goal, sim_daemon

    ns = argparse.Namespace(config="etc/sim.yaml", goal=[3.8, 2.8], time_scale=args.time_scale, map_file=None,
                            start=None, i2c_corruption=None, uart_corruption=None, mcu_lag=None, timeout=120.0,
                            localization_timeout=60.0, seed=None, listen=f"tcp/127.0.0.1:{free_tcp_port()}",
                            log_level="warning", quiet=True)
    config = sim_cli.build_config(ns)
    config.sim.lidar.scan_rate_hz = 15.0
    from amrd.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    async with sim_daemon(config) as run:
        clock = run.clock
        cpu0, wall0, sim0 = time.process_time(), time.monotonic(), clock.now()
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        result = await drive_to_goal(run, ns.goal, timeout_s=ns.timeout, localize_timeout_s=ns.localization_timeout)
        ru1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu, wall, simt = time.process_time() - cpu0, time.monotonic() - wall0, clock.now() - sim0
        health = run.daemon.health()
        code = sim_cli.exit_code(result, run)
        distance = run.world.physics.distance_m
    return {"code": code, "reason": result.reason, "drive_s": result.drive_time_s, "cpu_s": cpu, "wall_s": wall,
            "sim_s": simt, "utime": ru1.ru_utime - ru0.ru_utime, "stime": ru1.ru_stime - ru0.ru_stime,
            "distance_m": distance, "health": health}


async def _share_of(services: list[str], seconds: float) -> float:
    """Process CPU share of one core with only ``services`` running (robot at rest)."""
    from amrd.config import load_config
    from amrd.simulation import sim_daemon

    config = load_config(REPO / "etc/sim.yaml")
    config.services = services
    config.bus.listen = [f"tcp/127.0.0.1:{free_tcp_port()}"]
    async with sim_daemon(config):
        await asyncio.sleep(1.0)
        cpu0, wall0 = time.process_time(), time.monotonic()
        await asyncio.sleep(seconds)
        return (time.process_time() - cpu0) / (time.monotonic() - wall0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_sim")
    p.add_argument("--no-daemon", action="store_true", help="only the ray casting figures")
    p.add_argument("--time-scale", type=float, default=1.0)
    args = p.parse_args(argv if argv is not None else [])
    print("== sim: ray casting against the true map (beams/s; ratio to the A3's 16,000 samples/s)")
    for m in ("etc/maps/seed_room.yaml", "etc/maps/hospital_floor.yaml"):
        r = bench_raycast(str(REPO / m))
        print(f"  {r['map']:<15} {r['cells']:>9} cells  bulk (1600-beam revolutions) {r['bulk']:>12,.0f} beams/s = "
              f"{r['bulk'] / A3_SAMPLES_PER_S:7.1f} x A3   emulator batches of 32 {r['batched']:>11,.0f} beams/s = "
              f"{r['batched'] / A3_SAMPLES_PER_S:6.1f} x A3")
    tick = bench_physics_tick()
    print(f"== sim: physics tick {tick * 1e6:.1f} us = {tick * 200:.3f} of one core at 200 Hz")
    if args.no_daemon:
        return 0
    print("== sim: the full daemon driving to (3.8, 2.8) in the seed room, 15 Hz scans")
    try:
        r = asyncio.run(_drive(args))
    except ImportError as exc:
        print(f"  not available: {exc}")
        return 0
    share = r["cpu_s"] / r["wall_s"] if r["wall_s"] > 0 else math.nan
    hw = asyncio.run(_share_of(["sim_world", "lidar", "uart_reader"], 8.0))
    print(f"  the simulated hardware alone (world physics 200 Hz, LiDAR emulator + driver at 15 Hz, MCU emulator + "
          f"UART reader), robot at rest: {hw:.2f} of one core")
    print(f"  result: exit {r['code']} {r['reason']}; drive {r['drive_s']:.1f} s sim, {r['distance_m']:.2f} m")
    print(f"  CPU {r['cpu_s']:.2f} s over {r['wall_s']:.2f} s wall = {share:.2f} of one core "
          f"(user {r['utime']:.2f} s, system {r['stime']:.2f} s); real-time factor {r['sim_s'] / r['wall_s']:.2f} "
          f"at time scale {args.time_scale:g}")
    sw = r["health"].get("sim_world", {}).get("counters", {})
    if sw:
        print(f"  sim_world: physics {sw.get('physics_rate_hz')} Hz, max step gap {sw.get('max_step_gap_s')} s")
    for name, key in (("scan_matcher", "match_ms"), ("amcl", "update_ms"), ("lidar", "rate_hz")):
        c = r["health"].get(name, {}).get("counters", {})
        if key in c:
            print(f"  {name}: {key} {c[key]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
