"""``amrctl``: talk to a running amrd (built on ``amrd.client``).

    amrctl [--connect ENDPOINT] [--robot ID] status
    amrctl tap KEYEXPR [--count N] [--duration S]   one line per message, decoded, with rates
    amrctl topics [--window S]       key, type, rate, publishers      amrctl call SERVICE [JSON]
    amrctl goal X Y [THETA] [--no-wait]   follows the goal: progress lines, exit 0 succeeded, 1 + reason
    amrctl cancel          amrctl pose
    amrctl pose set X Y THETA [--std XY THETA]                        amrctl localize --global
    amrctl map save NAME | load NAME | list                           amrctl teleop
    amrctl --print-completion bash|zsh|tcsh                           (shell completion, shtab)

Exit codes: see ``EXIT_CODES`` (printed by ``--help``). When the daemon is down, amrctl says so
at once (``--retries N`` waits for it).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import difflib
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from amrd.bus import BusError, BusTimeout, NotConnected
from amrd.cli.client_args import add_client_arguments
from amrd.cli.tool_config import add_config_argument, tool_config
from amrd.client import GoalFailed, GoalRefused, RequestFailed, RobotClient
from amrd.messages import DecodeError, Message, decode_any

# --- tap formatting ----------------------------------------------------------------------

_MAX_INLINE_ITEMS = 6


def summarize(value: Any) -> Any:
    """A compact, JSON-able view of a message field: small arrays inline, big ones summarised."""
    if isinstance(value, np.ndarray):
        if value.size <= _MAX_INLINE_ITEMS:
            return np.round(value, 4).tolist() if value.dtype.kind == "f" else value.tolist()
        out: dict[str, Any] = {"shape": list(value.shape), "dtype": value.dtype.name}
        if value.size and value.dtype.kind in "fiu":
            out["min"] = round(float(np.min(value)), 4)
            out["max"] = round(float(np.max(value)), 4)
        return out
    if isinstance(value, Message):
        return {f.name: summarize(getattr(value, f.name)) for f in value._fields}
    if isinstance(value, float):
        return round(value, 4) if math.isfinite(value) else str(value)
    if isinstance(value, dict):
        return {str(k): summarize(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        if len(value) > _MAX_INLINE_ITEMS:
            return f"[{len(value)} items]"
        return [summarize(v) for v in value]
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    return value


def format_message(topic: str, msg: Message, rate_hz: float | None) -> str:
    fields = {f.name: summarize(getattr(msg, f.name)) for f in msg._fields}
    rate = f"{rate_hz:6.1f} Hz" if rate_hz is not None else "    -- Hz"
    return f"{topic:<24} {rate}  {msg._schema}  {json.dumps(fields, separators=(',', ':'), default=str)}"


class RateMeter:
    """Per-topic message rate over a sliding window of the last ``window_s`` seconds."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: dict[str, collections.deque[float]] = {}

    def tick(self, topic: str, now: float) -> float | None:
        q = self._times.setdefault(topic, collections.deque())
        q.append(now)
        while q and now - q[0] > self.window_s:
            q.popleft()
        if len(q) < 2 or q[-1] <= q[0]:
            return None
        return (len(q) - 1) / (q[-1] - q[0])


# --- teleop ------------------------------------------------------------------------------

# Seed §3.1.1: the keyboard sends linear and angular commands of -1, 0 or +1. A key steps the
# command towards its direction (pressing "back" while going forward stops first), like a
# throttle with three notches; space stops both at once.
KEYS = {
    "w": (1, 0), "\x1b[A": (1, 0),     # forward / up arrow
    "s": (-1, 0), "\x1b[B": (-1, 0),   # backward / down arrow
    "a": (0, 1), "\x1b[D": (0, 1),     # turn left (counter-clockwise) / left arrow
    "d": (0, -1), "\x1b[C": (0, -1),   # turn right / right arrow
}


