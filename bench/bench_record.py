"""Recording: the writer's cost per message, and the flight recorder's overhead on the daemon.

1. ``McapRecorder.write`` per message (raw channel + ROS 2 view, zstd) for a 1600-point scan, a
   500- and a 5000-particle cloud, a pose: what the writer thread spends.
2. The recorder's overhead on the daemon: one simulated daemon (15 Hz scans) driving legs back
   and forth in the seed room, each leg's recorder kind cycling A B C, C B A, ... (all kinds share
   the daemon, its map and its localization; drift of the shared machine hits them alike):
   without a recorder, with ``amrd record`` (every topic, ROS 2 views; its own process, as
   ``ros2 bag record``) and with the recorder service's child (``recorder_command``: the very
   command line the daemon's ``recorder`` service runs, rotating files at nice 10). The recorder
   subscribes before the leg's goal is sent. The legs are short (2.1 m, 10-15 s) so that there are
   many: on this shared machine the load of the other work drifts by 10-30 % within minutes, far
   more than the 5 % to resolve. Per leg, over its first ``--scans`` scans: the daemon's own CPU
   per scan (this process's CPU less what the simulated world and the bench spend on the loop
   thread, ``LoopCpu``: the world runs on the daemon's own loop thread, so no split by thread
   takes it out; what is left is what the daemon process spends on the robot, where the world is
   the real LiDAR and MCU behind the same ptys and I2C writes), the world's and the whole
   process's, the recorder's own CPU per scan (its
   process), the messages the daemon sent per scan, and the scan-to-wheels latency: for each
   ``pose`` (stamped with the scan it was computed from), the time from the scan's stamp to the
   first ``cmd/wheels`` written after that pose arrived -- the first wheel command that can have
   used the scan. Printed: per kind the median of the legs with their min-max, latency over all
   the kind's scans, and the drift-cancelling figure: per block of six legs (A B C C B A, each
   kind's two legs symmetric about the block's middle, so a load that drifts linearly hits all
   kinds alike) the ratio of each kind's mean to the no-recorder mean; per kind and figure the
   blocks' ratios, their median, and the mean ratio with its 95 % Student t-interval over the
   blocks (the independent repeats), against the target: the daemon's latency and its own CPU per
   scan within 5 % of the legs without a recorder. PASS when the interval lies below 1.05, FAIL when it
   lies above, INCONCLUSIVE when it straddles it (more blocks narrow it).
   The CPU judged is the daemon's own CPU per scan divided by the world's in the same leg. The
   machine's speed moves the daemon's CPU per scan by 15-30 % from leg to leg even at a load under
   1 (frequency, the other cores' work, caches), and the world -- a fixed workload per scan on the
   same thread -- moves with it: on one quiet run of 8 blocks the raw figure gave x1.078 [1.041,
   1.115] and the normalised one x1.074 [1.061, 1.087], a third of the spread. The normalisation also
   takes out what the recorder's process beside the daemon does to any workload on the machine
   (the world's own ratio, printed, is that); the raw ratio is printed beside it, not judged.
   Before the legs, the uncounted round trip counts what the daemon sends a subscriber of every
   topic, per topic (``TopicCensus``: messages and bytes per scan; ``sim/truth`` is sim-only).

3. zenoh's send path: a message mix like the sim daemon's (``mcu/feedback``, one 450-byte message
   a UART round at 50 Hz, the scan, poses, commands, costmap, particles) published by a real ``Bus``, with and without a
   subscriber process of every topic that only counts: what one remote subscriber costs the
   publishing process per message, apart from the subscriber's own work; and the same messages
   cut to 200 bytes: how much of that is the count of messages rather than their bytes.

4. ``amrd view`` (its own process) streaming a 15 Hz 1600-point scan and 5000 particles at 5 Hz
   to a subscribed Foxglove WebSocket client: the bridge's CPU (target: under 10 % of one core).

``python -m bench record`` (the defaults: 4 blocks, 8 legs of each kind, up to 150 scans each,
about 10 minutes on a quiet machine); ``python bench/bench_record.py --blocks N --scans N
[--no-daemon | --daemon-only]`` for other counts
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

import amrd
from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parent.parent


def bench_writer() -> None:
    from amrd.config.recorder import RecorderConfig
    from amrd.messages import types as t
    from amrd.record.mcap_file import McapRecorder, mcap_options

    options = mcap_options(RecorderConfig())  # the shipped recorder section's writer settings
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
            with McapRecorder(Path(d) / "w.mcap", laser_mount=(0.1, 0.0, 0.0), **options) as rec:
                rec.write(topic, payload, 0)
                k = 10 if "5000" in label else 50
                t0 = time.perf_counter()
                for i in range(k):
                    rec.write(topic, payload, i + 1)
                dt = (time.perf_counter() - t0) / k
            raw_only = 0.0
            with McapRecorder(Path(d) / "r.mcap", **{**options, "ros_views": False}) as rec:
                t0 = time.perf_counter()
                for i in range(k):
                    rec.write(topic, payload, i + 1)
                raw_only = (time.perf_counter() - t0) / k
            print(f"  {label:<20} {dt * 1e3:8.3f} ms with the view, {raw_only * 1e3:7.3f} ms raw only "
                  f"({len(payload)} bytes)")


LEGS = [(0.8, 2.0), None]  # the seed room's route up to its first bend (2.1 m); None: back to the start
KINDS = {"off": "no recorder        ", "process": "amrd record process", "service": "recorder service   ",
         "count": "subscriber only    "}
DEFAULT_KINDS = ("off", "process", "service")


def _recorder_cmd(kind: str, config, endpoint: str, folder: Path, topics: list[str]) -> tuple[list[str], dict] | None:
    """The command line of a leg's recorder and how its process is made (``Popen`` keywords).
    ``process``: ``amrd record`` of ``topics`` with the ROS 2 views, as a user runs it by hand
    (the user's environment); ``service``: the very child the daemon's ``recorder`` service runs
    (``recorder_process``: its command line -- rotating files, ``nice`` 10, status lines -- and
    its process, under the daemon's malloc policy); ``count``: a subscriber of ``topics`` that
    only counts (the daemon's cost of a remote subscriber, without a recorder's CPU beside it on
    the machine's cores). ``topics``: every topic the deployed daemon publishes
    (``TopicCensus.deployed_patterns``: the sim-only ``sim/truth`` is not asked for, so the daemon
    does not send it, as on the robot)."""
    if kind == "off":
        return None
    if kind == "count":
        return [sys.executable, "-c", f"import bench.bench_record as b; b._count_subscriber({endpoint!r}, {topics!r})"], {}
    if kind == "process":
        return ([sys.executable, "-m", "amrd", "record", "--connect", endpoint, "--topics", *topics, "--out", str(folder / "rec.mcap")],
                {})
    from amrd.services.recorder import recorder_process

    cfg = config.model_copy(deep=True)
    cfg.recorder.folder = str(folder)
    cfg.recorder.min_free_mb = 0.0
    cfg.recorder.topics = list(topics)
    return recorder_process(cfg)


def start_recorder(kind: str, config, endpoint: str, folder: Path, topics: list[str]):
    """A leg's recorder process (``_recorder_cmd``), its pipes open, once it says it is ready (its
    first status line, ``subscribed`` or ``recording ...``); None for ``off``."""
    import subprocess

    spec = _recorder_cmd(kind, config, endpoint, folder, topics)
    if spec is None:
        return None
    cmd, how = spec
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, **how)
    ready = proc.stdout if kind in ("service", "count") else proc.stderr
    assert ready is not None
    ready.readline()
    return proc


async def _drive(legs: int, scans: int, folder: Path, kinds: list[str]) -> dict[str, list[dict]]:
    """One simulated daemon (15 Hz scans) driving ``legs`` legs back and forth, the recorder kind
    of each leg cycling A B C, C B A, ... (so drift of the shared machine and of the drive hits all
    kinds alike, and all kinds share the one daemon, its map and its localization). Per leg, over
    its first ``scans`` scans taken while driving (the recorder subscribed before the goal was
    sent): the CPU per scan of this process, of the world and the bench in it (``LoopCpu``), and
    of the recorder (its process), and the scan-to-wheels latencies."""

    from amrd.cli import sim as sim_cli
    from amrd.messages.types import Pose, WheelCommand
    from amrd.simulation import drive_to_goal, sim_daemon

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ns = argparse.Namespace(config="etc/sim.yaml", goal=[3.8, 2.8], time_scale=1.0, map_file=None, start=None,
                            i2c_corruption=None, uart_corruption=None, mcu_lag=None, timeout=120.0,
                            localization_timeout=60.0, seed=None, listen=endpoint, log_level="warning", quiet=True)
    config = sim_cli.build_config(ns)
    config.sim.lidar.scan_rate_hz = 15.0
    start_xy = (config.sim.start.x_m, config.sim.start.y_m)
    results: dict[str, list[dict]] = {k: [] for k in kinds}
    with LoopCpu() as loop_cpu:  # the world's and the bench's share of the loop thread
        async with sim_daemon(config) as run:
            clock = run.clock
            pose_sub = run.bus.subscribe("pose", Pose, maxsize=10000)
            wheel_sub = run.bus.subscribe("cmd/wheels", WheelCommand, maxsize=10000)
            # the scans the LiDAR driver published (raw, not decoded): the unit of work. A starved
            # machine makes the sim and the daemon skip work (revolutions, poses), so CPU per clock
            # second or per pose would count a slower daemon as a cheaper or costlier one
            scan_sub = run.bus.subscribe("scan", None, maxsize=10000)
            scans_seen = {"n": 0}
            # per pose while driving: what was spent so far (see Sample); the CPU of this process's
            # threads by name is read at the first and the last counted scan only (reading /proc per
            # thread costs the bench's loop ~1 ms)
            samples: list[Sample] = []
            wheels: list[float] = []
            leg = {"driving": False, "pid": 0}

            async def take_poses() -> None:
                async for p in pose_sub:
                    if leg["driving"]:
                        threads = _threads_cpu_s() if len(samples) in (0, scans) else None
                        samples.append(Sample(clock.now(), p.stamp, time.process_time(), loop_cpu.snapshot(),
                                              _proc_cpu_s(leg["pid"]) if leg["pid"] else 0.0, threads, run.bus.published,
                                              scans_seen["n"], remote_batches()))

            def remote_batches() -> int:
                batch = getattr(run.bus, "_remote_batch", None)
                return batch.batches if batch is not None else 0

            async def take_wheels() -> None:
                async for _ in wheel_sub:
                    wheels.append(clock.now())

            async def take_scans() -> None:
                async for _ in scan_sub:
                    scans_seen["n"] += 1

            watchers = [asyncio.ensure_future(take_poses()), asyncio.ensure_future(take_wheels()), asyncio.ensure_future(take_scans())]
            try:
                # one round trip first, not counted: the first leg after the start ran with fewer
                # poses per scan and fewer messages (localization settling, first compilations) and
                # would have been an odd block's first no-recorder leg
                # the same round trip also counts what the daemon publishes per topic (a local raw
                # subscription of every topic: what a remote subscriber of ``**`` is sent), closed
                # before the counted legs
                census = TopicCensus(run.bus, scans_seen)
                for goal in LEGS:
                    await drive_to_goal(run, goal or start_xy, timeout_s=120.0, localize_timeout_s=60.0)
                census.close()
                census.print()
                for k in range(legs * len(kinds)):
                    rnd, i = divmod(k, len(kinds))
                    kind = kinds[i] if rnd % 2 == 0 else kinds[::-1][i]
                    (folder / f"{kind}{k}").mkdir(parents=True, exist_ok=True)
                    proc = await asyncio.to_thread(start_recorder, kind, config, endpoint, folder / f"{kind}{k}",
                                                   census.deployed_patterns())
                    if proc is not None:
                        await asyncio.sleep(0.5)  # its subscription reaches the daemon
                        leg["pid"] = proc.pid
                    samples.clear()
                    leg["driving"] = True
                    r = await drive_to_goal(run, LEGS[k % 2] or start_xy, timeout_s=120.0, localize_timeout_s=60.0)
                    leg["driving"] = False
                    leg["pid"] = 0
                    if proc is not None:
                        proc.terminate()
                        await asyncio.to_thread(proc.communicate, timeout=20)
                    results[kind].append(_leg_figures(samples[:scans + 1], wheels, r.outcome, config.sim.lidar.scan_rate_hz,
                                                      min_scans=scans // 2))
                    f = results[kind][-1]
                    print(f"  leg {k + 1:2d} {KINDS[kind]}: daemon {f['cpu_ms_per_scan']:.2f} ms CPU/scan (process "
                          f"{f['process_ms_per_scan']:.2f} = daemon + world {f['world_ms_per_scan']:.2f} + bench "
                          f"{f['bench_ms_per_scan']:.2f})"
                          + (f", recorder {f['rec_ms_per_scan']:.2f} ms/scan" if kind != "off" else "")
                          + f", zenoh tx threads {f['tx_ms_per_scan']:.2f} ms/scan, {f['msgs_per_scan']:.1f} messages sent/scan"
                          + (f" in {f['batches_per_scan']:.1f} batches to the recorder" if kind != "off" else "")
                          + f", scan-to-wheels median {f['lat_med_ms']:.1f} ms over {f['scans']} poses "
                          + f"({f['poses_per_scan']:.2f} of the scans, {f['scans_per_s']:.1f} scans/s; {r.outcome})", flush=True)
                    if not r.succeeded:
                        print(f"    leg {k + 1} {r.outcome}: {r.reason} {r.detail}".rstrip(), flush=True)
                    if run.collisions():
                        # the world keeps its collision count and a drive waits for localization
                        # only while it is 0, so every later leg would fail at once
                        print(f"  stopped after leg {k + 1}: the simulated robot touched an obstacle ({run.collisions()} "
                              "collision(s) in the world; on a loaded machine, after the daemon stalled: see the "
                              "stale-pose warnings); the figures below are of the legs before, whole blocks only", flush=True)
                        break
            finally:
                for w in watchers:
                    w.cancel()
    return results


class TopicCensus:
    """Per topic, what the daemon's session sends a subscriber of every topic (``**``): messages
    and bytes, counted by a raw local subscription over a stretch of driving, per LiDAR scan.
    ``sim/truth`` exists only in simulation: the deployed daemon's count is the total without it."""

    SIM_ONLY = ("sim/truth",)

    def __init__(self, bus: Any, scans_seen: dict[str, int]) -> None:
        self.counts: dict[str, list[int]] = {}
        self.scans_seen = scans_seen
        self.scans0 = scans_seen["n"]
        self.sub = bus.subscribe("**", None, maxsize=100000)
        self.task = asyncio.ensure_future(self._count())

    async def _count(self) -> None:
        async for topic, payload in self.sub.items():
            c = self.counts.setdefault(topic, [0, 0])
            c[0] += 1
            c[1] += len(payload)

    def close(self) -> None:
        self.scans = max(self.scans_seen["n"] - self.scans0, 1)
        self.sub.close()
        self.task.cancel()

    def per_scan(self) -> dict[str, tuple[float, float]]:
        """topic -> (messages per scan, bytes per message); ``health/*`` summed as one row."""
        rows: dict[str, list[int]] = {}
        for topic, (n, b) in self.counts.items():
            key = "health/*" if topic.startswith("health/") else topic
            r = rows.setdefault(key, [0, 0])
            r[0] += n
            r[1] += b
        return {t: (n / self.scans, b / n if n else 0.0) for t, (n, b) in rows.items()}

    def deployed_patterns(self) -> list[str]:
        """Every topic the daemon published but the sim-only ones, as one ``<first chunk>/**``
        pattern per first chunk of their names (``health/**``, ``scan/**``: ``a/**`` matches
        ``a`` too)."""
        firsts = {t.split("/", 1)[0] for t in self.counts if t not in self.SIM_ONLY}
        sim_only_firsts = {t.split("/", 1)[0] for t in self.SIM_ONLY}
        out = []
        for f in sorted(firsts):
            if f in sim_only_firsts:  # a chunk shared with a sim-only topic: its topics one by one
                out += sorted(t for t in self.counts if t.split("/", 1)[0] == f and t not in self.SIM_ONLY)
            else:
                out.append(f"{f}/**")
        return out

    def print(self) -> None:
        rows = sorted(self.per_scan().items(), key=lambda kv: -kv[1][0])
        total = sum(n for n, _ in dict(rows).values())
        deployed = sum(n for t, (n, _) in rows if t not in self.SIM_ONLY)
        print(f"  what the daemon sends a subscriber of every topic, per scan (over the {self.scans} scans of the "
              f"uncounted round trip): {total:.2f} messages, {deployed:.2f} without the sim-only "
              f"{', '.join(self.SIM_ONLY)}; the recorders of the legs ask for {' '.join(self.deployed_patterns())}", flush=True)
        for t, (n, size) in rows:
            print(f"    {t:<26} {n:6.2f} messages/scan {size:9.0f} bytes/message", flush=True)


TARGET_RATIO = 1.05  # the issue's "within 5 %" of the daemon without a recorder
CONFIDENCE = 0.95


def block_ratios(off: list[float], kind: list[float], legs_per_block: int = 2) -> list[float]:
    """Per block, the mean of a kind's legs over the mean of the no-recorder legs of the same block
    (a block is A B C C B A: each kind's two legs sit symmetric about its middle, so a load that
    drifts linearly within the block cancels); a block with a non-finite figure is left out."""
    out = []
    for b in range(min(len(off), len(kind)) // legs_per_block):
        o = off[legs_per_block * b:legs_per_block * (b + 1)]
        k = kind[legs_per_block * b:legs_per_block * (b + 1)]
        if all(math.isfinite(x) for x in o + k) and np.mean(o) > 0:
            out.append(float(np.mean(k) / np.mean(o)))
    return out


def ratio_summary(ratios: list[float], target: float = TARGET_RATIO, confidence: float = CONFIDENCE) -> dict:
    """The blocks' ratios against the target: median, mean and the two-sided Student t-interval of
    the mean over blocks (the blocks are the independent repeats; the legs within one share its
    load). PASS when the interval lies below ``target``, FAIL when above it, INCONCLUSIVE when it
    straddles it or there are fewer than two blocks."""
    from scipy import stats

    r = np.asarray(ratios, dtype=float)
    mean, median = float(np.mean(r)), float(np.median(r))
    if len(r) < 2:
        return {"mean": mean, "median": median, "low": math.nan, "high": math.nan, "verdict": "INCONCLUSIVE"}
    half = float(stats.t.ppf(0.5 + confidence / 2, len(r) - 1) * np.std(r, ddof=1) / math.sqrt(len(r)))
    low, high = mean - half, mean + half
    verdict = "PASS" if high < target else "FAIL" if low > target else "INCONCLUSIVE"
    return {"mean": mean, "median": median, "low": low, "high": high, "verdict": verdict}


def _threads_cpu_s() -> dict[str, float]:
    """CPU seconds of this process's threads, summed by name without its number (``tx`` for
    zenoh's transmit threads ``tx-N``, busy only while a remote session subscribes to what this
    process publishes; ``rx``, ``net``, ``app``, ``python`` the main thread, ...): which part of
    the daemon a recorder makes work."""
    import os
    import re

    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for tid in os.listdir("/proc/self/task"):
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
            fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        group = re.sub(r"[-_:]?\d+$", "", name) or name
        out[group] = out.get(group, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


class Sample(NamedTuple):
    """What had been spent when one ``pose`` arrived while driving."""

    arrived: float                      # clock time of the pose's arrival
    scan_stamp: float                   # the stamp of the scan it was computed from
    process_cpu_s: float                # this process: the daemon, the sim world, the bench
    loop_cpu_s: dict[str, float]        # the loop thread's CPU in the world's and the bench's callbacks (LoopCpu)
    recorder_cpu_s: float               # the recorder's process (0 without one)
    threads_cpu_s: dict[str, float] | None  # this process's threads by name (first and last counted scan only)
    published: int                      # messages this process had published
    scans: int                          # scans the LiDAR driver had published
    remote_batches: int = 0             # the bus's batches to other sessions so far (RemoteBatcher)


WORLD = "world"
BENCH = "bench"
_AMRD = Path(amrd.__file__).resolve().parent
_SIM_DIR = str(_AMRD / "sim") + "/"
_SIM_WORLD_SERVICE = str(_AMRD / "services" / "sim_world.py")
_BENCH_FILES = (str(Path(__file__).resolve()), str(_AMRD / "simulation.py"))


class LoopCpu:
    """The event-loop thread's CPU by owner: every callback the loop runs (a task's step, a
    reader's callback, a timer) is timed with ``time.thread_time`` and counted as the simulated
    world's (the ``sim_world`` service's tasks, the emulators' tasks and their pty callbacks:
    ``amrd.sim``), the bench's (its own tasks: ``drive_to_goal`` and the watchers), or neither
    (the daemon's). The world runs on the daemon's own loop thread, so no split by thread can
    take it out; this one, taken from the process's CPU, leaves the daemon's own: its services,
    zenoh's threads, the executors' threads, the loop itself. While installed (``with LoopCpu()
    as c:``), ``asyncio``'s ``Handle._run`` is wrapped (about 1 us a callback, the same in every
    leg)."""

    def __init__(self) -> None:
        self.cpu_s = {WORLD: 0.0, BENCH: 0.0}
        self._orig: Any = None

    def owner(self, callback: Any) -> str | None:
        own = getattr(callback, "__self__", None)
        if isinstance(own, asyncio.Task):
            if own.get_name().startswith(("sim_world", "supervise:sim_world", "lidar-emulator")):
                return WORLD
            code = getattr(own.get_coro(), "cr_code", None)
            file = code.co_filename if code is not None else ""
            if file.startswith(_SIM_DIR) or file == _SIM_WORLD_SERVICE:
                return WORLD
            return BENCH if file in _BENCH_FILES else None
        module = type(own).__module__ if own is not None else getattr(callback, "__module__", None) or ""
        return WORLD if module.startswith("amrd.sim.") else None

    def snapshot(self) -> dict[str, float]:
        return dict(self.cpu_s)

    def __enter__(self) -> LoopCpu:
        import asyncio.events

        self._orig = orig = asyncio.events.Handle._run
        cpu, owner, clock = self.cpu_s, self.owner, time.thread_time

        def timed_run(handle: Any) -> None:
            t0 = clock()
            try:
                orig(handle)
            finally:
                who = owner(handle._callback)
                if who is not None:
                    cpu[who] += clock() - t0

        asyncio.events.Handle._run = timed_run  # type: ignore[method-assign]
        return self

    def __exit__(self, *exc: object) -> None:
        import asyncio.events

        asyncio.events.Handle._run = self._orig  # type: ignore[method-assign]


def _leg_figures(samples: list[Sample], wheels: list[float], outcome: str, scan_rate_hz: float, min_scans: int = 1) -> dict:
    """A leg's figures per LiDAR scan: the CPU between the first and the last counted pose over
    the scans the LiDAR driver published in that time, not over the poses (fewer when the matcher
    skips scans on a loaded machine) nor over clock time (a starved LiDAR emulator makes fewer
    revolutions); ``poses_per_scan`` is the share of scans that made a pose, ``scans_per_s`` the
    scan rate achieved (``scan_rate_hz`` when nothing starves). ``cpu_ms_per_scan`` is the
    daemon's own: this process's CPU less the world's and the bench's callbacks on the loop
    (``LoopCpu``); ``process_ms_per_scan`` all of it. A leg of fewer than ``min_scans`` counted
    poses (it ended early: a goal refused on a stale pose after a stall) has no figures: a few
    poses around a stall say nothing of the daemon's cost per scan."""
    w = np.array(wheels)
    lat = []
    for b in samples[1:]:
        i = np.searchsorted(w, b.arrived)
        if i < len(w):
            lat.append(w[i] - b.scan_stamp)
    if len(samples) < max(2, min_scans + 1):
        return {"threads_ms_per_scan": {}, "outcome": outcome, "scans": 0, "lat": [], "poses_per_scan": math.nan,
                "scans_per_s": math.nan, **dict.fromkeys(("cpu_ms_per_scan", "process_ms_per_scan", "world_ms_per_scan",
                                                          "bench_ms_per_scan", "rec_ms_per_scan", "tx_ms_per_scan",
                                                          "msgs_per_scan", "cpu_per_world", "batches_per_scan"), math.nan),
                "lat_med_ms": math.nan}
    first, last = samples[0], samples[-1]
    n = max(last.scans - first.scans, 1)
    elapsed = last.arrived - first.arrived
    t0, t1 = first.threads_cpu_s, last.threads_cpu_s
    threads = {k: (t1.get(k, 0.0) - t0.get(k, 0.0)) * 1e3 / n for k in t1} if t0 is not None and t1 is not None else {}
    process = (last.process_cpu_s - first.process_cpu_s) * 1e3 / n
    world = (last.loop_cpu_s[WORLD] - first.loop_cpu_s[WORLD]) * 1e3 / n
    bench = (last.loop_cpu_s[BENCH] - first.loop_cpu_s[BENCH]) * 1e3 / n
    return {"threads_ms_per_scan": threads, "outcome": outcome, "scans": len(samples) - 1, "lat": lat,
            "poses_per_scan": (len(samples) - 1) / n, "scans_per_s": n / elapsed if elapsed > 0 else math.nan,
            "cpu_ms_per_scan": process - world - bench, "process_ms_per_scan": process,
            "world_ms_per_scan": world, "bench_ms_per_scan": bench,
            "cpu_per_world": (process - world - bench) / world if world > 0 else math.nan,
            "rec_ms_per_scan": (last.recorder_cpu_s - first.recorder_cpu_s) * 1e3 / n,
            "tx_ms_per_scan": threads.get("tx", 0.0) if threads else math.nan,
            "msgs_per_scan": (last.published - first.published) / n,
            "batches_per_scan": (last.remote_batches - first.remote_batches) / n,
            "lat_med_ms": float(np.median(lat) * 1e3) if lat else math.nan}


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


def _count_subscriber(endpoint: str, topics: list[str] | None = None) -> None:
    """A subscriber process of ``topics`` (every topic by default) that only counts (no
    recording): what a subscriber costs the publishing process, apart from what the subscriber
    itself does."""
    from amrd.bus import Bus

    async def main() -> None:
        bus = Bus.client(endpoint)
        subs = [bus.subscribe(t, None, maxsize=100000) for t in topics or ["**"]]
        print("subscribed", flush=True)
        n = 0

        async def count(sub: Any) -> None:
            nonlocal n
            async for _ in sub:
                n += 1

        counters = [asyncio.ensure_future(count(sub)) for sub in subs]
        await asyncio.to_thread(sys.stdin.read)
        for c in counters:
            c.cancel()
        print(n, flush=True)
        bus.close()

    asyncio.run(main())


async def _send_path_cost(rounds: int, seconds: float, max_payload_bytes: int | None = None) -> dict:
    """The daemon's bus traffic (the sim daemon's mix, measured with ``**``: ``mcu/feedback``, a
    450-byte message at 50 Hz, a 13.5 kB scan at 15 Hz, pose/odom/cmd topics, a 25 kB costmap at 5.6 Hz, a
    80 kB particle cloud at 5 Hz) published by a real ``Bus`` in this process, with and without a
    subscriber of every topic in another process (off/on alternating ``rounds`` times): this
    process's CPU per second in each state, i.e. zenoh's send path for one remote subscriber."""
    import subprocess

    from amrd.bus import Bus
    from amrd.config import config_from_dict

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = Bus(config_from_dict({"bus": {"listen": [endpoint], "multicast_scouting": False}}))
    mcu = ["mcu/feedback"]
    small = ["sim/truth", "cmd/vel/safe", "cmd/wheels", "cmd/vel/arbitrated", "cmd/vel/nav", "tracker/target", "pose", "odom"]
    # max_payload_bytes: the same messages cut to that size (what the count of messages costs, apart from their bytes)
    blob = {n: bytes(n if max_payload_bytes is None else min(n, max_payload_bytes)) for n in (180, 450, 13500, 25800, 80100)}
    sent = {"n": 0}

    async def publish(stop: asyncio.Event) -> None:
        k = 0
        while not stop.is_set():  # a 100 Hz tick: mcu every 2nd, the 18 Hz small topics every 5th ...
            if k % 2 == 0:
                for t in mcu:
                    bus.publish_bytes(t, blob[450])
                sent["n"] += len(mcu)
            if k % 5 == 0:
                for t in small:
                    bus.publish_bytes(t, blob[180])
                sent["n"] += len(small)
            if k % 7 == 0:
                bus.publish_bytes("scan", blob[13500])
                sent["n"] += 1
            if k % 18 == 0:
                bus.publish_bytes("costmap/obstacles", blob[25800])
                sent["n"] += 1
            if k % 20 == 0:
                bus.publish_bytes("amcl/particles", blob[80100])
                sent["n"] += 1
            k += 1
            await asyncio.sleep(0.01)

    stop = asyncio.Event()
    task = asyncio.ensure_future(publish(stop))
    per_state: dict[str, list[float]] = {"off": [], "on": []}
    rate = []
    try:
        await asyncio.sleep(1.0)
        for _ in range(rounds):
            for state in ("off", "on"):
                proc = None
                if state == "on":
                    proc = subprocess.Popen([sys.executable, "-c", "import bench.bench_record as b, sys; "
                                             f"b._count_subscriber({endpoint!r})"], cwd=REPO, stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, text=True)
                    await asyncio.to_thread(proc.stdout.readline)
                    await asyncio.sleep(0.5)
                c0, w0, n0 = time.process_time(), time.monotonic(), sent["n"]
                await asyncio.sleep(seconds)
                wall = time.monotonic() - w0
                per_state[state].append((time.process_time() - c0) / wall)
                rate.append((sent["n"] - n0) / wall)
                if proc is not None:
                    proc.communicate("", timeout=20)
    finally:
        stop.set()
        await task
        bus.close()
    return {"off": per_state["off"], "on": per_state["on"], "msgs_per_s": float(np.median(rate))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_record")
    p.add_argument("--blocks", type=int, default=4, help="blocks of six legs, A B C C B A (two legs of each kind a block, one daemon)")
    p.add_argument("--scans", type=int, default=150, help="scans counted per leg (its first, while driving)")
    p.add_argument("--kinds", default=",".join(DEFAULT_KINDS),
                   help=f"comma-separated leg kinds, 'off' first: {', '.join(KINDS)} (count: a subscriber that only counts)")
    p.add_argument("--no-daemon", action="store_true", help="only the writer, bridge and send-path figures")
    p.add_argument("--daemon-only", action="store_true", help="only the daemon's overhead (no writer, bridge, send-path figures)")
    args = p.parse_args(argv if argv is not None else sys.argv[1:])
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    if not kinds or kinds[0] != "off" or any(k not in KINDS for k in kinds) or len(set(kinds)) != len(kinds):
        p.error(f"--kinds: 'off' first, then distinct kinds of {', '.join(KINDS)}; got {args.kinds!r}")
    if not args.daemon_only:
        _other_figures()
    if args.no_daemon:
        return 0
    _daemon_overhead(args.blocks, args.scans, kinds)
    return 0


def _other_figures() -> None:
    bench_writer()
    print("== view: amrd view streaming a 15 Hz 1600-point scan and 5000 particles at 5 Hz to one Foxglove client")
    v = asyncio.run(_view_cpu(15.0))
    print(f"  bridge process CPU {v['cpu_share']:.3f} of one core (target < 0.10); {v['msgs_per_s']:.1f} messages/s, "
          f"{v['mb_per_s']:.2f} MB/s to the client")
    print("== send path: the daemon's message mix published by a real Bus, with and without a subscriber process "
          "of every topic that only counts (5 s per state, alternating), then the same messages cut to 200 bytes")
    for label, cap in (("the mix", None), ("cut to 200 B", 200)):
        sp = asyncio.run(_send_path_cost(3, 5.0, cap))
        extra = float(np.median(sp["on"]) - np.median(sp["off"]))
        print(f"  {label:<12}: publisher CPU without a subscriber {np.median(sp['off']) * 1e3:.1f} ms/s [{min(sp['off']) * 1e3:.1f}-"
              f"{max(sp['off']) * 1e3:.1f}], with {np.median(sp['on']) * 1e3:.1f} ms/s [{min(sp['on']) * 1e3:.1f}-"
              f"{max(sp['on']) * 1e3:.1f}] at {sp['msgs_per_s']:.0f} messages/s: one remote subscriber costs "
              f"{extra * 1e3:.1f} ms/s ({extra / sp['msgs_per_s'] * 1e6:.1f} us a message; {extra * 1e3 / 15:.2f} ms per 15 Hz scan)")


def _daemon_overhead(n_blocks: int, scans: int, kinds: list[str]) -> None:
    from amrd.log import configure_logging

    configure_logging("warning", "console", stream=sys.stderr)
    print(f"== record: one simulated daemon (15 Hz) driving {2 * n_blocks} legs of each kind, in {n_blocks} blocks A B C C B A: "
          "no recorder, `amrd record` (its own process, every topic, ROS 2 views), and the recorder service's "
          f"child command (rotating files, nice 10); up to {scans} scans counted per leg")
    with tempfile.TemporaryDirectory() as d:
        results = asyncio.run(_drive(2 * n_blocks, scans, Path(d), kinds))

    def spread(kind: str, key: str) -> tuple[float, float, float]:
        v = [r[key] for r in results[kind] if math.isfinite(r[key])]
        return (float(np.median(v)), float(np.min(v)), float(np.max(v))) if v else (math.nan,) * 3

    def latency(kind: str) -> tuple[float, float]:
        lat = np.concatenate([r["lat"] for r in results[kind]] or [np.zeros(0)]) * 1e3
        return (float(np.median(lat)), float(np.percentile(lat, 95))) if len(lat) else (math.nan, math.nan)

    for kind in kinds:
        tx = spread(kind, "tx_ms_per_scan")
        print(f"  {KINDS[kind]}: zenoh's tx threads in the daemon {tx[0]:.2f} [{tx[1]:.2f}-{tx[2]:.2f}] ms/scan "
              "(the part of the daemon's CPU that only a remote subscriber causes, apart from its puts)")
    groups = sorted({g for rs in results.values() for r in rs for g in r["threads_ms_per_scan"]})

    def thread_median(kind: str, group: str) -> float:
        return float(np.median([r["threads_ms_per_scan"].get(group, 0.0) for r in results[kind]])) if results[kind] else math.nan

    print(f"  the daemon's threads, CPU ms/scan, median of legs ({' / '.join(KINDS[k].strip() for k in kinds)}):")
    for g in groups:
        m = [thread_median(k, g) for k in kinds]
        if max(m) >= 0.05:
            print(f"    {g:<16} " + " ".join(f"{x:7.2f}" for x in m))
    print("  this process's CPU ms/scan, median of legs [min-max]: all of it = the daemon's own + the world's + the "
          "bench's callbacks on the loop thread (LoopCpu)")
    for kind in kinds:
        parts = [spread(kind, key) for key in ("process_ms_per_scan", "cpu_ms_per_scan", "world_ms_per_scan", "bench_ms_per_scan")]
        print(f"    {KINDS[kind]}: " + " = ".join([f"{parts[0][0]:.2f} [{parts[0][1]:.2f}-{parts[0][2]:.2f}]",
                                                   " + ".join(f"{x[0]:.2f} [{x[1]:.2f}-{x[2]:.2f}]" for x in parts[1:])]))
    off_cpu = spread("off", "cpu_ms_per_scan")
    off_lat = latency("off")
    print(f"  daemon's own CPU ms/scan, median of legs [min-max]: no recorder {off_cpu[0]:.2f} [{off_cpu[1]:.2f}-{off_cpu[2]:.2f}]")
    others = [k for k in kinds if k != "off"]
    for kind in others:
        c = spread(kind, "cpu_ms_per_scan")
        r = spread(kind, "rec_ms_per_scan")
        lat = latency(kind)
        print(f"  {KINDS[kind]}: daemon CPU {c[0]:.2f} [{c[1]:.2f}-{c[2]:.2f}] ms/scan (ratio {c[0] / off_cpu[0]:.3f}); "
              f"scan-to-wheels median {lat[0]:.1f} ms (ratio {lat[0] / off_lat[0]:.3f}), p95 {lat[1]:.1f} "
              f"(no recorder {off_lat[0]:.1f} / {off_lat[1]:.1f}); the recorder's own CPU {r[0]:.2f} ms/scan "
              "(target ratios <= 1.05)")
    blocks = len(results["off"]) // 2
    print(f"  per block of six legs, each kind's mean / the no-recorder legs' mean: the blocks' ratios, their median, "
          f"the mean ratio with its {CONFIDENCE:.0%} t-interval over the {blocks} blocks, against the "
          f"{TARGET_RATIO - 1:.0%} target (PASS: the interval's upper end under {TARGET_RATIO:.2f}; FAIL: its lower end over it)")
    verdicts = []
    for kind in others:
        for key, label, judged in (("cpu_per_world", "daemon CPU / world CPU", True), ("lat_med_ms", "scan-to-wheels median", True),
                                   ("cpu_ms_per_scan", "daemon CPU/scan (raw)", False),
                                   ("process_ms_per_scan", "process CPU/scan", False),
                                   ("world_ms_per_scan", "world CPU/scan", False)):
            ratios = block_ratios([r[key] for r in results["off"]], [r[key] for r in results[kind]])
            if not ratios:
                continue
            s = ratio_summary(ratios)
            if judged:
                verdicts.append(s["verdict"])
            print(f"  {KINDS[kind]}: {label:<22} blocks {', '.join(f'{x:.3f}' for x in ratios)}; median {s['median']:.3f}; "
                  f"mean {s['mean']:.3f} [{s['low']:.3f}, {s['high']:.3f}] -> "
                  + (s["verdict"] if judged else "not judged"))
    print("  (judged: the daemon's CPU per scan over the world's in the same leg. The world's work per scan is the same "
          "in every leg and runs on the daemon's own thread, so the machine's speed, which moves both by 15-30 % between "
          "legs at a load under 1, cancels in it; the world's own ratio, printed above, is what the recorder's process "
          "beside the daemon does to a fixed workload, which that normalisation takes out too)")
    if verdicts:
        overall = "FAIL" if "FAIL" in verdicts else "PASS" if all(v == "PASS" for v in verdicts) else "INCONCLUSIVE"
        print(f"  recorder overhead within {TARGET_RATIO - 1:.0%} ({len(verdicts)} intervals over {blocks} blocks): {overall}")

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
