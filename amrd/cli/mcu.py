"""``amrd mcu monitor --port P``: print the MCU's UART feedback (seed Table 3.2) live, one line per
frame, with the decoder's good/bad frame counters.

Example line::

    12:00:01.234  11 enable         lrb=1 prb=0                 good=120 bad=2

``--json`` prints one JSON object per frame instead. The monitor survives the adapter being
pulled (it says so and reopens the port); ``--count`` / ``--seconds`` end it, for scripts.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

from ..drivers.serial import SerialClosed, open_serial
from ..protocol.uart_frames import UartFrame, UartFrameDecoder


def _start_sequence(text: str) -> list[int]:
    try:
        b = bytes.fromhex(text.replace("0x", "").replace(",", " "))
    except ValueError:
        raise argparse.ArgumentTypeError(f"start sequence must be hex bytes like 'AA 55', got {text!r}") from None
    if not b:
        raise argparse.ArgumentTypeError("start sequence must have at least one byte")
    return list(b)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("monitor", help="print decoded UART feedback frames live")
    p.add_argument("--port", required=True, help="serial device of the MCU UART (or an emulator's pty)")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    p.add_argument("--checksum", action="store_true", help="frames carry the optional XOR checksum byte")
    p.add_argument("--start-sequence", type=_start_sequence, default=[0xAA, 0x55], help="frame start bytes in hex (default 'AA 55')")
    p.add_argument("--count", type=int, default=0, help="stop after this many frames (0: run until Ctrl-C)")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this many seconds (0: run until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="one JSON object per frame")


def format_frame(frame: UartFrame, good: int, bad: int, when: float | None = None) -> str:
    t = time.localtime(when if when is not None else time.time())
    ms = int(((when if when is not None else time.time()) % 1) * 1000)
    parts = []
    for k, v in frame.values.items():
        if isinstance(v, bool):
            parts.append(f"{k}={int(v)}")
        elif isinstance(v, float):
            parts.append(f"{k}={v:+.2f}")
        else:
            parts.append(f"{k}={v}")
    return f"{time.strftime('%H:%M:%S', t)}.{ms:03d}  {frame.msg_id:2d} {frame.name:<13s} {' '.join(parts):<52s} good={good} bad={bad}"


async def monitor(args: argparse.Namespace, out=sys.stdout) -> int:
    if args.baud <= 0:
        print(f"amrd mcu monitor: --baud must be > 0, got {args.baud}", file=sys.stderr)
        return 2
    decoder = UartFrameDecoder(args.start_sequence, args.checksum)
    deadline = time.monotonic() + args.seconds if args.seconds > 0 else None
    shown = 0
    opened_once = False
    while True:
        try:
            port = await open_serial(args.port, args.baud)
        except SerialClosed as exc:
            if not opened_once:
                print(f"amrd mcu monitor: {exc}", file=sys.stderr)
                return 1
            await asyncio.sleep(0.5)
            if deadline is not None and time.monotonic() >= deadline:
                return 0
            continue
        opened_once = True
        decoder.reset()
        try:
            while True:
                timeout = None if deadline is None else deadline - time.monotonic()
                if timeout is not None and timeout <= 0:
                    return 0
                try:
                    data = await asyncio.wait_for(port.read(4096), timeout)
                except TimeoutError:
                    return 0
                now = time.time()
                for f in decoder.feed(data):
                    c = decoder.counters
                    if args.json:
                        print(json.dumps({"t": round(now, 3), "id": f.msg_id, "name": f.name, **f.values, "good": c.good, "bad": c.bad}), file=out, flush=True)
                    else:
                        print(format_frame(f, c.good, c.bad, now), file=out, flush=True)
                    shown += 1
                    if args.count and shown >= args.count:
                        return 0
        except SerialClosed as exc:
            print(f"amrd mcu monitor: {exc}; reopening", file=sys.stderr, flush=True)
        finally:
            port.close()


def run(args: argparse.Namespace) -> int:
    if args.action == "monitor":
        try:
            return asyncio.run(monitor(args))
        except KeyboardInterrupt:
            return 130
    return 2