def apply_key(state: tuple[int, int], key: str) -> tuple[int, int] | None:
    """New (linear, angular) after ``key``; None for quit; unchanged for unknown keys."""
    if key in ("q", "\x03", "\x04"):
        return None
    if key == " ":
        return (0, 0)
    step = KEYS.get(key)
    if step is None:
        return state
    lin = max(-1, min(1, state[0] + step[0]))
    ang = max(-1, min(1, state[1] + step[1]))
    return (lin, ang)


def split_keys(data: str) -> list[str]:
    """Split terminal input into keys (arrow keys are 3-byte escape sequences)."""
    keys, i = [], 0
    while i < len(data):
        if data.startswith("\x1b[", i) and i + 2 < len(data):
            keys.append(data[i:i + 3])
            i += 3
        else:
            keys.append(data[i])
            i += 1
    return keys


# --- commands ----------------------------------------------------------------------------

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NOT_RUNNING, EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 0, 1, 2, 3, 130, 141
EXIT_CODES = f"""exit codes:
  {EXIT_OK}    done
  {EXIT_FAILED}    refused, timed out, no daemon at the endpoint, fewer messages than --count (the reason on stderr)
  {EXIT_USAGE}    bad command line (or a JSON request that is not an object)
  {EXIT_NOT_RUNNING}    status --check: a service is failed, restarting or starting
  {EXIT_INTERRUPTED}  interrupted (Ctrl-C)
  {EXIT_BROKEN_PIPE}  the reader of stdout went away (amrctl tap ... | head)"""

async def _connect(args: argparse.Namespace) -> RobotClient:
    client = RobotClient(args.connect, args.robot, key_prefix=args.prefix, timeout=args.timeout,
                         cert_file=args.cert, key_file=args.key, ca_file=args.ca)
    attempts = 1 + max(0, args.retries)
    for i in range(attempts):
        try:
            return await client.connect()
        except NotConnected as exc:
            if i + 1 >= attempts:
                raise
            print(f"amrctl: {exc}; retrying in {args.retry_delay:g} s ({i + 1}/{attempts - 1})", file=sys.stderr)
            await asyncio.sleep(args.retry_delay)
    raise AssertionError("unreachable")  # pragma: no cover


def _queries_help() -> str:
    """The daemon's queryables and their request fields (``amrd.messages.queries.QUERIES``)."""
    from amrd.messages import QUERIES

    lines = ["the daemon's services and their request fields (? optional):"]
    for topic, (request, _reply) in QUERIES.items():
        fields = ", ".join(f.name + ("?" if f.has_default else "") for f in request._fields) or "(none)"
        lines.append(f"  {topic:<26} {fields}")
    return "\n".join(lines)


def reply_map(reply: Message) -> dict[str, Any]:
    """A typed reply as the map it came as (``ok`` and its fields), for printing as JSON."""
    fields = reply.to_dict()
    fields.pop("schema", None)
    return {"ok": True, **fields}


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=str))


def _status_table(reply: dict[str, Any]) -> str:
    lines = [f"robot {reply.get('robot_id')}  daemon {reply.get('state')}  pid {reply.get('pid')}  up {reply.get('uptime_s', 0):.1f} s"]
    lines.append(f"{'service':<14} {'state':<11} {'restarts':>8}  reason")
    for name, h in (reply.get("services") or {}).items():
        lines.append(f"{name:<14} {h.get('state', '?'):<11} {h.get('restarts', 0):>8}  {status_reason(h)}")
    return "\n".join(lines)


def status_reason(health: dict[str, Any]) -> str:
    """Why a service is in its state: a degraded one says why it degraded (the counter the
    service set), a crashed or failed one its last error; a running one its last error, if any."""
    counters = health.get("counters") or {}
    degraded = counters.get("degraded_reason") or ""
    error = health.get("last_error") or ""
    if health.get("state") == "degraded" and degraded:
        return str(degraded) if not error or error == degraded else f"{degraded} (last error: {error})"
    return str(error or degraded)


HEALTHY_STATES = ("running", "degraded", "stopped")


