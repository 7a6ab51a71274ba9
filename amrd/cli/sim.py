"""``amrd sim``: the daemon in the embedded simulated world, in one process.

The simulation replaces only the hardware: ``SimWorld`` builds the true map, the robot physics,
the RPLIDAR emulator and the MCU emulator on the simulated I2C bus; ``prepare`` points the
config's drivers at them; then the daemon (``amrd.daemon.Daemon``) runs the services of the sim
config -- ``sim_world`` first, then the same drivers and algorithms as on the robot.

Without ``--goal`` it runs until Ctrl-C (drive it with ``amrctl goal X Y`` or ``amrctl teleop``).
With ``--goal X Y [THETA]`` it waits for localization (the AMCL pose's covariance), sends the
goal on the bus (query ``goal``), prints progress (distance left, speed, localization error
against the ground truth ``sim/truth``), and ends with a one-paragraph result. Exit status:

  0  reached (``nav/status`` reports ``reached``)
  1  navigation failed or was aborted (the reason is printed)
  2  bad command line or configuration
  3  the goal was refused (the planner's reason is printed)
  4  timeout (``--timeout`` sim seconds from the goal, or no localization in time)
  5  collision: the true footprint touched an obstacle
  130  interrupted (Ctrl-C)

Every duration here is on the daemon's Clock, so ``--time-scale 2`` runs the whole robot twice
as fast as real time where the machine keeps up.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import sys
import time
from dataclasses import dataclass, field
from typing import Any

EXIT_REACHED, EXIT_FAILED, EXIT_USAGE, EXIT_REFUSED, EXIT_TIMEOUT, EXIT_COLLISION, EXIT_INTERRUPTED = 0, 1, 2, 3, 4, 5, 130


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="etc/sim.yaml", help="sim config file (default: etc/sim.yaml)")
    parser.add_argument("--goal", nargs="+", type=float, metavar="V",
                        help="X Y [THETA]: drive to this goal in the map frame (m, m, rad) and exit")
    parser.add_argument("--scenario", metavar="FILE",
                        help="scenario YAML (`obstacles:` boxes, discs, people) added to the true world only, "
                             "after the config's sim.obstacles; see etc/scenarios/")
    parser.add_argument("--time-scale", type=float, help="sim seconds per wall second (default: sim.time_scale)")
    parser.add_argument("--map", dest="map_file", help="true world map (ROS map_server YAML); also the robot's map")
    parser.add_argument("--start", nargs=3, type=float, metavar=("X", "Y", "THETA"),
                        help="true start pose, also given to AMCL as its initial pose (default: sim.start)")
    parser.add_argument("--i2c-corruption", type=float, metavar="P", help="probability each I2C byte is corrupted")
    parser.add_argument("--uart-corruption", type=float, metavar="P", help="probability each UART byte is corrupted")
    parser.add_argument("--mcu-lag", type=float, metavar="S", help="MCU processing lag (s)")
    parser.add_argument("--timeout", type=float, default=300.0, metavar="S",
                        help="give up this many sim seconds after the goal was accepted (default 300)")
    parser.add_argument("--localization-timeout", type=float, default=60.0, metavar="S",
                        help="give up when not localized this many sim seconds after start (default 60)")
    parser.add_argument("--seed", type=int, help="seed of every noise source (default: sim.seed)")
    parser.add_argument("--listen", metavar="ENDPOINT", help="zenoh endpoint the daemon listens on (default: bus.listen)")
    parser.add_argument("--secure", metavar="DIR",
                        help="mutual TLS and access control from the certificate folder DIR (amrd certs init/issue): "
                             "the robot's certificate, the shipped roles, every client issued there; needs --listen tls/...")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"],
                        help="log level (default: logging.level, or warning with --goal); logs go to stderr")
    parser.add_argument("--quiet", action="store_true", help="no progress lines, only the result")
    # mapping phase (seed §4.1), implemented in amrd.experiment.mapping (experiment engineer)
    parser.add_argument("--mapping", action="store_true",
                        help="mapping phase: drive a scripted route with the scan matcher in mapping mode, save the map "
                             "(--map-name, under slam.map_dir) and compare it with the true map")
    parser.add_argument("--map-name", default="built_seed_room", metavar="NAME", help="with --mapping: saved map name")


@dataclass
class DriveResult:
    code: int
    reason: str = ""
    goal_id: int | None = None
    sim_time_s: float = 0.0
    planned_length_m: float | None = None
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # (t, loc error, speed)


def _fail(msg: str) -> int:
    print(f"amrd sim: {msg}", file=sys.stderr)
    return EXIT_USAGE


def build_config(args: argparse.Namespace):
    """The sim config with the command line's overrides applied (ConfigError / ValueError on bad
    values, each naming the option)."""
    from ..config import ConfigError, load_config
    from ..config.base import ValidationError, format_validation_error
    from ..sim.world import resolve_data_path

    config = load_config(resolve_data_path(args.config))
    if config.sim is None:
        raise ConfigError(args.config, ["sim: this is not a sim config (no 'sim' section); use etc/sim.yaml"])
    overrides: list[tuple[str, Any, Any, str]] = []
    if getattr(args, "scenario", None):
        from ..sim.obstacles import load_scenario

        loaded = load_scenario(resolve_data_path(args.scenario))  # ConfigError names file, entry, key
        overrides.append(("--scenario", config.sim, "obstacles", list(config.sim.obstacles) + loaded))
    if args.map_file is not None:
        path = resolve_data_path(args.map_file)
        overrides += [("--map", config.sim, "map_file", path), ("--map", config.map_server, "map_file", path)]
    if args.time_scale is not None:
        overrides.append(("--time-scale", config.sim, "time_scale", args.time_scale))
    if args.seed is not None:
        overrides.append(("--seed", config.sim, "seed", args.seed))
    if args.i2c_corruption is not None:
        overrides.append(("--i2c-corruption", config.sim.mcu, "i2c_corruption_prob", args.i2c_corruption))
    if args.uart_corruption is not None:
        overrides.append(("--uart-corruption", config.sim.mcu, "uart_corruption_prob", args.uart_corruption))
    if args.mcu_lag is not None:
        overrides.append(("--mcu-lag", config.sim.mcu, "cycle_lag_s", args.mcu_lag))
    if getattr(args, "secure", None) is not None:
        from ..security.pki import PkiError, secure_bus_settings

        if args.listen is None or not args.listen.startswith("tls/"):
            raise ConfigError("command line", ["--secure: give the TLS endpoint to listen on, e.g. --listen tls/0.0.0.0:7447"])
        try:
            tls, access = secure_bus_settings(args.secure)
        except (PkiError, ValidationError) as exc:
            lines = format_validation_error(exc) if isinstance(exc, ValidationError) else [str(exc)]
            raise ConfigError("command line", [f"--secure: {line}" for line in lines]) from None
        overrides += [("--secure", config.bus, "tls", tls), ("--secure", config.bus, "access", access)]
    if args.listen is not None:
        overrides.append(("--listen", config.bus, "listen", [args.listen]))
    if args.log_level is not None:
        overrides.append(("--log-level", config.logging, "level", args.log_level))
    if args.start is not None:
        x, y, th = args.start
        # the robot is told where it starts (amcl.initial_pose), as an operator would tell it
        overrides += [("--start", config.sim.start, "x_m", x), ("--start", config.sim.start, "y_m", y),
                      ("--start", config.sim.start, "theta_rad", th),
                      ("--start", config.amcl.initial_pose, "x_m", x), ("--start", config.amcl.initial_pose, "y_m", y),
                      ("--start", config.amcl.initial_pose, "theta_rad", th)]
    errors = []
    for option, section, name, value in overrides:
        try:
            setattr(section, name, value)
        except ValidationError as exc:
            errors += [f"{option}: {line.split(': ', 1)[-1]}" for line in format_validation_error(exc)]
    if errors:
        raise ConfigError("command line", errors)
    return config


def _say_stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _compile_first(config) -> None:
    """Compile (first run) or load every kernel the sim config's services use, before the daemon
    starts, so a cold cache is announced instead of minutes of silence."""
    from ..warmup import GROUPS, announce_first_run

    announce_first_run("amrd sim", GROUPS, _say_stderr)


def run(args: argparse.Namespace) -> int:
    from ..config import ConfigError
    from ..maps.io import MapError

    if args.goal is not None and len(args.goal) not in (2, 3):
        return _fail(f"--goal takes X Y [THETA], got {len(args.goal)} number(s)")
    if args.goal is not None and not all(math.isfinite(v) for v in args.goal):
        return _fail(f"--goal must be finite numbers, got {args.goal}")
    for opt in ("timeout", "localization_timeout"):
        if not getattr(args, opt) > 0:
            return _fail(f"--{opt.replace('_', '-')} must be > 0, got {getattr(args, opt)}")
    try:
        config = build_config(args)
    except ConfigError as exc:
        print(f"amrd sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    _compile_first(config)
    if args.mapping:
        from ..experiment.mapping import mapping_main

        return mapping_main(config, args.map_name)
    from ..clock import Clock
    from ..log import configure_logging
    from ..sim.world import SimWorld

    # stdout carries the progress and the result; logs go to stderr, and with --goal only
    # warnings and errors unless asked otherwise
    level = args.log_level or ("warning" if args.goal is not None else config.logging.level)
    configure_logging(level, config.logging.format, stream=sys.stderr)
    clock = Clock(config.sim.time_scale)
    try:
        world = SimWorld(config, clock)
    except (MapError, ValueError) as exc:
        return _fail(f"cannot build the simulated world: {exc}")
    try:
        extras = world.prepare(config)
        return asyncio.run(_main(config, clock, world, extras, args))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    finally:
        world.close()


async def _main(config, clock, world, extras, args) -> int:
    from ..daemon import Daemon

    daemon = Daemon(config, clock=clock, extras=extras)
    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, interrupted.set)
    try:
        await daemon.start()
        if not args.quiet:
            print(f"amrd sim: robot {config.robot_id} in {world.map_file.yaml_path} at "
                  f"({world.state.x:g}, {world.state.y:g}, {world.state.theta:g}), time scale {clock.scale:g}; "
                  f"bus {', '.join(config.bus.listen)}; LiDAR pty {world.lidar.path}, MCU UART pty {world.mcu.uart_path}"
                  + ("" if args.goal is not None else "; drive with `amrctl goal X Y` or `amrctl teleop`, Ctrl-C stops"),
                  flush=True)
        if args.goal is None:
            stop = asyncio.ensure_future(daemon.wait())
            intr = asyncio.ensure_future(interrupted.wait())
            await asyncio.wait({stop, intr}, return_when=asyncio.FIRST_COMPLETED)
            for f in (stop, intr):
                f.cancel()
            return EXIT_INTERRUPTED if interrupted.is_set() else 0
        drive = asyncio.ensure_future(drive_to_goal(daemon.bus, clock, world, args, daemon.health))
        intr = asyncio.ensure_future(interrupted.wait())
        await asyncio.wait({drive, intr}, return_when=asyncio.FIRST_COMPLETED)
        intr.cancel()
        if not drive.done():
            drive.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await drive
            print("amrd sim: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        result = drive.result()
        print(result_paragraph(result, world, clock, args.goal, config))
        return result.code
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)
        await daemon.stop()


def _position_std(pose) -> float:
    cov = pose.covariance
    return math.sqrt(max(0.0, float(cov[0, 0]) + float(cov[1, 1])))


def _failed_service(health) -> str | None:
    """'name: last error' of the first service the supervisor gave up on, if any."""
    if health is None:
        return None
    for name, h in health().items():
        if h.get("state") == "failed":
            return f"service {name} failed: {h.get('last_error') or 'no error text'}"
    return None


async def drive_to_goal(bus, clock, world, args, health=None) -> DriveResult:
    """Wait for localization, send the goal, follow ``nav/status`` until it ends. ``health`` is
    the daemon's ``health()`` (in process): a service the supervisor gave up on ends the drive."""
    from ..bus import BusError
    from ..messages.types import NavStatus, Pose

    goal = list(args.goal)
    quiet = args.quiet
    tty = sys.stdout.isatty()
    subs = []

    def sub(topic, typ, maxsize=4):
        s = bus.subscribe(topic, typ, maxsize=maxsize)
        subs.append(s)
        return s

    amcl_sub = sub("amcl/pose", Pose)
    pose_sub = sub("pose", Pose)
    status_sub = sub("nav/status", NavStatus, maxsize=32)
    follower: asyncio.Future | None = None
    try:
        # 1. localization: AMCL's estimate confident enough (its own covariance, not the truth)
        t_start = clock.now()
        limit = 0.25
        while True:
            p = amcl_sub.latest()
            if p is not None and _position_std(p) < limit:
                break
            if clock.now() - t_start > args.localization_timeout:
                why = "no AMCL pose" if p is None else f"AMCL position std {_position_std(p):.2f} m >= {limit} m"
                return DriveResult(EXIT_TIMEOUT, f"not localized after {args.localization_timeout:.0f} s ({why})")
            if world.physics.collision_events:
                return DriveResult(EXIT_COLLISION, "collision before the goal was sent")
            failed = _failed_service(health)
            if failed:
                return DriveResult(EXIT_FAILED, f"not localized: {failed}")
            await clock.sleep(0.1)
        if not quiet:
            err = _loc_error(pose_sub.latest() or p, world)
            print(f"localized after {clock.now() - t_start:.1f} s (localization error {err:.3f} m); "
                  f"sending goal ({', '.join(f'{v:g}' for v in goal)})", flush=True)
        # 2. the goal
        request: dict[str, Any] = {"op": "set", "x": goal[0], "y": goal[1]}
        if len(goal) == 3:
            request["theta"] = goal[2]
        try:
            reply = await bus.query("goal", request, timeout=10.0)
        except (BusError, TimeoutError) as exc:  # the bus names the timeout / missing queryable
            return DriveResult(EXIT_FAILED, f"goal query failed: {exc}")
        if not reply.get("ok"):
            return DriveResult(EXIT_REFUSED, f"goal refused: {reply.get('error', 'no reason given')}")
        goal_id = reply.get("goal_id")
        result = DriveResult(EXIT_TIMEOUT, goal_id=goal_id, planned_length_m=reply.get("path_length_m"))
        t_goal = clock.now()
        last_print = -math.inf
        nav = {"state": "active", "distance_left_m": math.hypot(goal[0] - world.state.x, goal[1] - world.state.y),
               "final": None}

        async def follow_status() -> None:  # every message, so a short-lived 'reached' is not missed
            async for st in status_sub:
                if goal_id is not None and st.goal_id != goal_id:
                    continue
                nav["state"], nav["distance_left_m"] = st.state, st.distance_left_m
                if st.state in ("reached", "failed", "aborted"):
                    nav["final"] = st
                    return

        follower = asyncio.ensure_future(follow_status())
        # 3. follow the navigation status
        while True:
            now = clock.now()
            result.sim_time_s = now - t_goal
            state, dist_left = nav["state"], nav["distance_left_m"]
            final = nav["final"]
            if final is not None:
                if final.state == "reached":
                    result.code, result.reason = EXIT_REACHED, "reached"
                else:
                    result.code, result.reason = EXIT_FAILED, f"navigation {final.state}: {final.reason or 'no reason given'}"
                return result
            if follower.done() and follower.exception() is not None:
                result.code, result.reason = EXIT_FAILED, f"nav/status subscription failed: {follower.exception()}"
                return result
            if world.physics.collision_events:
                ev = world.physics.last_collision
                result.code = EXIT_COLLISION
                result.reason = (f"collision at ({ev.x:.2f}, {ev.y:.2f}): the true footprint touched "
                                 f"{ev.obstacle_cells} obstacle cell(s)")
                return result
            failed = _failed_service(health)
            if failed:
                result.code, result.reason = EXIT_FAILED, failed
                return result
            if result.sim_time_s > args.timeout:
                result.code, result.reason = EXIT_TIMEOUT, f"timeout: not reached after {args.timeout:.0f} s ({dist_left:.2f} m left)"
                return result
            err = _loc_error(pose_sub.latest(), world)
            speed = abs(world.state.v)
            result.samples.append((result.sim_time_s, err, speed))
            if not quiet and time.monotonic() - last_print >= (0.2 if tty else 1.0):
                last_print = time.monotonic()
                line = (f"t={result.sim_time_s:6.1f} s  {state:<7}  distance left {dist_left:5.2f} m  "
                        f"speed {speed:4.2f} m/s  localization error {err * 100:5.1f} cm")
                print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            await clock.sleep(0.05)
    finally:
        if follower is not None:
            follower.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await follower
        if not quiet and tty:
            print()
        for s in subs:
            with contextlib.suppress(Exception):
                s.close()


