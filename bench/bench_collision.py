"""Collision monitor reaction latency: ``python -m bench collision``.

The simulated robot (its own services: sim_world, lidar, arbiter, collision_monitor, uart_reader,
i2c_writer) stands on a stand (the wheels turn, the robot does not move: ``sim.physics.slip_pct``
99.9) and is commanded forward at 0.2 m/s on ``cmd/vel/nav``. A disc appears inside the stop zone
ahead, at a random phase of the LiDAR revolution, then vanishes again, TRIALS times.

Measured per trial: from the arrival of the last packet of the first scan that shows the disc
inside the stop zone (the read that completed that revolution, taken from the driver's own
RevolutionAssembler.push) to the I2C write of zero duty cycles (the simulated bus's write). Target
(issue 12): p99 at most 20 ms beyond the scan period. Printed as ratio to the target.
"""

from __future__ import annotations

import asyncio
import math
import random
import statistics
import sys
import time

TRIALS = 40
SCAN_RATE_HZ = 15.0
DRIVE_MPS = 0.2
BEYOND_PERIOD_S = 0.020


def _config(port: int, trials: list[tuple[float, float]]):
    from amrd.config import config_from_dict

    fp = config_from_dict({}).robot.footprint
    # the disc's near edge halfway into the stop zone ahead of the robot at (0, 0, 0), whose reach
    # follows the commanded speed
    from amrd.safety import stop_reach_m

    cm = config_from_dict({}).collision_monitor
    r = 0.08
    x = fp.front_m + stop_reach_m(DRIVE_MPS, cm) / 2 + r
    return config_from_dict({
        "services": ["sim_world", "lidar", "arbiter", "collision_monitor", "uart_reader", "i2c_writer"],
        "bus": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
        "logging": {"level": "warning"},
        "mcu": {"control_mode": "computer", "i2c": {"backend": "sim"}},
        "sim": {"start": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0}, "lidar": {"scan_rate_hz": SCAN_RATE_HZ},
                "physics": {"slip_pct": 99.9},
                "obstacles": [{"type": "disc", "x": x, "y": 0.0, "radius": r, "appear_s": a, "vanish_s": v} for a, v in trials]},
    })


async def measure() -> dict:
    from amrd.bus import free_tcp_port
    from amrd.clock import Clock
    from amrd.control.controller import dead_band_speed_mps
    from amrd.drivers import rplidar as rpl
    from amrd.messages.types import LaserScan, VelocityCommand
    from amrd.protocol.i2c_messages import I2CCodec
    from amrd.safety import footprint_rect, scan_to_base, stop_reach_m, zone_rect
    from amrd.simulation import sim_daemon

    rng = random.Random(7)
    period = 1.0 / SCAN_RATE_HZ
    t_first = 1.0  # after the scenario clock starts (below, once the LiDAR streams)
    trials = [(t_first + 1.2 * i + rng.uniform(0.0, period), t_first + 1.2 * i + 0.6) for i in range(TRIALS)]
    cfg = _config(free_tcp_port(), trials)
    clock = Clock()

    # the arrival of the read that completed each revolution, by the scan's stamp
    completed_at: dict[float, float] = {}
    orig_push = rpl.RevolutionAssembler.push

    def push(self, m, t_rx):
        out = orig_push(self, m, t_rx)
        for s in out:
            completed_at[round(s.stamp, 6)] = t_rx
        return out

    zero = set(I2CCodec(cfg.mcu.i2c.encoding).duty_cycles(0.0, 0.0))
    zero_writes: list[float] = []
    fp = cfg.robot.footprint
    foot = footprint_rect(fp.front_m, fp.rear_m, fp.half_width_m)
    cm = cfg.collision_monitor
    # the monitor's reach at the commanded speed (it follows the speed)
    stop = zone_rect(foot, DRIVE_MPS, stop_reach_m(DRIVE_MPS, cm, dead_band_speed_mps(cfg.robot)), cm.stop_side_m)
    m = cfg.robot.laser
    showing: list[tuple[float, bool]] = []  # (arrival of its last packet, obstacle in the stop zone)
    rpl.RevolutionAssembler.push = push
    try:
        async with sim_daemon(cfg, clock=clock) as run:
            # the simulated bus's writes (the i2c_writer looks its bus's write up on every command)
            i2c = run.world.i2c_bus
            orig_write = i2c.write

            def write(address, data):
                orig_write(address, data)
                if bytes(data) in zero:
                    zero_writes.append(clock.now())

            i2c.write = write
            scans = run.bus.subscribe("scan", LaserScan, maxsize=64)
            await scans.get(timeout=30.0)
            run.world.start_scenario()  # appear_s / vanish_s count from here
            t0 = clock.now()

            async def watch():
                async for s in scans:
                    pts = scan_to_base(s.angle, s.range, m.x_m, m.y_m, m.theta_rad, s.range_min, s.range_max)
                    n = int(stop.contains(pts).sum()) if len(pts) else 0
                    at = completed_at.get(round(s.stamp, 6))
                    if at is not None:
                        showing.append((at, n >= cfg.collision_monitor.min_points))

            watcher = asyncio.ensure_future(watch())
            t_end = t0 + trials[-1][1] + 1.0
            while clock.now() < t_end:
                run.bus.publish("cmd/vel/nav", VelocityCommand(stamp=clock.now(), v_mps=DRIVE_MPS, omega_radps=0.0))
                await clock.sleep(1.0 / cfg.controller.rate_hz)
            watcher.cancel()
    finally:
        rpl.RevolutionAssembler.push = orig_push
    lat: list[float] = []
    prev = False
    for at, shows in showing:
        if shows and not prev:  # the first scan of a trial that shows the disc
            after = [w for w in zero_writes if w >= at]
            if after:
                lat.append(after[0] - at)
        prev = shows
    return {"latencies": lat, "period": period, "trials": TRIALS}


def main() -> int:
    from amrd.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    t = time.monotonic()
    r = asyncio.run(measure())
    lat = sorted(r["latencies"])
    if len(lat) < r["trials"] // 2:
        print(f"collision monitor latency: only {len(lat)} of {r['trials']} trials measured", file=sys.stderr)
        return 1
    p99 = lat[min(len(lat) - 1, math.ceil(0.99 * len(lat)) - 1)]
    target = r["period"] + BEYOND_PERIOD_S
    print(f"collision monitor reaction (last packet of the first scan showing the obstacle in the stop zone -> "
          f"I2C write of zero duty cycles), {len(lat)} trials, scan period {r['period'] * 1e3:.1f} ms:")
    print(f"  median {statistics.median(lat) * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms, max {lat[-1] * 1e3:.1f} ms")
    print(f"  target p99 <= scan period + {BEYOND_PERIOD_S * 1e3:.0f} ms = {target * 1e3:.1f} ms: ratio {p99 / target:.2f} "
          f"({'met' if p99 <= target else 'NOT met'}); beyond the period alone: p99 {p99 * 1e3:.1f} ms vs "
          f"{BEYOND_PERIOD_S * 1e3:.0f} ms, ratio {p99 / BEYOND_PERIOD_S:.2f}")
    print(f"  ({time.monotonic() - t:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
