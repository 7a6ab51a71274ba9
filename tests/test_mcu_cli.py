"""`amrd emulate mcu` (standalone, I2C writes as hex lines on stdin) watched by `amrd mcu monitor`."""

import argparse
import asyncio
import io
import json
import os
import subprocess
import sys
import tempfile

import pytest

from amrd.cli import mcu as mcu_cli
from amrd.protocol.uart_frames import UartFrame
from amrd.sim.mcu_emulator import parse_hex_line


def test_parse_hex_line():
    assert parse_hex_line("01 01 02 32") == b"\x01\x01\x02\x32"
    assert parse_hex_line("0x0b,0x01,0x01,0x00  # enables") == b"\x0b\x01\x01\x00"
    assert parse_hex_line("   # comment") is None
    with pytest.raises(ValueError, match="not hex"):
        parse_hex_line("zz 01")


def test_format_frame_line():
    line = mcu_cli.format_frame(UartFrame(11, "enable", {"lrb": True, "prb": False}), 5, 1, when=0.25)
    assert " 11 enable" in line and "lrb=1 prb=0" in line and line.endswith("good=5 bad=1")
    assert ".250" in line


def monitor_args(port, **kw):
    a = dict(port=port, baud=115200, checksum=False, start_sequence=[0xAA, 0x55], count=0, seconds=0.0, json=True)
    a.update(kw)
    return argparse.Namespace(**a)


async def test_monitor_reports_missing_port(capsys):
    rc = await mcu_cli.monitor(monitor_args("/nonexistent/tty-mcu", count=1))
    assert rc == 1
    assert "/nonexistent/tty-mcu" in capsys.readouterr().err


async def test_standalone_emulator_driven_from_stdin_seen_by_the_monitor():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    tmp = tempfile.mkdtemp()
    link = os.path.join(tmp, "mcu-uart")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "amrd", "emulate", "mcu", "--checksum", "--link", link,
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )
    try:
        first = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode()
        assert first.startswith("uart: "), first
        path = first.split()[1]
        assert path == link and os.path.islink(link)
        # LRB = PRB = 1, localization x = +0.25 m, then DCs (computer mode; twice: the MCU applies
        # a step larger than its outlier threshold when the next write confirms it) and garbage
        proc.stdin.write(b"0b 01 01 00\n01 01 00 19\n10 01 1e 00\n11 01 1e 00\n10 01 1e 00\n11 01 1e 00\nnot hex\n")
        await proc.stdin.drain()
        out = io.StringIO()
        rc = await asyncio.wait_for(mcu_cli.monitor(monitor_args(path, checksum=True, count=200), out=out), 30)
        assert rc == 0
        frames = [json.loads(line) for line in out.getvalue().splitlines()]
        assert len(frames) == 200
        last = {f["name"]: f for f in frames}
        assert last["enable"]["lrb"] is True and last["enable"]["prb"] is True
        assert last["loc_x"]["value"] == 0.25
        assert last["dc_right"]["value"] == 30.0 and last["dc_left"]["value"] == 30.0
        assert frames[-1]["bad"] == 0
        # the emulator printed the motor command and refused the garbage line
        motors = (await asyncio.wait_for(proc.stdout.readline(), 10)).decode()
        while "+30.00" not in motors:
            motors = (await asyncio.wait_for(proc.stdout.readline(), 10)).decode()
        assert "dc_right=+30.00% dc_left=+30.00% enable=1" in motors
    finally:
        proc.terminate()
        await asyncio.wait_for(proc.wait(), 10)
    err = (await proc.stderr.read()).decode()
    assert "not hex bytes" in err
    assert not os.path.lexists(link)  # SIGTERM removed the pty link
    os.rmdir(tmp)
