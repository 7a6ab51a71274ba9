"""Recording: the writer's cost per message, and the flight recorder's overhead on the daemon.

1. ``McapRecorder.write`` per message (raw channel + ROS 2 view, zstd) for a 1600-point scan, a
   500- and a 5000-particle cloud, a pose: what the writer thread spends.
2. The full simulated daemon (15 Hz scans) driving legs back and forth in the seed room until
   it has processed ``--scans`` scans while driving (the same number in every run), without a
   recorder, with ``amrd record`` (every topic, ROS 2 views; its own process, as ``ros2 bag
   record``) and with the daemon's ``recorder`` service (views on; its writer thread inside the
   daemon), repetitions interleaved (A B C, C B A, ...) so drift of the shared machine hits all
   alike. Per run, over exactly those scans: this process's CPU per scan (the daemon, the sim
   world and the emulators), the recorder's own CPU per scan (its process, or its writer
   thread), and the scan-to-wheels latency: for each ``pose`` (stamped with the scan it was
   computed from), the time from the scan's stamp to the first ``cmd/wheels`` written after that
   pose arrived -- the first wheel command that can have used the scan. Target: the daemon's
   latency and CPU per scan within 5 % of the run without a recorder.

3. ``amrd view`` (its own process) streaming a 15 Hz 1600-point scan and 5000 particles at 5 Hz
   to a subscribed Foxglove WebSocket client: the bridge's CPU (target: under 10 % of one core).

``python -m bench record [--runs N] [--scans N] [--no-daemon]`` (``python -m bench record`` runs
the defaults: 3 repetitions of 200 scans, about 10 minutes)
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parent.parent


def bench_writer() -> None:
    from amrd.messages import types as t
    from amrd.record.mcap_file import McapRecorder

    rng = np.random.default_rng(1)
    n = 1600
    scan = t.LaserScan(stamp=1.0, angle=np.sort(rng.uniform(-math.pi, math.pi, n)).astype(np.float32),
                       range=rng.uniform(0.3, 8, n).astype(np.float32), quality=np.full(n, 188, np.uint8),
                       time_offset=np.linspace(0, 0.066, n).astype(np.float32), scan_time=0.066)
    cases = {"scan 1600 points": ("scan", scan),
             "particles 500": ("amcl/particles", t.ParticleCloud(stamp=1.0, poses=rng.random((500, 3)).astype(np.float32),
                                                                 weights=np.ones(500, np.float32))),
             "particles 5000": ("amcl/particles", t.ParticleCloud(stamp=1.0, poses=rng.random((5000, 3)).astype(np.float32),
                                                                  weights=np.ones(5000, np.float32))),
             "pose (odom + /tf)": ("odom", t.Pose(stamp=1.0, frame_id="odom", x=1.0, y=2.0, theta=0.3))}
    print("== record: McapRecorder.write per message (raw + ROS 2 view, zstd)")
    with tempfile.TemporaryDirectory() as d:
        for label, (topic, msg) in cases.items():
            payload = msg.encode()
            with McapRecorder(Path(d) / "w.mcap", laser_mount=(0.1, 0.0, 0.0)) as rec:
                rec.write(topic, payload, 0)
                k = 10 if "5000" in label else 50
                t0 = time.perf_counter()
                for i in range(k):
                    rec.write(topic, payload, i + 1)
                dt = (time.perf_counter() - t0) / k
            raw_only = 0.0
            with McapRecorder(Path(d) / "r.mcap", ros_views=False) as rec:
                t0 = time.perf_counter()
                for i in range(k):
                    rec.write(topic, payload, i + 1)
                raw_only = (time.perf_counter() - t0) / k
            print(f"  {label:<20} {dt * 1e3:8.3f} ms with the view, {raw_only * 1e3:7.3f} ms raw only "
                  f"({len(payload)} bytes)")


LEGS = [(3.8, 2.8), None]  # None: back to the start


def _thread_cpu_s(name: str) -> float:
    """CPU seconds of this process's thread called ``name`` (0 when there is none)."""
    import threading

    for th in threading.enumerate():
        if th.name == name and th.native_id is not None:
            try:
                fields = Path(f"/proc/self/task/{th.native_id}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                return 0.0
            import os

            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return 0.0


async def _drive(kind: str, scans: int, folder: Path) -> dict:
    """One run: the simulated daemon driving legs back and forth until ``scans`` scans were
    processed while driving. ``kind``: ``off``; ``process`` (``amrd record`` of every topic with
    the ROS 2 views, its own process, as ``ros2 bag record``); ``service`` (the daemon's
    ``recorder`` service, views on, on the daemon's own writer thread). Figures over exactly
    ``scans`` scans: this process's CPU per scan (the daemon, the sim world and the emulators:
    what the robot's computer spends), the recorder's own CPU per scan (its process, or its
    writer thread inside the daemon), and the scan-to-wheels latency."""
    import subprocess

    from amrd.cli import sim as sim_cli
    from amrd.messages.types import Pose, WheelCommand
    from amrd.simulation import drive_to_goal, sim_daemon

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ns = argparse.Namespace(config="etc/sim.yaml", goal=[3.8, 2.8], time_scale=1.0, map_file=None, start=None,
                            i2c_corruption=None, uart_corruption=None, mcu_lag=None, timeout=120.0,
                            localization_timeout=60.0, seed=None, listen=endpoint, log_level="warning", quiet=True)
    config = sim_cli.build_config(ns)
    config.sim.lidar.scan_rate_hz = 15.0
    if kind == "service":
        config.services = config.services + ["recorder"]
        config.recorder.folder = str(folder)
        config.recorder.min_free_mb = 0.0
        config.recorder.ros_views = True
    start_xy = (config.sim.start.x_m, config.sim.start.y_m)
    # per scan taken while driving: (leg, pose arrival, scan stamp, this process's CPU, the recorder's CPU)
    samples: list[tuple[int, float, float, float, float]] = []
    wheels: list[float] = []
    leg = {"n": -1, "driving": False}
    proc = None
    async with sim_daemon(config) as run:
        clock = run.clock
        try:
            if kind == "process":
                folder.mkdir(parents=True, exist_ok=True)
                proc = subprocess.Popen([sys.executable, "-m", "amrd", "record", "--connect", endpoint,
                                         "--out", str(folder / "rec.mcap")], stdout=subprocess.DEVNULL,
                                        stderr=subprocess.PIPE, text=True)
                await asyncio.to_thread(proc.stderr.readline)  # "recording ..." once subscribed
            pid = proc.pid if proc is not None else 0

            def recorder_cpu() -> float:
                if kind == "process":
                    return _proc_cpu_s(pid)
                return _thread_cpu_s("amrd-recorder-writer") if kind == "service" else 0.0

            pose_sub = run.bus.subscribe("pose", Pose, maxsize=10000)
            wheel_sub = run.bus.subscribe("cmd/wheels", WheelCommand, maxsize=10000)

            async def take_poses() -> None:
                async for p in pose_sub:
                    if leg["driving"]:
                        samples.append((leg["n"], clock.now(), p.stamp, time.process_time(), recorder_cpu()))

            async def take_wheels() -> None:
                async for _ in wheel_sub:
                    wheels.append(clock.now())

            def accepted(_reply) -> None:
                leg["n"] += 1
                leg["driving"] = True

            watchers = [asyncio.ensure_future(take_poses()), asyncio.ensure_future(take_wheels())]
            outcomes = []
            for k in range(12):
                if len(samples) > scans + 2 * (k + 1):
                    break
                r = await drive_to_goal(run, LEGS[k % 2] or start_xy, timeout_s=120.0, localize_timeout_s=60.0,
                                        on_accepted=accepted)
                leg["driving"] = False
                outcomes.append(r.outcome)
            for w in watchers:
                w.cancel()
        finally:
            if proc is not None:
                proc.terminate()
                await asyncio.to_thread(proc.wait, 20)
    # exactly `scans` intervals between consecutive scans of one leg
    cpu = rec_cpu = 0.0
    used = 0
    lat = []
    w = np.array(wheels)
    for a, b in zip(samples, samples[1:], strict=False):
        if used >= scans or a[0] != b[0]:
            continue
        used += 1
        cpu += b[3] - a[3]
        rec_cpu += b[4] - a[4]
        i = np.searchsorted(w, b[1])
        if i < len(w):
            lat.append(w[i] - b[2])
    lat_a = np.array(lat)
    return {"outcomes": outcomes, "scans": used, "cpu_ms_per_scan": cpu * 1e3 / max(used, 1),
            "rec_ms_per_scan": rec_cpu * 1e3 / max(used, 1),
            "lat_med_ms": float(np.median(lat_a) * 1e3) if len(lat_a) else math.nan,
            "lat_p95_ms": float(np.percentile(lat_a, 95) * 1e3) if len(lat_a) else math.nan}


def _proc_cpu_s(pid: int) -> float:
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _view_cpu(seconds: float) -> dict:
    """``amrd view`` (its own process) streaming a 15 Hz 1600-point scan and 5000 particles at 5 Hz
    (plus poses, transforms) to a websockets client subscribed to every channel."""
    import json
    import subprocess

    import websockets

    from amrd.bus import Bus
    from amrd.config import config_from_dict
    from amrd.messages import types as t

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    port = free_tcp_port()
    bus = Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False}}))
    rng = np.random.default_rng(2)
    n = 1600
    angle = np.sort(rng.uniform(-math.pi, math.pi, n)).astype(np.float32)
    proc = subprocess.Popen([sys.executable, "-m", "amrd", "view", "--connect", endpoint, "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    received = {"n": 0, "bytes": 0}
    try:
        while "serving" not in (proc.stderr.readline() or "serving"):
            pass
        stop = asyncio.Event()

        async def publish() -> None:
            k = 0
            while not stop.is_set():
                s = time.time()
                bus.publish("scan", t.LaserScan(stamp=s, angle=angle, range=rng.uniform(0.3, 8, n).astype(np.float32),
                                                quality=np.full(n, 188, np.uint8), time_offset=np.zeros(n, np.float32)))
                bus.publish("pose", t.Pose(stamp=s, frame_id="map", x=1.0, y=1.0, theta=0.1))
                bus.publish("odom", t.Pose(stamp=s, frame_id="odom", x=1.0, y=1.0, theta=0.1))
                if k % 3 == 0:
                    bus.publish("amcl/particles", t.ParticleCloud(stamp=s, poses=rng.random((5000, 3)).astype(np.float32),
                                                                  weights=np.full(5000, 2e-4, np.float32)))
                    bus.publish("amcl/pose", t.Pose(stamp=s, frame_id="map", x=1.0, y=1.0, theta=0.1, covariance=np.eye(3) * 0.01))
                k += 1
                await asyncio.sleep(1 / 15)

        async def view() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
                sid = 0
                while not stop.is_set():
                    try:
                        frame = await asyncio.wait_for(ws.recv(), 0.5)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        msg = json.loads(frame)
                        if msg.get("op") == "advertise":
                            subs = []
                            for ch in msg["channels"]:
                                sid += 1
                                subs.append({"id": sid, "channelId": ch["id"]})
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    else:
                        received["n"] += 1
                        received["bytes"] += len(frame)

        tasks = [asyncio.ensure_future(publish()), asyncio.ensure_future(view())]
        await asyncio.sleep(3.0)  # warm: channels advertised, subscribed, streaming
        n0, c0, w0 = received["n"], _proc_cpu_s(proc.pid), time.monotonic()
        await asyncio.sleep(seconds)
        cpu, wall, n_msgs = _proc_cpu_s(proc.pid) - c0, time.monotonic() - w0, received["n"] - n0
        stop.set()
        await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
        bus.close()
    return {"cpu_share": cpu / wall, "msgs_per_s": n_msgs / wall, "mb_per_s": received["bytes"] / wall / 1e6}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_record")
    p.add_argument("--runs", type=int, default=3, help="repetitions of each kind (interleaved)")
    p.add_argument("--scans", type=int, default=200, help="scans processed while driving, per run")
    p.add_argument("--no-daemon", action="store_true", help="only the writer figures")
    args = p.parse_args(argv if argv is not None else sys.argv[1:])
    bench_writer()
    print("== view: amrd view streaming a 15 Hz 1600-point scan and 5000 particles at 5 Hz to one Foxglove client")
    v = asyncio.run(_view_cpu(15.0))
    print(f"  bridge process CPU {v['cpu_share']:.3f} of one core (target < 0.10); {v['msgs_per_s']:.1f} messages/s, "
          f"{v['mb_per_s']:.2f} MB/s to the client")
    if args.no_daemon:
        return 0
    from amrd.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    print(f"== record: the simulated daemon driving legs for {args.scans} scans (15 Hz), without a recorder, with "
          "`amrd record` (its own process, every topic, ROS 2 views) and with the daemon's recorder service; "
          f"{args.runs} interleaved repetitions")
    kinds = {"off": "no recorder        ", "process": "amrd record process", "service": "recorder service   "}
    results: dict[str, list[dict]] = {k: [] for k in kinds}
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.runs):
            order = list(kinds) if k % 2 == 0 else list(kinds)[::-1]  # A B C C B A ...: drift hits all alike
            for kind in order:
                r = asyncio.run(_drive(kind, args.scans, Path(d) / f"{kind}{k}"))
                results[kind].append(r)
                rec = f", recorder {r['rec_ms_per_scan']:.2f} ms/scan" if kind != "off" else ""
                print(f"  {kinds[kind]}: daemon {r['cpu_ms_per_scan']:.2f} ms CPU/scan{rec}, scan-to-wheels median "
                      f"{r['lat_med_ms']:.1f} ms, p95 {r['lat_p95_ms']:.1f} ms over {r['scans']} scans "
                      f"({', '.join(r['outcomes'])})", flush=True)

    def median(rs, key):
        return float(np.median([r[key] for r in rs]))

    for key, label in (("cpu_ms_per_scan", "daemon CPU ms/scan"), ("lat_med_ms", "latency median ms"),
                       ("lat_p95_ms", "latency p95 ms")):
        a = median(results["off"], key)
        line = f"  {label:<19} without {a:7.2f}"
        for kind in ("process", "service"):
            b = median(results[kind], key)
            line += f"  {kind} {b:7.2f} (ratio {b / a:.3f})"
        print(line + "  (target ratio <= 1.05; medians of the repetitions)")
    for kind in ("process", "service"):
        print(f"  the recorder's own CPU ({kind}): {median(results[kind], 'rec_ms_per_scan'):.2f} ms per scan")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