async def cmd_status(client: RobotClient, args: argparse.Namespace) -> int:
    reply = reply_map(await client.status(args.service))
    if args.json:
        _print_json(reply)
    else:
        print(_status_table(reply))
    if args.check:
        bad = [f"{n} {h.get('state')}" for n, h in (reply.get("services") or {}).items() if h.get("state") not in HEALTHY_STATES]
        if bad:
            print(f"amrctl: not running: {', '.join(bad)}", file=sys.stderr)
            return 3
    return 0


async def cmd_goal(client: RobotClient, args: argparse.Namespace) -> int:
    """Send the goal and follow it: a progress line on each state change and every
    ``--progress`` s, exit 0 when it succeeded, 1 with the reason otherwise. ``--no-wait``: print
    the navigator's reply and return at once."""
    if args.no_wait:
        reply = reply_map(await client.set_goal(args.x, args.y, args.theta))
        print(json.dumps(reply, default=str))
        return 0
    last: dict[str, Any] = {"state": "", "t": -math.inf}

    def progress(fb) -> None:
        now = time.monotonic()
        if fb.state == last["state"] and now - last["t"] < args.progress:
            return
        last["state"], last["t"] = fb.state, now
        extra = f", replans {fb.replans}" if fb.replans else ""
        extra += f", blocked {fb.blocked_s:.1f} s" if fb.blocked_s > 0 else ""
        print(f"goal {fb.goal_id}: {fb.state:<10} {fb.distance_left_m:6.2f} m left  {fb.elapsed_s:6.1f} s{extra}", flush=True)

    try:
        done = await client.navigate(args.x, args.y, args.theta, timeout=args.wait_timeout, on_feedback=progress)
    except GoalFailed as exc:
        print(f"amrctl: {exc}", file=sys.stderr)
        return 1
    except BusTimeout as exc:
        print(f"amrctl: {exc} (still running: amrctl cancel stops it)", file=sys.stderr)
        return 1
    print(f"goal {done.goal_id}: succeeded after {done.elapsed_s:.1f} s" + (f" ({done.replans} replans)" if done.replans else ""))
    return 0


async def cmd_cancel(client: RobotClient, args: argparse.Namespace) -> int:
    print(json.dumps(reply_map(await client.cancel_goal()), default=str))
    return 0


async def cmd_pose(client: RobotClient, args: argparse.Namespace) -> int:
    if getattr(args, "pose_action", None) == "set":
        std_xy, std_theta = args.std if args.std is not None else (None, None)
        reply = reply_map(await client.set_initial_pose(args.x, args.y, args.theta, std_xy_m=std_xy, std_theta_rad=std_theta))
        print(json.dumps(reply, default=str))
        return EXIT_OK
    p = await client.pose(timeout=args.timeout)
    std = [math.sqrt(max(0.0, float(p.covariance[i, i]))) for i in range(3)]
    print(f"x={p.x:.3f} m  y={p.y:.3f} m  theta={p.theta:.3f} rad  ({p.frame_id}, stamp {p.stamp:.3f})  "
          f"std x={std[0]:.3f} y={std[1]:.3f} theta={std[2]:.3f}")
    return 0


async def cmd_map(client: RobotClient, args: argparse.Namespace) -> int:
    if args.map_action == "save":
        print(json.dumps(reply_map(await client.save_map(args.name)), default=str))
    elif args.map_action == "load":
        print(json.dumps(reply_map(await client.load_map(args.name)), default=str))
    else:
        reply = reply_map(await client.list_maps())
        if args.json:
            _print_json(reply)
        else:
            for m in reply.get("maps") or []:
                mark = "*" if m.get("name") == reply.get("current") else " "
                print(f"{mark} {m.get('name', '?'):<24} {m.get('file', '')}")
            if not any(m.get("name") == reply.get("current") for m in reply.get("maps") or []):
                print(f"* {reply.get('current')!s:<24} {reply.get('current_file', '')}  (loaded by path)")
    return EXIT_OK


