"""SIGTERM to a driving robot, end to end: ``amrd sim`` (the whole daemon with the simulated
LiDAR and MCU, and the flight recorder) is driven by teleop over the bus, gets SIGTERM while the
wheels turn, and must leave the motors at zero duty with their enable bits cleared (the MCU
emulator's last applied command, logged when the world closes), exit with its interrupted code
in a bounded time, and leave a recording that is closed (not ``.part``) and read back whole by
the ``mcap`` library."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time

import yaml
from mcap.reader import make_reader

from amrd.bus import Bus
from amrd.messages.types import KeyboardCommand, WheelCommand

from conftest import REPO, stop_process

EXIT_INTERRUPTED = 130  # amrd sim's exit code after SIGINT / SIGTERM


def _events(path) -> list[dict]:
    out = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


async def test_sigterm_to_a_driving_sim_stops_the_motors_exits_and_closes_the_recording(tmp_path, endpoint):
    cfg = yaml.safe_load((REPO / "etc" / "sim.yaml").read_text(encoding="utf-8"))
    cfg["services"] = [*cfg["services"], "recorder"]
    cfg["recorder"] = {**cfg.get("recorder", {}), "folder": str(tmp_path / "rec"), "min_free_mb": 0}
    cfg["logging"] = {**cfg.get("logging", {}), "format": "json"}
    cfg_file = tmp_path / "sim.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    out, err = tmp_path / "stdout.txt", tmp_path / "stderr.jsonl"
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen([sys.executable, "-m", "amrd", "sim", "--config", str(cfg_file), "--listen", endpoint,
                                 "--log-level", "info"], stdout=o, stderr=e, cwd=REPO,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        # the daemon is up once it prints its banner (numba's cache may be cold: compiling takes minutes)
        t0 = time.monotonic()
        while "amrd sim: robot" not in out.read_text():
            assert proc.poll() is None, f"amrd sim exited with {proc.returncode}: {err.read_text()[-2000:]}"
            assert time.monotonic() - t0 < 600, f"amrd sim did not start in 600 s: {out.read_text()[-500:]}"
            await asyncio.sleep(0.2)
        with Bus.client(endpoint) as client:
            wheels = client.subscribe("cmd/wheels", WheelCommand, maxsize=256)
            sent = 0

            def forward() -> None:
                nonlocal sent
                client.publish("cmd/keyboard", KeyboardCommand(stamp=time.time(), linear=1, angular=0))
                sent += 1

            driving = None
            for _ in range(3000):  # until a non-zero duty cycle was written: bounded by the keys sent
                forward()
                await asyncio.sleep(0.1)
                while (w := wheels.latest()) is not None and wheels.pending():
                    await wheels.get(timeout=1.0)
                w = wheels.latest()
                if w is not None and (w.dc_right != 0.0 or w.dc_left != 0.0):
                    driving = w
                    break
            assert driving is not None, f"no non-zero duty cycle after {sent} forward keys ({wheels.received} cmd/wheels)"
            t_term = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            while proc.poll() is None and time.monotonic() - t_term < 60:
                forward()  # the operator keeps pressing forward: the stop must win
                await asyncio.sleep(0.1)
            elapsed = time.monotonic() - t_term
        assert proc.poll() == EXIT_INTERRUPTED, f"exit {proc.poll()} {elapsed:.1f} s after SIGTERM: {err.read_text()[-2000:]}"
        print(f"amrd sim exited {elapsed:.1f} s after SIGTERM while driving at {driving.dc_right:+.1f}/{driving.dc_left:+.1f} %")
        assert elapsed < 45, f"stopping took {elapsed:.1f} s"
    finally:
        stop_process(proc, 10)

    events = _events(err)
    names = [ev.get("event") for ev in events]
    closed = next((ev for ev in events if ev.get("event") == "sim_world_closed"), None)
    assert closed is not None, f"no sim_world_closed in the log: {names[-20:]}"
    # zero duty and the enable bits (lrb, prb) cleared; motor_enable is the MCU's driver output,
    # on while a fresh write holds it (in "computer" mode the writer's zero duty cycles are one)
    assert closed["dc_right"] == 0.0 and closed["dc_left"] == 0.0 and closed["lrb"] == 0 and closed["prb"] == 0, closed
    print(f"the motors' last command: {closed}")
    assert "daemon_stopped" in names and names.index("daemon_stopped") < names.index("sim_world_closed")
    crashes = [ev for ev in events if ev.get("event") == "service_crashed" or "Traceback" in str(ev.get("exception", ""))]
    assert not crashes, crashes[:2]
    # the recording: closed (renamed from .part), read whole, with the wheels' commands up to the stop
    files = sorted((tmp_path / "rec").iterdir())
    assert [f.suffix for f in files] == [".mcap"], files
    with open(files[0], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "the recording has no summary: not closed cleanly"
        topics = {channel.topic for _, channel, _ in reader.iter_messages()}
    assert any(t.endswith("cmd/wheels") for t in topics), sorted(topics)[:20]
