"""The mapping phase (seed §4.1) in the simulated world: ``amrd sim --mapping``, ``amrd experiment mapping``.

The seed moved the robot by hand, slowly, with hector_mapping running and the map saved by
``map_saver`` at the end. Here a scripted route stands in for the hand: the daemon runs with the
scan matcher in mapping mode (no map server, AMCL, planner or controller), a route follower
reads the mapping pose (``slam/pose``, the only localization there is while mapping: no truth
is used to drive) and sends (v, omega) on ``cmd/vel/teleop``, as a hand on the keyboard would:
through the arbiter and the collision monitor, so a pose gone wrong stops the robot at a wall
instead of driving it in, to the I2C writer, which turns it into duty cycles for the MCU as in the
seed's computer-control set-up. At the end the map is saved through the scan matcher's
``map/save`` queryable (what ``amrctl map save NAME`` does) and compared with the true map
(``metrics.map_match``): the built map's frame is the mapping start pose.

On the seed room the route is the fixed loop round its central obstacle (``SEED_ROOM_ROUTE``); on
any other true map (``amrd sim --mapping --map ... --start X Y THETA``, e.g. the hospital floor) it
is planned on the true map with the product's planner (``plan_route``): a closed tour from the
start through seeded random free points, each leg planned with the footprint's circumscribed
radius plus ``route_clearance_m`` kept clear (so the tour keeps to corridors wider than that
and turns in place safely), until it is ``route_length_m`` long with the way back; a tour that
comes back through corridors it has driven closes loops.

The map is scored twice: against every true surface a range sensor could see (``map_match`` as
for the seed room, where the route sees the whole room), and against the true surfaces the
laser could have seen from the true path (``seen_surfaces``: the true map ray-cast from the
truth poses), which is what a route through part of a building can be asked to map.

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

import numpy as np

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

#: On a planned tour the follower turns in place beyond this heading error (rad): its corners
#: are the planner's, and an arc into a 2.6 m corridor beyond it swings the footprint to a wall.
PLANNED_TURN_IN_PLACE_RAD = 0.2
#: A planned tour's top speed (m/s): the navigation's cruising speed (a tour of hundreds of metres
#: at the seed room's 0.25 m/s takes twenty minutes a run).
PLANNED_MAX_SPEED_MPS = 0.5

MAPPING_SERVICES = ["sim_world", "lidar", "scan_matcher", "uart_reader", "arbiter", "collision_monitor", "i2c_writer"]


@dataclass
class MappingOptions:
    out: str = "mapping"
    name: str = "built_seed_room"
    seed: int = 1
    time_scale: float = 1.0
    # waypoints in the true map's frame; None: plan a tour on the true map (plan_route)
    route: tuple[tuple[float, float], ...] | None = SEED_ROOM_ROUTE
    route_length_m: float = 250.0        # a planned tour's length with its way back, at least
    route_seed: int = 2                  # of a planned tour's random points (seed 1 on the hospital floor from (14, 18): out and back; 2: round two blocks)
    route_clearance_m: float = 0.15      # kept beyond the footprint's circumscribed radius on a planned tour
    slam: dict[str, Any] | None = None   # ``slam`` parameters changed for this run (e.g. {"use_wheel_odometry": True})
    reach_m: float = 0.15
    max_speed_mps: float = 0.25          # "the robot has to be moved slowly for better results" (§4.1)
    max_turn_radps: float = 0.8
    turn_in_place_rad: float = 0.5
    kv: float = 0.6
    kw: float = 1.2
    rate_hz: float = 20.0
    timeout_s: float = 240.0             # sim seconds for the whole route
    pose_timeout_s: float = 30.0         # sim seconds for the first slam/pose


def plan_route(grid, start_xy, length_m: float, seed: int, robot, planner_cfg, clearance_m: float = 0.15,
               comfort_m: float = 0.5, max_tries: int = 2000) -> np.ndarray:
    """A closed tour on the true map from ``start_xy``: (N, 2) waypoints (the planned paths'
    vertices), the last one the start, ``length_m`` to 1.25 ``length_m`` long when the map has room.
    Random free points (``seed``) that the planner reaches from the start are visited in the order
    of their bearing round the centroid of them and the start, so the tour goes round the blocks
    between corridors rather than out and back (a loop for the loop closure to close); points are
    added until the tour is ``length_m`` long. Every leg keeps the footprint's circumscribed
    radius plus ``clearance_m`` clear of the true map's obstacles, and ``comfort_m`` more where
    there is room (``robot``: the ``robot`` section, ``planner_cfg``: the ``planner`` section).
    Raises ExperimentError when no point can be reached."""
    from ..planning.planner import GridPlanner, PlanningError

    fp = robot.footprint
    radius = math.hypot(max(fp.front_m, fp.rear_m), fp.half_width_m) + clearance_m
    # the preferred clearance keeps the tour near a corridor's middle where it has room, so the
    # follower's turns and its pose's error do not bring the footprint to a wall
    planner = GridPlanner(grid, planner_cfg.replaced(inflation_radius_m=radius, clearance_margin_m=comfort_m), robot)
    free = np.argwhere(grid.data == 0)
    if len(free) == 0:
        raise ExperimentError("mapping: the true map has no free cell to plan a route through")
    rng = np.random.default_rng(seed)
    start = (float(start_xy[0]), float(start_xy[1]))
    legs: dict[tuple, tuple[np.ndarray, float]] = {}

    def leg(a, b):
        if (a, b) not in legs:
            try:
                r = planner.plan(a, b)
                legs[(a, b)] = (r.vertices, r.length_m)
            except PlanningError:
                legs[(a, b)] = (np.empty((0, 2)), math.inf)
        return legs[(a, b)]

    def tour(points):
        c = np.mean(np.array([start] + points), axis=0)
        order = sorted(points, key=lambda p: math.atan2(p[1] - c[1], p[0] - c[0]))
        # begin with the point whose bearing follows the start's, end at the start
        a0 = math.atan2(start[1] - c[1], start[0] - c[0])
        order.sort(key=lambda p: math.remainder(math.atan2(p[1] - c[1], p[0] - c[0]) - a0, math.tau) % math.tau)
        stops = [start] + order + [start]
        parts = [leg(stops[i], stops[i + 1]) for i in range(len(stops) - 1)]
        return parts, sum(p[1] for p in parts)

    points: list[tuple[float, float]] = []
    parts: list = []
    for _ in range(max_tries):
        r, c = free[rng.integers(len(free))]
        w = (float((c + 0.5) * grid.resolution + grid.origin[0]), float((r + 0.5) * grid.resolution + grid.origin[1]))
        if not math.isfinite(leg(start, w)[1]) or not math.isfinite(leg(w, start)[1]):
            continue
        got, total = tour(points + [w])
        if not math.isfinite(total) or total > 1.25 * length_m:
            continue
        points.append(w)
        parts = got
        if total >= length_m:
            break
    if not parts:
        raise ExperimentError(f"mapping: no point of the true map is reachable from the start ({start[0]:.2f}, {start[1]:.2f}) "
                              f"with {radius:.2f} m kept clear in {max_tries} tries")
    pts = np.vstack([parts[0][0][:1]] + [v[1:] for v, _ in parts])
    pts[-1] = start
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
    return pts[keep][1:]


def seen_surfaces(true_grid, poses: np.ndarray, lidar, occupied_threshold: int, beams: int = 720,
                  every_m: float = 0.25, every_rad: float = 0.3) -> np.ndarray:
    """The true map's cells the laser could have hit from ``poses`` ((N, 3) truth poses of the
    laser, true map frame): every ``beams`` bearings (outside the lidar's blind sector) cast to
    its range from a pose every ``every_m`` / ``every_rad`` of the path; bool mask of the true
    grid's shape, True on every cell a ray ended in."""
    from ..sim.raycast import RayCaster

    caster = RayCaster(true_grid, occupied_threshold=occupied_threshold)
    bear = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    if lidar.blind_sector_width_rad > 0.0:
        off = np.abs(np.remainder(bear - lidar.blind_sector_center_rad + math.pi, math.tau) - math.pi)
        bear = bear[off > 0.5 * lidar.blind_sector_width_rad]
    seen = np.zeros(true_grid.data.shape, dtype=bool)
    last = None
    h, w = seen.shape
    for x, y, th in np.asarray(poses, dtype=np.float64).reshape(-1, 3):
        if last is not None and math.hypot(x - last[0], y - last[1]) < every_m and abs(math.remainder(th - last[2], math.tau)) < every_rad:
            continue
        last = (x, y, th)
        r = caster.scan((x, y, th), bear, lidar.range_max_m)
        hit = np.isfinite(r) & (r < lidar.range_max_m)
        # a step past the surface the ray stopped at lands inside the cell it hit
        d = r[hit] + 0.25 * true_grid.resolution
        a = bear[hit] + th
        col = np.floor((x + d * np.cos(a) - true_grid.origin[0]) / true_grid.resolution).astype(np.int64)
        row = np.floor((y + d * np.sin(a) - true_grid.origin[1]) / true_grid.resolution).astype(np.int64)
        ok = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        seen[row[ok], col[ok]] = True
    return seen & (true_grid.data >= occupied_threshold)


def route_command(pose_xyt, target_xy, opts: MappingOptions) -> tuple[float, float]:
    """(v, omega) towards the waypoint: turn in place beyond ``turn_in_place_rad``, else eq. 5.4-5.6."""
    x, y, th = pose_xyt
    te = heading_error(th, math.atan2(target_xy[1] - y, target_xy[0] - x))
    if abs(te) > opts.turn_in_place_rad:
        w = max(-opts.max_turn_radps, min(opts.max_turn_radps, opts.kw * te))
        return 0.0, w
    return control_command(pose_xyt, target_xy, opts.kv, opts.kw, opts.max_speed_mps, opts.max_turn_radps)


def mapping_config(base: AmrdConfig, opts: MappingOptions, map_dir: str) -> AmrdConfig:
    st = base.sim.start if base.sim is not None else None
    eo = ExperimentOptions(seed=opts.seed, time_scale=opts.time_scale,
                           start=(st.x_m, st.y_m, st.theta_rad) if st is not None else (0.0, 0.0, 0.0),
                           extra={"services": list(MAPPING_SERVICES), "slam.map_dir": map_dir})
    cfg = run_config(base, eo, base.tracker.threshold_m, 0, port=free_tcp_port())
    d = cfg.model_dump(mode="python")
    d["slam"]["mode"] = "mapping"
    for key, value in (opts.slam or {}).items():
        if "." in key:  # a subsection's parameter, e.g. loop_closure.enabled
            sec, _, name = key.partition(".")
            d["slam"][sec][name] = value
        else:
            d["slam"][key] = value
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
    true_map = load_map(resolve(cfg.sim.map_file)).grid
    start = (cfg.sim.start.x_m, cfg.sim.start.y_m, cfg.sim.start.theta_rad)
    if opts.route is None:
        t0 = time.perf_counter()
        route_true = plan_route(true_map, start[:2], opts.route_length_m, opts.route_seed, cfg.robot, cfg.planner,
                                opts.route_clearance_m)
        say(f"mapping: planned a closed tour of {len(route_true)} waypoints in {time.perf_counter() - t0:.1f} s")
    else:
        route_true = np.asarray(opts.route, dtype=np.float64).reshape(-1, 2)
    route_len = float(np.sum(np.hypot(*np.diff(np.vstack([start[:2], route_true]), axis=0).T)))
    # the follower drives on slam/pose, whose frame is the mapping start pose
    cs, sn = math.cos(start[2]), math.sin(start[2])
    dx, dy = route_true[:, 0] - start[0], route_true[:, 1] - start[1]
    route = [(float(cs * a + sn * b), float(-sn * a + cs * b)) for a, b in zip(dx, dy, strict=True)]
    # sim seconds for the whole route: the configured time, or the route at a third of the speed
    timeout_s = max(opts.timeout_s, 3.0 * route_len / opts.max_speed_mps)
    truth_xy: list[tuple[float, float, float, bool]] = []
    truth_pose: list[tuple[float, float, float]] = []
    slam_xy: list[tuple[float, float, float, float]] = []  # stamp, x, y, theta of slam/pose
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
                    truth_pose.append((t.x, t.y, t.theta))

            truth_task = asyncio.get_running_loop().create_task(keep_truth())
            try:
                pose = await pose_sub.get(timeout=opts.pose_timeout_s / cfg.sim.time_scale)
            except TimeoutError:
                raise ExperimentError(f"mapping: no slam/pose within {opts.pose_timeout_s:.0f} s (is the scan matcher in mapping mode running?)") from None
            say(f"mapping: driving {len(route)} waypoints, {route_len:.0f} m")
            i = 0
            deadline = clock.now() + timeout_s
            period = 1.0 / opts.rate_hz
            while i < len(route):
                p = pose_sub.latest() or pose
                pose = p
                slam_xy.append((p.stamp, p.x, p.y, p.theta))
                wx, wy = route[i]
                if math.hypot(wx - p.x, wy - p.y) < opts.reach_m:
                    i += 1
                    say(f"mapping: waypoint {i}/{len(route)} at ({route_true[i - 1, 0]:.2f}, {route_true[i - 1, 1]:.2f})")
                    continue
                if clock.now() > deadline:
                    raise ExperimentError(f"mapping: route not finished in {timeout_s:.0f} s (waypoint {i + 1} of {len(route)})")
                if truth_xy and truth_xy[-1][3]:
                    raise ExperimentError(f"mapping: the robot hit an obstacle at ({truth_xy[-1][1]:.2f}, {truth_xy[-1][2]:.2f})")
                v, w = route_command((p.x, p.y, p.theta), (wx, wy), opts)
                bus.publish("cmd/vel/teleop", VelocityCommand(stamp=clock.now(), v_mps=v, omega_radps=w, source="teleop", reason="mapping route"))
                await clock.sleep(period)
            for _ in range(int(opts.rate_hz)):  # stop, and let the last scans in
                bus.publish("cmd/vel/teleop", VelocityCommand(stamp=clock.now(), v_mps=0.0, omega_radps=0.0, source="teleop", reason="mapping done"))
                await clock.sleep(period)
            await clock.sleep(max(2.0, cfg.slam.map_publish_period_s))
            reply = await bus.query("map/save", MapSaveRequest(name=opts.name), timeout=10.0)
            if not reply.get("ok"):
                raise ExperimentError(f"mapping: map/save refused: {reply.get('error', reply)}")
            yaml_path = reply.get("yaml") or os.path.join(out, f"{opts.name}.yaml")
            health = _scan_matcher_health(sim.daemon)
            truth_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await truth_task
        finally:
            for s in subs:
                with contextlib.suppress(Exception):
                    s.close()
            with contextlib.suppress(Exception):
                summary = sim.world.summary()
    built = load_map(yaml_path).grid
    mm = M.map_match(true_map.data, true_map.resolution, true_map.origin, built.data, built.resolution, built.origin,
                     start_pose=start)
    # the laser's truth poses (the laser sits at robot.laser on base_link)
    tp = np.asarray(truth_pose, dtype=np.float64).reshape(-1, 3)
    las = cfg.robot.laser
    lp = np.column_stack([tp[:, 0] + np.cos(tp[:, 2]) * las.x_m - np.sin(tp[:, 2]) * las.y_m,
                          tp[:, 1] + np.sin(tp[:, 2]) * las.x_m + np.cos(tp[:, 2]) * las.y_m, tp[:, 2] + las.theta_rad])
    seen = seen_surfaces(true_map, lp, cfg.sim.lidar, cfg.sim.physics.obstacle_threshold)
    ms = M.map_match(true_map.data, true_map.resolution, true_map.origin, built.data, built.resolution, built.origin,
                     start_pose=start, true_mask=seen)
    pose_err = _pose_error(slam_xy, truth_xy, start)
    # the two trajectories beside the map, for a look at where the map went wrong
    np.savez_compressed(os.path.join(out, f"{opts.name}_trajectories.npz"), slam=np.asarray(slam_xy, dtype=np.float64).reshape(-1, 4),
                        truth=np.asarray(truth_pose, dtype=np.float64).reshape(-1, 3),
                        truth_stamp=np.asarray([t[0] for t in truth_xy], dtype=np.float64), start=np.asarray(start))
    res = {"yaml": yaml_path, "recall": mm.recall, "precision": mm.precision, "true_cells": mm.true_cells,
           "built_cells": mm.built_cells, "seen_recall": ms.recall, "seen_cells": ms.true_cells,
           "collisions": int(summary.get("collisions", 0) or 0), "wall_time_s": time.monotonic() - wall0,
           "route_points": len(route), "route_m": route_len, "sim_s": (truth_xy[-1][0] - truth_xy[0][0]) if truth_xy else 0.0,
           "real_time_factor": summary.get("real_time_factor"), "scan_matcher": health, **pose_err}
    say(f"mapping: saved {yaml_path}: recall {mm.recall:.1%} (of the surfaces seen from the path {ms.recall:.1%}), "
        f"precision {mm.precision:.1%}")
    return res


def _pose_error(slam_xy, truth_xy, start) -> dict[str, float]:
    """The follower's ``slam/pose`` positions (map frame = the start pose) against the truth at
    the same stamps: the worst, median and final distance (m), NaN without samples."""
    if not slam_xy or not truth_xy:
        return {"pose_error_max_m": math.nan, "pose_error_median_m": math.nan, "pose_error_final_m": math.nan}
    sp = np.asarray(slam_xy, dtype=np.float64)
    tp = np.asarray([t[:3] for t in truth_xy], dtype=np.float64)
    c, s = math.cos(start[2]), math.sin(start[2])
    x = start[0] + c * sp[:, 1] - s * sp[:, 2]
    y = start[1] + s * sp[:, 1] + c * sp[:, 2]
    tx = np.interp(sp[:, 0], tp[:, 0], tp[:, 1])
    ty = np.interp(sp[:, 0], tp[:, 0], tp[:, 2])
    e = np.hypot(x - tx, y - ty)
    return {"pose_error_max_m": float(e.max()), "pose_error_median_m": float(np.median(e)), "pose_error_final_m": float(e[-1])}


def _scan_matcher_health(daemon) -> dict[str, Any]:
    """The scan matcher's health counters (lost scans, loops found, ...), or {} without one."""
    runner = daemon.runners.get("scan_matcher")
    instance = getattr(runner, "instance", None)
    return dict(instance.health.counters) if instance is not None else {}


def is_seed_room(map_file: str) -> bool:
    """Whether ``map_file`` is the shipped seed room (its fixed route fits no other map)."""
    return os.path.realpath(resolve(map_file)) == os.path.realpath(resolve("etc/maps/seed_room.yaml"))


def mapping_main(config: AmrdConfig, name: str, out_dir: str | None = None, log_level: str = "warning", *,
                 route_length_m: float | None = None, route_seed: int | None = None) -> int:
    """``amrd sim --mapping`` / ``amrd experiment mapping``: run, print the figures; exit status 0
    when at least 90 % of the true occupied cells (on a planned tour: of those seen from its
    path) were mapped (issue 7), 1 otherwise, 2 on error. On the seed room the route is its fixed
    loop; on any other map a tour planned on it (``route_length_m``, ``route_seed``)."""
    configure_logging(log_level, "auto", stream=sys.stderr)
    seed_room = config.sim is None or is_seed_room(config.sim.map_file)
    defaults = MappingOptions()
    opts = MappingOptions(out=out_dir or config.slam.map_dir, name=name, seed=config.sim.seed if config.sim else 1,
                          time_scale=config.sim.time_scale if config.sim else 1.0,
                          route=SEED_ROOM_ROUTE if seed_room and route_length_m is None else None,
                          route_length_m=defaults.route_length_m if route_length_m is None else route_length_m,
                          route_seed=defaults.route_seed if route_seed is None else route_seed)
    if opts.route is None:
        opts.turn_in_place_rad = PLANNED_TURN_IN_PLACE_RAD
        opts.max_speed_mps = PLANNED_MAX_SPEED_MPS
    try:
        res = asyncio.run(run_mapping(config, opts, progress=lambda s: print(s, file=sys.stderr, flush=True)))
    except ExperimentError as exc:
        print(f"mapping: {exc}", file=sys.stderr)
        return 2
    recall = res["recall"] if opts.route is not None else res["seen_recall"]
    print(f"map saved: {res['yaml']}")
    print(f"route: {res['route_m']:.0f} m, {res['route_points']} waypoints, {res['sim_s']:.0f} sim s")
    print(f"match with the true map: {res['recall']:.1%} of the true occupied cells have a built occupied cell "
          f"within 1 cell, {res['seen_recall']:.1%} of those the laser could see from the path "
          f"(precision {res['precision']:.1%}); collisions: {res['collisions']}")
    return 0 if recall >= 0.9 and res["collisions"] == 0 else 1
