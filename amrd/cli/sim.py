"""``amrd sim``: the daemon in the embedded simulated world, in one process.

The simulation replaces only the hardware: ``SimWorld`` builds the true map, the robot physics,
the RPLIDAR emulator and the MCU emulator on the simulated I2C bus; ``prepare`` points the
config's drivers at them; then the daemon (``amrd.daemon.Daemon``) runs the services of the sim
config -- ``sim_world`` first, then the same drivers and algorithms as on the robot.

Without ``--goal`` it runs until Ctrl-C (drive it with ``amrctl goal X Y`` or ``amrctl teleop``).
With ``--goal X Y [THETA]`` it drives there with ``amrd.simulation.drive_to_goal`` (waits until
AMCL is localized, sends the goal to the navigator, follows ``nav/status``), prints progress
(state, distance left, speed, localization error against the ground truth), and ends with a
one-paragraph result; ``--result-json OUT`` also writes the result as one JSON object
(``amrd.simulation.RESULT_FIELDS``: outcome, reason, reached, drive_time_s, path_length_m,
collisions, contacts_total, min_clearance_static_m, min_clearance_obstacles_m, replans, stops).
Exit status:

  0  succeeded with no collision against the robot
  1  navigation failed or was cancelled (the reason is printed)
  2  bad command line or configuration
  3  the goal was refused (the navigator's or planner's reason is printed)
  4  timeout (``--timeout`` sim seconds from the goal, or no localization in time)
  5  collision: the robot drove into something (also when the goal was then reached)
  130  interrupted (Ctrl-C)

Every duration here is on the daemon's Clock, so ``--time-scale 2`` runs the whole robot twice
as fast as real time where the machine keeps up.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import signal
import sys
import time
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
    parser.add_argument("--timeout", type=float, default=None, metavar="S",
                        help="give up this many sim seconds after the goal was accepted (default: 300, or the planned "
                             "path at 0.05 m/s when that is longer: a long trip on a big floor is not cut short; the "
                             "navigator's progress check fails a robot that stops getting nearer)")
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
    parser.add_argument("--result-json", metavar="OUT",
                        help="with --goal: write the result as one JSON object to OUT ('-': stdout, after the summary)")
    # mapping phase (seed §4.1), implemented in amrd.experiment.mapping (experiment engineer)
    parser.add_argument("--mapping", action="store_true",
                        help="mapping phase: drive a scripted route with the scan matcher in mapping mode, save the map "
                             "(--map-name, under slam.map_dir) and compare it with the true map")
    parser.add_argument("--map-name", default="built_seed_room", metavar="NAME", help="with --mapping: saved map name")
    parser.add_argument("--route-length", type=float, metavar="M",
                        help="with --mapping: length of the closed tour planned on the true map (m; default 250); the "
                             "seed room drives its fixed loop unless this is given, any other map (--map) a planned tour")
    parser.add_argument("--route-seed", type=int, metavar="N", help="with --mapping: seed of the planned tour's random points (default 2)")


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
    overrides: list[tuple[str, Any, str, Any]] = []  # (option, section, field, value)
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
    if args.result_json is not None and args.goal is None:
        return _fail("--result-json needs --goal")
    for opt in ("timeout", "localization_timeout"):
        if getattr(args, opt) is not None and not getattr(args, opt) > 0:
            return _fail(f"--{opt.replace('_', '-')} must be > 0, got {getattr(args, opt)}")
    try:
        config = build_config(args)
    except ConfigError as exc:
        print(f"amrd sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    _compile_first(config)
    if args.mapping:
        from ..experiment.mapping import mapping_main

        if args.route_length is not None and not (math.isfinite(args.route_length) and args.route_length > 0):
            return _fail(f"--route-length must be a length > 0 in metres, got {args.route_length}")
        return mapping_main(config, args.map_name, route_length_m=args.route_length, route_seed=args.route_seed)
    from ..log import configure_logging

    # stdout carries the progress and the result; logs go to stderr, and with --goal only
    # warnings and errors unless asked otherwise
    level = args.log_level or ("warning" if args.goal is not None else config.logging.level)
    configure_logging(level, config.logging.format, stream=sys.stderr)
    try:
        return asyncio.run(_main(config, args))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except (MapError, ValueError) as exc:
        return _fail(f"cannot build the simulated world: {exc}")


async def _main(config, args) -> int:
    from ..simulation import sim_daemon

    loop = asyncio.get_running_loop()
    interrupted = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, interrupted.set)
    try:
        async with sim_daemon(config) as run:
            world, clock = run.world, run.clock
            if not args.quiet:
                print(f"amrd sim: robot {config.robot_id} in {world.map_file.yaml_path} at "
                      f"({world.state.x:g}, {world.state.y:g}, {world.state.theta:g}), time scale {clock.scale:g}; "
                      f"bus {', '.join(config.bus.listen)}; LiDAR pty {world.lidar.path}, MCU UART pty {world.mcu.uart_path}"
                      + ("" if args.goal is not None else "; drive with `amrctl goal X Y` or `amrctl teleop`, Ctrl-C stops"),
                      flush=True)
            if args.goal is None:
                stop = asyncio.ensure_future(run.daemon.wait())
                intr = asyncio.ensure_future(interrupted.wait())
                await asyncio.wait({stop, intr}, return_when=asyncio.FIRST_COMPLETED)
                for f in (stop, intr):
                    f.cancel()
                return EXIT_INTERRUPTED if interrupted.is_set() else 0
            drive = asyncio.ensure_future(_drive(run, args))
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
            summary = result_paragraph(result, run, args.goal)
            doc = None
            if args.result_json is not None:
                from ..simulation import result_json

                doc = result_json(result, run, args.goal)
            print(summary, flush=True)
            if doc is not None:
                text = json.dumps(doc, allow_nan=False)
                if args.result_json == "-":
                    print(text, flush=True)
                else:
                    try:
                        await asyncio.to_thread(_write_text, args.result_json, text + "\n")
                    except OSError as exc:
                        print(f"amrd sim: cannot write --result-json {args.result_json}: {exc.strerror}", file=sys.stderr)
            return exit_code(result, run)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.remove_signal_handler(sig)


def _write_text(path: str, text: str) -> None:
    from ..fsutil import atomic_write_text

    atomic_write_text(path, text)


def exit_code(result, run) -> int:
    """0 only for a goal that succeeded with no collision against the robot."""
    if result.collision or run.collisions() > 0:
        return EXIT_COLLISION
    if result.refused:
        return EXIT_TIMEOUT if result.reason == "not_localized" else EXIT_REFUSED
    return {"succeeded": EXIT_REACHED, "timeout": EXIT_TIMEOUT}.get(result.outcome, EXIT_FAILED)


async def _drive(run, args):
    from ..simulation import drive_to_goal, loc_error_m

    quiet = args.quiet
    tty = sys.stdout.isatty()
    last_print = [-math.inf]
    goal = list(args.goal)

    def localized(pose, after_s):
        if not quiet:
            err = loc_error_m(pose, run.world)
            print(f"localized after {after_s:.1f} s (localization error {err:.3f} m); "
                  f"sending goal ({', '.join(f'{v:g}' for v in goal)})", flush=True)

    def progress(t, fb, res):
        if quiet or time.monotonic() - last_print[0] < (0.2 if tty else 1.0):
            return
        last_print[0] = time.monotonic()
        _, err, speed = res.samples[-1] if res.samples else (t, math.nan, 0.0)
        state = fb.state if fb is not None else "accepted"
        left = fb.distance_left_m if fb is not None else math.nan
        line = (f"t={t:6.1f} s  {state:<10}  distance left {left:5.2f} m  "
                f"speed {speed:4.2f} m/s  localization error {err * 100:5.1f} cm")
        print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)

    try:
        return await drive_to_goal(run, goal, timeout_s=args.timeout, localize_timeout_s=args.localization_timeout,
                                   progress=progress, on_localized=localized)
    finally:
        if not quiet and tty:
            print()


def result_paragraph(result, run, goal) -> str:
    world, clock, config = run.world, run.clock, run.config
    st = world.state
    err_goal = math.hypot(st.x - goal[0], st.y - goal[1])
    errs = [e for _, e, _ in result.samples if math.isfinite(e)]
    summary = world.summary()
    code = exit_code(result, run)
    head = {EXIT_REACHED: "Reached the goal", EXIT_FAILED: f"Navigation {result.outcome}", EXIT_REFUSED: "Goal refused",
            EXIT_TIMEOUT: "Timed out", EXIT_COLLISION: "Collision"}.get(code, "Ended")
    parts = [f"{head} ({', '.join(f'{v:g}' for v in goal)})"]
    if code != EXIT_REACHED:
        why = result.detail or result.reason
        if result.reason and result.detail and result.reason not in result.detail:
            why = f"{result.reason}: {result.detail}"
        if why:
            parts[0] += f": {why}"
    parts[0] += "."
    if result.goal_id is not None:
        parts.append(f"Drive time {result.drive_time_s:.1f} s (sim time, time scale {clock.scale:g}).")
        parts.append(f"Final true position ({st.x:.3f}, {st.y:.3f}), {err_goal:.3f} m from the goal "
                     f"(tracker threshold {config.tracker.threshold_m:g} m, goal tolerance {config.tracker.goal_tolerance_m:g} m).")
        planned = f", planned {result.planned_length_m:.2f} m" if result.planned_length_m is not None else ""
        parts.append(f"True path length {summary['distance_m']:.2f} m{planned}; replans {result.replans}, "
                     f"collision-monitor stops {result.stops}.")
        if errs:
            parts.append(f"Localization error mean {sum(errs) / len(errs) * 100:.1f} cm, max {max(errs) * 100:.1f} cm, "
                         f"final {errs[-1] * 100:.1f} cm.")
    clear = summary.get("min_clearance_static_m", summary.get("min_clearance_m", math.inf))
    parts.append(f"Collisions: {summary['collisions']}" +
                 (f", smallest clearance to an obstacle {clear:.3f} m." if math.isfinite(clear) else "."))
    return " ".join(parts)