def _loc_error(pose, world) -> float:
    """Distance between the robot's belief (``pose``, frame map) and the truth at its stamp."""
    if pose is None:
        return math.nan
    tx, ty, _ = world.pose_at(pose.stamp)
    return math.hypot(pose.x - tx, pose.y - ty)


def result_paragraph(result: DriveResult, world, clock, goal, config) -> str:
    st = world.state
    err_goal = math.hypot(st.x - goal[0], st.y - goal[1])
    errs = [e for _, e, _ in result.samples if math.isfinite(e)]
    summary = world.summary()
    head = {EXIT_REACHED: "Reached the goal", EXIT_FAILED: "Navigation failed", EXIT_REFUSED: "Goal refused",
            EXIT_TIMEOUT: "Timed out", EXIT_COLLISION: "Collision"}.get(result.code, "Ended")
    parts = [f"{head} ({', '.join(f'{v:g}' for v in goal)})"]
    if result.reason and result.code != EXIT_REACHED:
        parts[0] += f": {result.reason}"
    parts[0] += "."
    if result.goal_id is not None:
        parts.append(f"Drive time {result.sim_time_s:.1f} s (sim time, time scale {clock.scale:g}).")
        parts.append(f"Final true position ({st.x:.3f}, {st.y:.3f}), {err_goal:.3f} m from the goal "
                     f"(tracker threshold {config.tracker.threshold_m:g} m, goal tolerance {config.tracker.goal_tolerance_m:g} m).")
        planned = f", planned {result.planned_length_m:.2f} m" if result.planned_length_m is not None else ""
        parts.append(f"True path length {summary['distance_m']:.2f} m{planned}.")
        if errs:
            parts.append(f"Localization error mean {sum(errs) / len(errs) * 100:.1f} cm, max {max(errs) * 100:.1f} cm, "
                         f"final {errs[-1] * 100:.1f} cm.")
    clear = summary["min_clearance_m"]
    parts.append(f"Collisions: {summary['collisions']}" +
                 (f", smallest clearance to an obstacle {clear:.3f} m." if math.isfinite(clear) else "."))
    return " ".join(parts)
