"""``amrctl``: talk to a running amrd (built on ``amrd.client``).

    amrctl [--connect ENDPOINT] [--robot ID] status
    amrctl tap KEYEXPR [--count N] [--duration S]   one line per message, decoded, with rates
    amrctl goal X Y [THETA]          amrctl cancel          amrctl pose
    amrctl map save NAME             amrctl teleop          (keyboard: wasd / arrows, space stops)

Exit codes: 0 done, 1 refused / timed out / unreachable (the error text is printed on stderr),
2 usage, 3 ``status --check`` found a service that is not running. When the daemon is down, amrctl says so and retries ``--retries`` times.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import math
import os
import sys
import time
from typing import Any, Sequence

import numpy as np

from amrd.bus import DEFAULT_ENDPOINT, BusError, BusTimeout, NotConnected
from amrd.client import GoalRefused, RequestFailed, RobotClient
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


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False, default=str))


def _status_table(reply: dict[str, Any]) -> str:
    lines = [f"robot {reply.get('robot_id')}  daemon {reply.get('state')}  pid {reply.get('pid')}  up {reply.get('uptime_s', 0):.1f} s"]
    lines.append(f"{'service':<14} {'state':<11} {'restarts':>8}  last error")
    for name, h in (reply.get("services") or {}).items():
        lines.append(f"{name:<14} {h.get('state', '?'):<11} {h.get('restarts', 0):>8}  {h.get('last_error', '')}")
    return "\n".join(lines)


HEALTHY_STATES = ("running", "degraded", "stopped")


async def cmd_status(client: RobotClient, args: argparse.Namespace) -> int:
    reply = await client.status(args.service)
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
    reply = await client.set_goal(args.x, args.y, args.theta)
    print(json.dumps(reply, default=str))
    return 0


async def cmd_cancel(client: RobotClient, args: argparse.Namespace) -> int:
    print(json.dumps(await client.cancel_goal(), default=str))
    return 0


async def cmd_pose(client: RobotClient, args: argparse.Namespace) -> int:
    p = await client.pose(timeout=args.timeout)
    std = [math.sqrt(max(0.0, float(p.covariance[i, i]))) for i in range(3)]
    print(f"x={p.x:.3f} m  y={p.y:.3f} m  theta={p.theta:.3f} rad  ({p.frame_id}, stamp {p.stamp:.3f})  "
          f"std x={std[0]:.3f} y={std[1]:.3f} theta={std[2]:.3f}")
    return 0


async def cmd_map_save(client: RobotClient, args: argparse.Namespace) -> int:
    print(json.dumps(await client.save_map(args.name), default=str))
    return 0


async def cmd_tap(client: RobotClient, args: argparse.Namespace) -> int:
    sub = client.subscription(args.keyexpr, None, maxsize=256)  # raw: decode here, show bad payloads too
    rates = RateMeter()
    n = 0
    loop = asyncio.get_running_loop()
    t_end = loop.time() + args.duration if args.duration else None
    try:
        while args.count is None or n < args.count:
            remaining = None if t_end is None else t_end - loop.time()
            if remaining is not None and remaining <= 0:
                break
            try:
                topic, payload = await sub.get_item(timeout=remaining)
            except asyncio.TimeoutError:
                break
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
            except asyncio.TimeoutError:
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


COMMANDS = {"status": cmd_status, "goal": cmd_goal, "cancel": cmd_cancel, "pose": cmd_pose,
            "tap": cmd_tap, "map": cmd_map_save, "teleop": cmd_teleop}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amrctl", description="talk to a running amrd over zenoh")
    p.add_argument("--connect", "-e", default=os.environ.get("AMRD_CONNECT", DEFAULT_ENDPOINT), metavar="ENDPOINT",
                   help=f"daemon endpoint (default $AMRD_CONNECT or {DEFAULT_ENDPOINT})")
    p.add_argument("--robot", "-r", default=os.environ.get("AMRD_ROBOT", "amr1"), metavar="ID", help="robot id (default amr1)")
    p.add_argument("--prefix", default="amr", help="key prefix (bus.key_prefix of the daemon)")
    p.add_argument("--timeout", type=float, default=2.0, help="request timeout (s)")
    p.add_argument("--cert", default=os.environ.get("AMRD_CERT"), metavar="FILE",
                   help="this client's certificate for a tls/ endpoint (amrd certs issue; default $AMRD_CERT)")
    p.add_argument("--key", default=os.environ.get("AMRD_KEY"), metavar="FILE", help="its private key (default $AMRD_KEY)")
    p.add_argument("--ca", default=os.environ.get("AMRD_CA"), metavar="FILE",
                   help="the CA that signed the robot's certificate (default $AMRD_CA)")
    p.add_argument("--retries", type=int, default=3, help="connection retries when the daemon is down")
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
    s = sub.add_parser("goal", help="send a goal X Y [THETA] in the map frame (m, m, rad)")
    s.add_argument("x", type=float)
    s.add_argument("y", type=float)
    s.add_argument("theta", type=float, nargs="?", default=None)
    sub.add_parser("cancel", help="cancel the current goal")
    sub.add_parser("pose", help="print the current pose in the map frame")
    s = sub.add_parser("map", help="map commands: 'map save NAME' (scan matcher in mapping mode)")
    s.add_argument("action", choices=["save"])
    s.add_argument("name")
    s = sub.add_parser("teleop", help="drive with the keyboard (publishes cmd/keyboard)")
    s.add_argument("--rate", type=float, default=10.0, help="command re-send rate (Hz)")
    return p


async def run_command(args: argparse.Namespace) -> int:
    """Run one parsed command; errors become one line on stderr and exit code 1."""
    try:
        client = await _connect(args)
        try:
            return await COMMANDS[args.command](client, args)
        finally:
            await client.close()
    except GoalRefused as exc:
        print(f"amrctl: goal refused: {exc.reply.get('error') or exc}", file=sys.stderr)
    except RequestFailed as exc:
        print(f"amrctl: refused: {exc}", file=sys.stderr)
    except BusTimeout as exc:
        print(f"amrctl: timed out: {exc}", file=sys.stderr)
    except (BusError, ValueError) as exc:  # NotConnected included: the text says what to check
        print(f"amrctl: {exc}", file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.timeout > 0:
        print("amrctl: --timeout must be > 0", file=sys.stderr)
        return 2
    try:
        return asyncio.run(run_command(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
