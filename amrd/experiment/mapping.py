"""The mapping phase (seed §4.1) in the simulated seed room: ``amrd experiment mapping``.

The seed moved the robot by hand, slowly, with hector_mapping running and the map saved by
``map_saver`` at the end. Here a scripted route stands in for the hand: the daemon runs with the
scan matcher in mapping mode (no map server, AMCL, planner or controller), a route follower
reads the mapping pose (``slam/pose``, the only localization there is while mapping: no truth
is used to drive) and sends (v, omega) on ``cmd/vel/safe`` (on the daemon's own session: no
arbiter or collision monitor runs in this phase), which the I2C writer turns into duty cycles for
the MCU as in the seed's computer-control set-up. At the end the map is saved through the scan matcher's
``map/save`` queryable (what ``amrctl map save NAME`` does) and compared with the true map
(``metrics.map_match``): the built map's frame is the mapping start pose.

The route follower turns in place when the next waypoint is more than ``turn_in_place_rad`` off
the heading and otherwise drives with the seed's proportional law (eq. 5.4-5.6); wheel speeds and
duty cycles come from ``amrd.control.controller`` (eq. 5.8, 5.10), the same code the daemon uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..config import AmrdConfig, config_from_dict
from ..control.controller import control_command, heading_error
from ..log import configure_logging
from ..maps.io import load_map
from ..messages.queries import MapSaveRequest
from ..messages.types import Pose, SimTruth, VelocityCommand
from ..simulation import sim_daemon
from . import metrics as M
from .setup import ExperimentError, ExperimentOptions, free_tcp_port, resolve, run_config

#: A loop around the seed room's central obstacle (x 1.5-2.7, y 0.9-2.2 in the true map),
#: starting and ending at the start pose (0, 0). The robot turns in place at the corners, so every
#: point keeps the footprint's circumscribed radius (0.44 m: front 0.38, half-width 0.23) plus a
#: margin from every wall and obstacle (the bottom leg passes 0.6 m above the cabinet).
SEED_ROOM_ROUTE: tuple[tuple[float, float], ...] = (
    (0.8, 0.4), (3.7, 0.4), (3.7, 1.5), (3.7, 2.9), (2.1, 2.9), (0.4, 2.9), (0.4, 1.5), (0.4, 0.4), (0.0, 0.0),
)

#: Three sides of the loop (left, top, right of the obstacle): the A3's 25 m range sees every
#: surface of the room from there; the tests use it to stay short.
SHORT_ROUTE: tuple[tuple[float, float], ...] = ((0.4, 0.4), (0.4, 1.5), (0.4, 2.9), (2.1, 2.9), (3.7, 2.9), (3.7, 1.5), (3.7, 0.4))

MAPPING_SERVICES = ["sim_world", "lidar", "scan_matcher", "uart_reader", "i2c_writer"]


@dataclass
class MappingOptions:
    out: str = "mapping"
    name: str = "built_seed_room"
    seed: int = 1
    time_scale: float = 1.0
    route: tuple[tuple[float, float], ...] = SEED_ROOM_ROUTE
    reach_m: float = 0.15
    max_speed_mps: float = 0.25          # "the robot has to be moved slowly for better results" (§4.1)
    max_turn_radps: float = 0.8
    turn_in_place_rad: float = 0.5
    kv: float = 0.6
    kw: float = 1.2
    rate_hz: float = 20.0
    timeout_s: float = 240.0             # sim seconds for the whole route
    pose_timeout_s: float = 30.0         # sim seconds for the first slam/pose


def route_command(pose_xyt, target_xy, opts: MappingOptions) -> tuple[float, float]:
    """(v, omega) towards the waypoint: turn in place beyond ``turn_in_place_rad``, else eq. 5.4-5.6."""
    x, y, th = pose_xyt
    te = heading_error(th, math.atan2(target_xy[1] - y, target_xy[0] - x))
    if abs(te) > opts.turn_in_place_rad:
        w = max(-opts.max_turn_radps, min(opts.max_turn_radps, opts.kw * te))
        return 0.0, w
    return control_command(pose_xyt, target_xy, opts.kv, opts.kw, opts.max_speed_mps, opts.max_turn_radps)


def mapping_config(base: AmrdConfig, opts: MappingOptions, map_dir: str) -> AmrdConfig:
    eo = ExperimentOptions(seed=opts.seed, time_scale=opts.time_scale,
                           extra={"services": list(MAPPING_SERVICES), "slam.map_dir": map_dir})
    cfg = run_config(base, eo, base.tracker.threshold_m, 0, port=free_tcp_port())
    d = cfg.model_dump(mode="python")
    d["slam"]["mode"] = "mapping"
    # the i2c_writer converts with the controller's speed limit: the route's is the slower one
    d["controller"]["max_linear_speed_mps"] = float(opts.max_speed_mps)
    return config_from_dict(d, source="mapping phase")


async def run_mapping(base: AmrdConfig, opts: MappingOptions, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Drive the route, save the map, compare it with the true map; returns the figures."""
    say = progress or (lambda _s: None)
    out = os.path.abspath(opts.out)
    os.makedirs(out, exist_ok=True)
    cfg = mapping_config(base, opts, out)
    assert cfg.sim is not None  # the mapping phase runs in simulation (load_base_config checked)
    truth_xy: list[tuple[float, float, float, bool]] = []
    slam_xy: list[tuple[float, float, float]] = []
    wall0 = time.monotonic()
    subs: list = []
    summary: dict[str, Any] = {}
    async with sim_daemon(cfg) as sim:
        bus, clock = sim.bus, sim.clock
        try:
            pose_sub = bus.subscribe("slam/pose", Pose, maxsize=4)
            truth_sub = bus.subscribe("sim/truth", SimTruth, maxsize=100_000)
            subs += [pose_sub, truth_sub]

            async def keep_truth():
                async for t in truth_sub:
                    truth_xy.append((t.stamp, t.x, t.y, bool(t.collision)))

            truth_task = asyncio.get_running_loop().create_task(keep_truth())
            try:
                pose = await pose_sub.get(timeout=opts.pose_timeout_s / cfg.sim.time_scale)
            except TimeoutError:
                raise ExperimentError(f"mapping: no slam/pose within {opts.pose_timeout_s:.0f} s (is the scan matcher in mapping mode running?)") from None
            say(f"mapping: driving {len(opts.route)} waypoints")
            i = 0
            deadline = clock.now() + opts.timeout_s
            period = 1.0 / opts.rate_hz
            while i < len(opts.route):
                p = pose_sub.latest() or pose
                pose = p
                slam_xy.append((p.stamp, p.x, p.y))
                wx, wy = opts.route[i]
                if math.hypot(wx - p.x, wy - p.y) < opts.reach_m:
                    i += 1
                    say(f"mapping: waypoint {i}/{len(opts.route)} at ({wx:.2f}, {wy:.2f})")
                    continue
                if clock.now() > deadline:
                    raise ExperimentError(f"mapping: route not finished in {opts.timeout_s:.0f} s (waypoint {i + 1} of {len(opts.route)})")
                if truth_xy and truth_xy[-1][3]:
                    raise ExperimentError(f"mapping: the robot hit an obstacle at ({truth_xy[-1][1]:.2f}, {truth_xy[-1][2]:.2f})")
                v, w = route_command((p.x, p.y, p.theta), (wx, wy), opts)
                bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=v, omega_radps=w, source="nav", reason="mapping route"))
                await clock.sleep(period)
            for _ in range(int(opts.rate_hz)):  # stop, and let the last scans in
                bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=0.0, omega_radps=0.0, source="nav", reason="mapping done"))
                await clock.sleep(period)
            await clock.sleep(max(2.0, cfg.slam.map_publish_period_s))
            reply = await bus.query("map/save", MapSaveRequest(name=opts.name), timeout=10.0)
            if not reply.get("ok"):
                raise ExperimentError(f"mapping: map/save refused: {reply.get('error', reply)}")
            yaml_path = reply.get("yaml") or os.path.join(out, f"{opts.name}.yaml")
            truth_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await truth_task
        finally:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.close()
            with contextlib.suppress(Exception):
                summary = sim.world.summary()
    true_map = load_map(resolve(cfg.sim.map_file)).grid
    built = load_map(yaml_path).grid
    start = (cfg.sim.start.x_m, cfg.sim.start.y_m, cfg.sim.start.theta_rad)
    mm = M.map_match(true_map.data, true_map.resolution, true_map.origin, built.data, built.resolution, built.origin,
                     start_pose=start)
    res = {"yaml": yaml_path, "recall": mm.recall, "precision": mm.precision, "true_cells": mm.true_cells,
           "built_cells": mm.built_cells, "collisions": int(summary.get("collisions", 0) or 0),
           "wall_time_s": time.monotonic() - wall0, "route_points": len(opts.route)}
    say(f"mapping: saved {yaml_path}: recall {mm.recall:.1%}, precision {mm.precision:.1%}")
    return res


def mapping_main(config: AmrdConfig, name: str, out_dir: str | None = None, log_level: str = "warning") -> int:
    """``amrd sim --mapping`` / ``amrd experiment mapping``: run, print the figures; exit status 0
    when at least 90 % of the true occupied cells were mapped (issue 7), 1 otherwise, 2 on error."""
    configure_logging(log_level, "auto", stream=sys.stderr)
    opts = MappingOptions(out=out_dir or config.slam.map_dir, name=name, seed=config.sim.seed if config.sim else 1,
                          time_scale=config.sim.time_scale if config.sim else 1.0)
    try:
        res = asyncio.run(run_mapping(config, opts, progress=lambda s: print(s, file=sys.stderr, flush=True)))
    except ExperimentError as exc:
        print(f"mapping: {exc}", file=sys.stderr)
        return 2
    print(f"map saved: {res['yaml']}")
    print(f"match with the true map: {res['recall']:.1%} of the true occupied cells have a built occupied cell "
          f"within 1 cell (precision {res['precision']:.1%}); collisions: {res['collisions']}")
    return 0 if res["recall"] >= 0.9 and res["collisions"] == 0 else 1