async def cmd_localize(client: RobotClient, args: argparse.Namespace) -> int:
    print(json.dumps(reply_map(await client.global_localization()), default=str))
    return EXIT_OK


async def cmd_topics(client: RobotClient, args: argparse.Namespace) -> int:
    infos = await client.topics(args.window, args.pattern)
    if args.json:
        print(json.dumps([vars(i) if not hasattr(i, "__dataclass_fields__") else
                          {k: getattr(i, k) for k in i.__dataclass_fields__} for i in infos]))
        return EXIT_OK
    width = max([len("topic")] + [len(i.topic) for i in infos])
    print(f"{'topic':<{width}}  {'type':<24} {'rate':>9}  publishers")
    for i in infos:
        rate = f"{i.rate_hz:6.1f} Hz" if i.messages else "  silent "
        print(f"{i.topic:<{width}}  {i.type or '-':<24} {rate:>9}  {i.publishers}")
    print(f"(rates measured over {args.window:g} s; publishers: amrd sessions that declared one, a plain zenoh "
          "program is seen but not counted)", file=sys.stderr)
    return EXIT_OK


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>"
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


async def cmd_call(client: RobotClient, args: argparse.Namespace) -> int:
    print(json.dumps(_jsonable(await client.call(args.service, args.request)), indent=2, default=str))
    return EXIT_OK


def parse_request(text: str | None) -> dict[str, Any] | None:
    """The JSON request of ``amrctl call``: an object, or ValueError saying what is wrong."""
    if text is None:
        return None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"the request is not JSON ({exc.msg} at column {exc.colno}): {text!r}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"the request must be a JSON object like '{{\"op\": \"status\"}}', got {type(obj).__name__}")
    return obj


async def cmd_tap(client: RobotClient, args: argparse.Namespace) -> int:
    sub = client.subscription(args.keyexpr, None, maxsize=256)  # raw: decode here, show bad payloads too
    rates = RateMeter()
    n = 0
    loop = asyncio.get_running_loop()
    t_end = loop.time() + args.duration if args.duration else None
    t_warn: float | None = loop.time() + TAP_SILENCE_WARNING_S
    try:
        while args.count is None or n < args.count:
            remaining = None if t_end is None else t_end - loop.time()
            if remaining is not None and remaining <= 0:
                break
            wait = remaining
            if t_warn is not None:
                wait = max(0.0, t_warn - loop.time()) if wait is None else min(wait, max(0.0, t_warn - loop.time()))
            try:
                topic, payload = await sub.get_item(timeout=wait)
            except TimeoutError:
                if t_warn is not None and loop.time() >= t_warn:
                    t_warn = None
                    print(await silence_warning(client, args.keyexpr), file=sys.stderr, flush=True)
                    continue
                break
            t_warn = None
            rate = rates.tick(topic, time.monotonic())
            try:
                msg = decode_any(payload)
            except DecodeError as exc:
                print(f"{topic:<24} {'':>9}  MALFORMED ({len(payload)} bytes): {exc}", flush=True)
            else:
                if args.json:
                    fields = {f.name: summarize(getattr(msg, f.name)) for f in msg._fields}
                    print(json.dumps({"topic": topic, "rate_hz": None if rate is None else round(rate, 2),
                                      "schema": msg._schema, "fields": fields}, default=str), flush=True)
                else:
                    print(format_message(topic, msg, rate), flush=True)
            n += 1
    finally:
        sub.close()
        if sub.drops:
            print(f"amrctl: {sub.drops} messages dropped (printing was slower than the topic)", file=sys.stderr)
    if args.count is not None and n < args.count:
        print(f"amrctl: got {n} of {args.count} messages on {args.keyexpr!r}", file=sys.stderr)
        return 1
    return 0


TAP_SILENCE_WARNING_S = 2.0


