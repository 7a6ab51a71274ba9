"""``amrd lidar``: RPLIDAR tools for people debugging a real robot (or the emulator).

  amrd lidar info --port P                       device info, health, scan modes
  amrd lidar capture --port P --seconds N --out FILE [--mode NAME]
                                                 raw bytes as received (descriptor + stream)
  amrd lidar decode FILE [--type standard|express|dense|ultra]
                                                 JSON lines, one per measurement

``decode`` prints, per measurement, the device's own angle (degrees, clockwise as the sensor
reports it), the distance in metres (0 = invalid), the quality on the SDK's 0..255 scale and the
revolution-start flag; it detects the stream type from the descriptor at the start of the file
(as ``capture`` writes it) or takes ``--type`` for a bare stream.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys

from ..clock import Clock
from ..config.base import ConfigError
from ..config.lidar import LidarConfig
from ..drivers.rplidar import LidarError, RPLidarLink, select_mode
from ..drivers.serial import SerialClosed, open_serial
from ..fsutil import PartFile, part_path
from ..protocol import rplidar as P

_LIDAR = LidarConfig()  # the option defaults are the lidar section's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    p = sub.add_parser("info", help="device info, health and scan modes")
    _port_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p = sub.add_parser("capture", help="record the raw bytes of a scan")
    _port_args(p)
    p.add_argument("--seconds", type=float, required=True, help="how long to record (s)")
    p.add_argument("--out", required=True, help="output file (raw bytes: descriptor, then the stream); FILE.part until the capture ends")
    p.add_argument("--mode", default="typical", help="scan mode name as the device lists it, or 'typical'")
    p.add_argument("--pwm", type=int, default=660, help="motor PWM (0..1023)")
    p = sub.add_parser("decode", help="decode a captured file to JSON lines")
    p.add_argument("file", help="captured bytes")
    p.add_argument("--type", choices=["standard", "express", "dense", "ultra"], help="stream type of a bare stream without descriptor")


def _port_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", required=True, help="serial device (e.g. /dev/ttyUSB0 or an emulator pty)")
    p.add_argument("--baud", type=int, default=_LIDAR.baudrate, help=f"baud rate (default lidar.baudrate, {_LIDAR.baudrate})")
    p.add_argument("--timeout", type=float, default=_LIDAR.command_timeout_s,
                   help=f"answer timeout per request (default lidar.command_timeout_s, {_LIDAR.command_timeout_s:g} s)")


def _fail(msg: str) -> int:
    print(f"amrd lidar: {msg}", file=sys.stderr)
    return 1


async def _open(args: argparse.Namespace) -> tuple[RPLidarLink, P.DeviceInfo]:
    port = await open_serial(args.port, args.baud)
    link = RPLidarLink(port, Clock(), _LIDAR.replaced(command_timeout_s=args.timeout))
    try:
        await link.stop()
        info = await link.get_info()
    except BaseException:
        port.close()
        raise
    return link, info


async def _info(args: argparse.Namespace) -> int:
    link, info = await _open(args)
    try:
        health = await link.get_health()
        modes, typical = await link.scan_modes(info)
    finally:
        link.port.close()
    if args.json:
        print(json.dumps({
            "model": info.model_name, "model_id": info.model, "firmware": info.firmware_str, "hardware": info.hardware,
            "serial": info.serial_hex, "health": health.status.name.capitalize(), "health_code": health.error_code,
            "typical_mode": typical,
            "modes": [{"id": m.id, "name": m.name, "us_per_sample": m.us_per_sample, "max_distance_m": m.max_distance_m,
                       "answer_type": f"0x{m.answer_type:02X}"} for m in modes],
        }))
        return 0
    print(f"model      {info.model_name} (0x{info.model:02X})")
    print(f"firmware   {info.firmware_str}")
    print(f"hardware   {info.hardware}")
    print(f"serial     {info.serial_hex}")
    print(f"health     {health.status.name.capitalize()} (code 0x{health.error_code:04X})")
    print("scan modes:")
    for m in modes:
        mark = "  (typical)" if m.id == typical else ""
        print(f"  {m.id}  {m.name:<12} {m.us_per_sample:7.2f} us/sample  {1e6 / m.us_per_sample if m.us_per_sample else 0:7.0f} S/s"
              f"  {m.max_distance_m:5.1f} m  answer 0x{m.answer_type:02X}{mark}")
    return 0


async def _capture(args: argparse.Namespace) -> int:
    if not args.seconds > 0:
        return _fail(f"--seconds must be > 0, got {args.seconds}")
    if not 0 <= args.pwm <= 1023:
        return _fail(f"--pwm must be 0..1023, got {args.pwm}")
    try:
        # streamed to OUT.part (flushed as it arrives, so a kill keeps every byte read), renamed
        # to OUT when the capture ends cleanly
        out = PartFile(args.out)
    except OSError as exc:
        return _fail(f"cannot create {part_path(args.out)}: {exc.strerror or exc}")
    try:
        link, info = await _open(args)
    except BaseException:
        out.abandon()
        out.part_path.unlink(missing_ok=True)  # nothing was captured: no file
        raise
    total = 0
    try:
        modes, typical = await link.scan_modes(info)
        mode = select_mode(modes, typical, args.mode)
        await link.set_motor_pwm(args.pwm)
        desc = await link.start_scan(mode)
        loop = asyncio.get_running_loop()
        end = loop.time() + args.seconds
        try:
            # the descriptor exactly as received, then every byte as it arrives
            first = desc.encode() + link.take_buffered()
            out.file.write(first)
            total = len(first)
            while (left := end - loop.time()) > 0:
                try:
                    data = await asyncio.wait_for(link.port.read(8192), timeout=left)
                except TimeoutError:
                    break
                out.file.write(data)
                out.file.flush()
                total += len(data)
            out.close()
        except OSError as exc:
            return _fail(f"cannot write {out.part_path}: {exc.strerror or exc}; it keeps the {total} bytes captured before")
        finally:
            await link.stop()
            await link.set_motor_pwm(0)
    finally:
        out.abandon()  # after a clean close() this does nothing; otherwise the .part stays
        link.port.close()
    print(f"captured {total} bytes of {mode.name} (answer 0x{mode.answer_type:02X}) in {args.seconds:g} s to {args.out}", file=sys.stderr)
    return 0


def _decode(args: argparse.Namespace) -> int:
    try:
        with open(args.file, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        return _fail(f"cannot read {args.file}: {exc.strerror}")
    stream: P.StreamType | None = None
    if len(data) >= P.DESCRIPTOR_SIZE and data[:2] == b"\xa5\x5a":
        d = P.Descriptor.decode(data[:P.DESCRIPTOR_SIZE])
        try:
            stream = P.StreamType.from_answer_type(d.data_type)
        except P.RPLidarProtocolError as exc:
            return _fail(f"{args.file}: descriptor {data[:7].hex(' ').upper()}: {exc}")
        if d.send_mode != P.SendMode.MULTI or d.length != stream.packet_size:
            return _fail(f"{args.file}: descriptor {data[:7].hex(' ').upper()} is not a measurement stream "
                         f"(mode {d.send_mode}, {d.length}-byte packets)")
        if args.type and P.StreamType.from_name(args.type) is not stream:
            return _fail(f"{args.file}: the descriptor says {stream.name.lower()}, --type says {args.type}")
        data = data[P.DESCRIPTOR_SIZE:]
    elif args.type:
        stream = P.StreamType.from_name(args.type)
    else:
        return _fail(f"{args.file}: no descriptor at the start of the file; give --type standard|express|dense|ultra")
    decoder = P.make_stream_decoder(stream)
    out = sys.stdout
    chunk = 1 << 16
    n = 0
    for i in range(0, len(data), chunk):
        m = decoder.feed(data[i:i + chunk])
        for a, dq2, q, s in zip(m.angle_q6.tolist(), m.dist_q2.tolist(), m.quality.tolist(), m.start.tolist()):
            out.write(f'{{"angle_deg": {a / 64.0:.6f}, "distance_m": {dq2 / 4000.0:.5f}, "quality": {q}, "start": {"true" if s else "false"}}}\n')
        n += len(m)
    print(f"{n} measurements ({stream.name.lower()}); packets good {decoder.good}, bad {decoder.bad}, "
          f"discarded bytes {decoder.discarded_bytes}", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    if args.action == "decode":
        try:
            return _decode(args)
        except BrokenPipeError:  # `amrd lidar decode F | head`: the reader has what it wanted
            import os
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
    fn = _info if args.action == "info" else _capture
    try:
        return asyncio.run(fn(args))
    except (SerialClosed, LidarError, P.RPLidarProtocolError, OSError, ConfigError) as exc:
        return _fail(str(exc))
