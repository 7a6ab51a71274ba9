"""``amrd lidar info|capture|decode`` and ``amrd emulate lidar``, run as a user would (the
emulator in its own thread or process, the CLI in the foreground)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from amrd.cli.main import main as amrd_main
from amrd.protocol import rplidar as P

from conftest import TEST_DATA
from test_rplidar_support import fast_sim_config, running_emulator

DATA = TEST_DATA / "rplidar"


class EmulatorThread:
    """The emulator on its own event loop, so the CLI can call asyncio.run in the test thread."""

    def __init__(self) -> None:
        self.path = ""
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with running_emulator(fast_sim_config()) as emu:
            self.path = emu.path
            self._ready.set()
            await self._stop.wait()

    def __enter__(self) -> EmulatorThread:
        self._thread.start()
        assert self._ready.wait(5), "emulator did not start"
        return self

    def __exit__(self, *exc) -> None:
        assert self._loop is not None and self._stop is not None
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)


def test_info_prints_the_device_and_its_modes(capsys):
    with EmulatorThread() as emu:
        assert amrd_main(["lidar", "info", "--port", emu.path]) == 0
        out = capsys.readouterr().out
        assert "A3M1 (0x31)" in out and "1.29" in out and "Good" in out
        assert "3  Sensitivity" in out and "(typical)" in out and "answer 0x84" in out
        assert amrd_main(["lidar", "info", "--port", emu.path, "--json"]) == 0
        info = json.loads(capsys.readouterr().out)
        assert [m["name"] for m in info["modes"]] == ["Standard", "Express", "Boost", "Sensitivity", "Stability"]
        assert info["modes"][4]["us_per_sample"] == 100.0 and info["typical_mode"] == 3


def test_capture_then_decode_round_trip(tmp_path, capsys):
    out = tmp_path / "scan.bin"
    with EmulatorThread() as emu:
        assert amrd_main(["lidar", "capture", "--port", emu.path, "--seconds", "0.5", "--out", str(out), "--mode", "Express"]) == 0
    assert [f.name for f in tmp_path.iterdir()] == ["scan.bin"]  # OUT.part renamed at the clean end
    raw = out.read_bytes()
    assert raw[:7] == bytes.fromhex("A55A5400004082") and len(raw) > 5000
    capsys.readouterr()
    assert amrd_main(["lidar", "decode", str(out)]) == 0
    captured = capsys.readouterr()
    lines = [json.loads(line) for line in captured.out.splitlines()]
    assert len(lines) >= 32 * 40
    assert set(lines[0]) == {"angle_deg", "distance_m", "quality", "start"}
    valid = [r for r in lines if r["distance_m"] > 0]
    assert all(0.0 <= r["angle_deg"] < 360.0 for r in lines) and len(valid) > 0.9 * len(lines)
    assert sum(r["start"] for r in lines) >= 2  # 15 Hz for ~0.5 s
    assert "bad 0" in captured.err
    # the descriptor and --type must agree
    assert amrd_main(["lidar", "decode", str(out), "--type", "ultra"]) == 1
    assert "descriptor says express" in capsys.readouterr().err


def test_decode_a_bare_capsule_stream_needs_a_type_and_matches_the_recording(capsys):
    f = str(DATA / "pyrplidar_express_capsules.bin")
    assert amrd_main(["lidar", "decode", f]) == 1
    assert "no descriptor" in capsys.readouterr().err
    assert amrd_main(["lidar", "decode", f, "--type", "express"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    exp = json.loads((DATA / "pyrplidar_express_capsules.expected.json").read_text())
    want = [n for e in exp["expected"] for n in e["nodes"]]
    assert len(lines) == len(want) == 128
    for got, (flag, q, z, d) in zip(lines, want):
        assert abs(got["angle_deg"] - z * 90 / 16384) < 0.0056  # the SDK's q14 unit is lossy
        assert got["distance_m"] == pytest.approx(d / 4000) and got["quality"] == q and got["start"] == (flag == 1)


def test_emulate_lidar_prints_its_pty_path_and_serves_a_client(tmp_path):
    link = tmp_path / "rplidar"
    proc = subprocess.Popen([sys.executable, "-m", "amrd", "emulate", "lidar", "--circle", "--link", str(link)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(Path(__file__).resolve().parents[1]))
    try:
        path = proc.stdout.readline().strip()
        assert path == str(link) and os.path.islink(path)

        async def ask() -> bytes:
            from amrd.drivers.serial import open_serial

            port = await open_serial(path, 256000)
            try:
                port.write(P.encode_request(P.Cmd.GET_HEALTH))
                buf = b""
                while len(buf) < 10:
                    buf += await asyncio.wait_for(port.read(64), 5)
                return buf
            finally:
                port.close()

        assert asyncio.run(ask()) == bytes.fromhex("A55A0300000006000000")
    finally:
        proc.terminate()
        proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()
    t_end = time.monotonic() + 2
    while os.path.lexists(link) and time.monotonic() < t_end:
        time.sleep(0.05)
    assert not os.path.lexists(link)  # SIGTERM removes the link


def test_emulate_lidar_refuses_a_scene_map_it_cannot_read(tmp_path, capsys):
    """A map that cannot be read is an error naming it, not a silent fall-back to another scene."""
    bad = tmp_path / "room.yaml"
    bad.write_text("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    assert amrd_main(["emulate", "lidar", "--map", str(bad)]) == 2
    assert "missing.pgm" in capsys.readouterr().err
    assert amrd_main(["emulate", "lidar", "--map", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml" in capsys.readouterr().err