async def silence_warning(client: RobotClient, keyexpr: str) -> str:
    """What to tell the operator when nothing came on ``keyexpr`` for a while: a typo (no
    publisher declares it: the topics that exist), or a declared publisher that is silent."""
    try:
        declared = await client.publishers(keyexpr)
        every = await client.publishers("**")
    except BusError as exc:
        return f"amrctl: nothing on {keyexpr!r} for {TAP_SILENCE_WARNING_S:g} s (cannot ask who publishes: {exc})"
    if declared:
        names = ", ".join(f"{t} ({n})" for t, n in sorted(declared.items()))
        return (f"amrctl: nothing on {keyexpr!r} for {TAP_SILENCE_WARNING_S:g} s, though declared by: {names} "
                "(publishing only on change, or stalled: see amrctl status); still listening")
    close = difflib.get_close_matches(keyexpr, list(every), n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    known = ", ".join(sorted(every)[:40]) or "none (is the daemon running, and does its bus.access allow liveliness?)"
    return (f"amrctl: nothing on {keyexpr!r} for {TAP_SILENCE_WARNING_S:g} s and no publisher declares it{hint} "
            f"Topics published now: {known}; still listening")


async def cmd_teleop(client: RobotClient, args: argparse.Namespace) -> int:
    if not sys.stdin.isatty():
        print("amrctl: teleop reads single key presses: run it in a terminal", file=sys.stderr)
        return 2
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()
    keys: asyncio.Queue[str] = asyncio.Queue()

    def on_input() -> None:
        data = os.read(fd, 64).decode(errors="ignore")
        for k in split_keys(data):
            keys.put_nowait(k)

    state: tuple[int, int] | None = (0, 0)
    print("teleop: w/s or up/down = linear, a/d or left/right = turn, space = stop, q = quit\r")
    tty.setcbreak(fd)
    loop.add_reader(fd, on_input)
    try:
        period = 1.0 / args.rate
        while state is not None:
            # Re-send the current command at a fixed rate: a lost sample must not leave the
            # robot on an old command, and the MCU side can time out a silent keyboard.
            client.send_keyboard(*state)
            try:
                key = await asyncio.wait_for(keys.get(), period)
            except TimeoutError:
                continue
            new = apply_key(state, key)
            if new != state and new is not None:
                print(f"\rlinear {new[0]:+d}  angular {new[1]:+d}   ", end="", flush=True)
            state = new
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        client.send_keyboard(0, 0)
        print("\nteleop: stopped")
    return 0


async def cmd_snapshot(client: RobotClient, args: argparse.Namespace) -> int:
    """map, scan, pose, path and particles in one PNG (amrd.record.snapshot)."""
    try:
        from amrd.record.snapshot import collect, render
    except ImportError as exc:  # matplotlib is the 'report' extra
        print(f"amrctl snapshot: needs matplotlib ({exc}): pip install 'amrd[report]'", file=sys.stderr)
        return 1
    from amrd.fsutil import atomic_write_bytes

    cfg = tool_config(args.config, "amrctl snapshot")
    if cfg is None:
        return EXIT_USAGE
    robot = cfg.robot

    msgs = await collect(client.bus, wait_s=args.wait)
    if "map" not in msgs and "pose" not in msgs:
        print(f"amrctl snapshot: no map and no pose within {args.wait:g} s (is a map server and amcl running?)", file=sys.stderr)
        return 1
    fp, laser = robot.footprint, robot.laser
    png = render(msgs, footprint=(fp.front_m, fp.rear_m, fp.half_width_m), laser_mount=(laser.x_m, laser.y_m, laser.theta_rad),
                 title=f"{args.robot}: " + ", ".join(sorted(msgs)))
    atomic_write_bytes(args.out, png)
    print(f"{args.out}: {', '.join(sorted(msgs))}")
    return 0


COMMANDS = {"status": cmd_status, "goal": cmd_goal, "cancel": cmd_cancel, "pose": cmd_pose,
            "tap": cmd_tap, "map": cmd_map, "teleop": cmd_teleop, "localize": cmd_localize, "topics": cmd_topics,
            "call": cmd_call, "snapshot": cmd_snapshot}


class PrintCompletion(argparse.Action):
    """``--print-completion SHELL``: shtab's script for this parser (imported only then: amrctl
    starts for every command, completion is asked for once)."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        import shtab

        print(shtab.complete(parser, shell=values))
        parser.exit(0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amrctl", description="talk to a running amrd over zenoh",
                                epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--print-completion", choices=["bash", "zsh", "tcsh"], action=PrintCompletion, metavar="SHELL",
                   help="print a shell completion script (bash, zsh, tcsh) and exit, "
                        "e.g. amrctl --print-completion bash > /etc/bash_completion.d/amrctl")
    add_client_arguments(p)
    p.add_argument("--timeout", type=float, default=2.0, help="request timeout (s)")
    p.add_argument("--retries", type=int, default=0, help="connection retries when the daemon is down (default 0: say so at once)")
    p.add_argument("--zenoh-log", choices=["error", "warn", "info", "debug", "trace"], default=None, metavar="LEVEL",
                   help="show zenoh's own log on stderr at LEVEL (error, warn, info, debug, trace); quiet by default")
    p.add_argument("--retry-delay", type=float, default=1.0, help="seconds between connection retries")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    s = sub.add_parser("status", help="every service's state, restarts and last error")
    s.add_argument("--service", help="only this service")
    s.add_argument("--json", action="store_true", help="the full reply with counters, as JSON")
    s.add_argument("--check", action="store_true", help="exit 3 when a service is failed, restarting or starting (monitoring)")
    s = sub.add_parser("tap", help="print live messages on KEYEXPR (e.g. scan, 'health/*', '**')")
    s.add_argument("keyexpr")
    s.add_argument("--count", "-n", type=int, default=None, help="exit after N messages (exit 1 if fewer arrive)")
    s.add_argument("--duration", "-t", type=float, default=None, help="exit after S seconds")
    s.add_argument("--json", action="store_true", help="one JSON object per line: topic, rate_hz, schema, fields")
    s = sub.add_parser("goal", help="drive to X Y [THETA] in the map frame (m, m, rad), following the progress; "
                                    "exit 0 on success, 1 with the reason")
    s.add_argument("x", type=float)
    s.add_argument("y", type=float)
    s.add_argument("theta", type=float, nargs="?", default=None)
    s.add_argument("--no-wait", action="store_true", help="print the navigator's reply and return at once")
    s.add_argument("--progress", type=float, default=2.0, metavar="S", help="a progress line at least every S s (default 2)")
    s.add_argument("--wait-timeout", type=float, default=None, metavar="S",
                   help="give up waiting after S s (exit 1; the goal keeps going)")
    sub.add_parser("cancel", help="cancel the current goal")
    s = sub.add_parser("pose", help="print the current pose in the map frame; 'pose set X Y THETA' tells AMCL where the robot is")
    ps = s.add_subparsers(dest="pose_action", metavar="ACTION")
    t = ps.add_parser("set", help="AMCL initial pose (RViz's 2D Pose Estimate) in the map frame (m, m, rad)")
    t.add_argument("x", type=float)
    t.add_argument("y", type=float)
    t.add_argument("theta", type=float)
    t.add_argument("--std", type=float, nargs=2, metavar=("XY", "THETA"),
                   help="standard deviations of the guess (m, rad; default: the daemon's amcl.initial_pose)")
    s = sub.add_parser("localize", help="'localize --global': AMCL forgets its pose and searches the whole map")
    s.add_argument("--global", dest="global_", action="store_true", required=True,
                   help="spread the particles over the whole free map (the robot does not know where it is)")
    s = sub.add_parser("map", help="map save NAME (mapping mode) | map load NAME | map list")
    ms = s.add_subparsers(dest="map_action", metavar="ACTION", required=True)
    t = ms.add_parser("save", help="the scan matcher writes NAME.pgm/NAME.yaml (slam.mode: mapping)")
    t.add_argument("name")
    t = ms.add_parser("load", help="the map server switches to map NAME (one of amrctl map list)")
    t.add_argument("name")
    t = ms.add_parser("list", help="the maps the map server can load by name (* the current one)")
    t.add_argument("--json", action="store_true", help="the reply as JSON")
    s = sub.add_parser("topics", help="every topic: type, rate, publisher count")
    s.add_argument("pattern", nargs="?", default="**", help="only topics matching this key expression (default **)")
    s.add_argument("--window", "-w", type=float, default=2.0, help="seconds to measure the rates over (default 2)")
    s.add_argument("--json", action="store_true", help="a JSON list of {topic, type, rate_hz, messages, publishers}")
    s = sub.add_parser("call", help="send a request to any service (queryable) and print its reply, as ros2 service call",
                       epilog=_queries_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    s.add_argument("service", help="the queryable's topic, e.g. status, goal, cmd/stop, map/list")
    s.add_argument("request", nargs="?", default=None, help="the request, a JSON object (default {}), e.g. '{\"op\": \"status\"}'")
    s = sub.add_parser("snapshot", help="draw the map, scan, pose, path and particles into OUT.png (matplotlib)")
    s.add_argument("out", metavar="OUT.png")
    s.add_argument("--wait", type=float, default=3.0, help="seconds to gather the newest messages (default 3)")
    add_config_argument(s, "the footprint and the laser mount")
    s = sub.add_parser("teleop", help="drive with the keyboard (publishes cmd/keyboard: the arbiter's teleop input, judged by the collision monitor)")
    s.add_argument("--rate", type=float, default=10.0, help="command re-send rate (Hz)")
    return p


async def run_command(args: argparse.Namespace) -> int:
    """Run one parsed command; errors become one line on stderr and exit code 1."""
    if args.command == "call":
        try:
            args.request = parse_request(args.request)
        except ValueError as exc:
            print(f"amrctl call: {exc}", file=sys.stderr)
            return EXIT_USAGE
    try:
        client = await _connect(args)
        try:
            return await COMMANDS[args.command](client, args)
        finally:
            await client.close()
    except GoalRefused as exc:
        print(f"amrctl: goal refused: {exc.refusal.error} ({_why(exc)})", file=sys.stderr)
    except RequestFailed as exc:
        print(f"amrctl: refused: {exc} ({_why(exc)})", file=sys.stderr)
    except BusTimeout as exc:
        print(f"amrctl: timed out: {exc}", file=sys.stderr)
    except (BusError, ValueError) as exc:  # NotConnected included: the text says what to check
        print(f"amrctl: {exc}", file=sys.stderr)
    return 1


def _why(exc: RequestFailed) -> str:
    """A refusal's reason word, and the request field it names."""
    return f"reason: {exc.reason}" if exc.field is None else f"reason: {exc.reason}, field: {exc.field}"


def quiet_zenoh_logs(level: str | None) -> None:
    """zenoh's own (Rust) log reaches stderr only when asked (``--zenoh-log LEVEL``): an operator
    reads amrctl's one-line errors, not the transport's retries."""
    import logging

    if level is None:
        logging.getLogger("zenoh").setLevel(logging.CRITICAL + 1)
        return
    import zenoh

    zenoh.init_log_from_env_or(level)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.timeout > 0:
        print("amrctl: --timeout must be > 0", file=sys.stderr)
        return EXIT_USAGE
    if args.command == "topics" and not args.window > 0:
        print("amrctl topics: --window must be > 0", file=sys.stderr)
        return EXIT_USAGE
    quiet_zenoh_logs(args.zenoh_log)
    try:
        return asyncio.run(run_command(args))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return stdout_gone()


def stdout_gone() -> int:
    """The reader of stdout went away (``| head``): end quietly, as a Unix tool does on SIGPIPE.
    stdout is pointed at /dev/null so that the interpreter's final flush does not raise again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EXIT_BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
