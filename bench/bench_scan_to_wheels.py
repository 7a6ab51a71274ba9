"""Scan to wheels before and after the generated codec was replaced, in one locked run.

Before: commit ``BEFORE_ONE_CODEC`` (``bench/history.py``: the generated codec and the bus's
hand-written waiter); after: this tree. Each round runs one tree's own simulated daemon
(``sim_daemon()``, ``etc/sim.yaml``, 15 Hz scans, time scale 1) driving legs in the seed room
(from the start to (3.8, 2.8), then back) until ``MIN_SCANS`` scans were driven, the rounds
alternating before / after / after /
before, so drift of the shared machine hits both alike. Per scan while driving, as
``bench_record`` measures it: from the scan's stamp to the first ``cmd/wheels`` after the
``pose`` computed from that scan arrived (the i2c_writer publishes ``cmd/wheels`` once the duty
cycles are written on the simulated I2C bus): the whole chain, LiDAR bytes -> driver -> ``scan``
-> scan matcher -> ``odom`` -> AMCL service -> ``pose`` -> controller (its next tick) -> arbiter
-> collision monitor -> i2c_writer -> I2C write. Also this process's CPU per scan (the daemon,
the simulated world and the emulators: what the robot's computer spends). Figures only; run:
``python -m bench scan_to_wheels`` (about 5 min on a loaded machine: each round starts a daemon,
and the old tree compiles its kernels afresh). The two trees differ by all that came after the
codec's replacement too, not the codec alone.

One locked run on a quiet machine (03:25 UTC, load 0.5-0.8 in every round), before b8f8362
against after 4b69854 (round medians 104.0 / 102.7 ms before, 106.2 / 106.2 after):

    quiet (load 0.5-0.8)           before    after   after/before
    scans                            1162     1159
    scan to wheels median (ms)      103.8    106.2    1.02
    p90 (ms)                        123.7    123.4    1.00
    p99 (ms)                        137.5    140.2    1.02
    CPU per scan (ms)                29.1     27.9    0.96

Two locked runs, the 2-core machine loaded by the other sessions' scenario runs and tests;
before b8f8362 against after dc0a010 (run 1) and afb5356 (run 2):

    run 2 (00:29 UTC, load 13-14)  before    after   after/before
    scans                            1171     1210
    scan to wheels median (ms)      120.8    124.9    1.03
    p90 (ms)                        174.4    254.7    1.46
    p99 (ms)                        377.3    714.1    1.89
    CPU per scan (ms)                26.4     24.5    0.93
    run 1 (00:20 UTC, load 8-14)   before    after   after/before
    scans                             619     1225    (a "before" leg failed after 10 scans)
    scan to wheels median (ms)      132.6    124.4    0.94
    p90 (ms)                        297.3    292.5    0.98
    p99 (ms)                        840.3   1371.7    1.63
    CPU per scan (ms)                20.7     23.6    1.14

The median moves within the noise between runs (x0.94-1.03) and so does CPU per scan (x0.93-1.14):
the codec's 0.14 ms cold per scan (``bench_codec_history``) is 0.1 % of a chain that waits ~120 ms
on a loaded machine. The tails were higher after in both loaded runs (p99 x1.6-1.9); the quiet
run (p99 137.5 -> 140.2 ms, x1.02) shows they were the loaded machine's scheduler, not the tree.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.history import BEFORE_ONE_CODEC, checkout, rev_label, run_tree  # noqa: E402

ROUNDS = ("before", "after", "after", "before")

# Run inside each tree (its own amrd): one daemon, the legs, per-scan latencies and CPU as JSON.
DRIVE = r"""
import asyncio, json, math, sys, time
import numpy as np
from amrd.config import load_config
from amrd.messages.types import Pose, WheelCommand
from amrd.simulation import drive_to_goal, sim_daemon

async def main():
    config = load_config("etc/sim.yaml")
    config.sim.time_scale = 1.0
    config.sim.lidar.scan_rate_hz = 15.0
    config.logging.level = "warning"
    start = (config.sim.start.x_m, config.sim.start.y_m)
    lat, cpu, scans, outcomes = [], 0.0, 0, []
    async with sim_daemon(config) as run:
        clock = run.clock
        poses = run.bus.subscribe("pose", Pose, maxsize=10000)
        wheels_sub = run.bus.subscribe("cmd/wheels", WheelCommand, maxsize=10000)
        samples, wheels, state = [], [], {"driving": False}

        async def take_poses():
            async for p in poses:
                if state["driving"]:
                    samples.append((clock.now(), p.stamp, time.process_time()))

        async def take_wheels():
            async for _ in wheels_sub:
                wheels.append(clock.now())

        tasks = [asyncio.ensure_future(take_poses()), asyncio.ensure_future(take_wheels())]
        try:
            k = 0
            # legs until enough scans were driven (a leg that fails early, e.g. stopped on stale
            # poses on a loaded machine, is followed by another), at most four
            while scans < int(sys.argv[1]) and k < 4:
                samples.clear()
                state["driving"] = True
                r = await drive_to_goal(run, (3.8, 2.8) if k % 2 == 0 else start, timeout_s=120.0, localize_timeout_s=60.0)
                state["driving"] = False
                outcomes.append(r.outcome if r.succeeded else f"{r.outcome} ({r.reason})")
                k += 1
                w = np.array(wheels)
                for arrived, stamp, _ in samples[1:]:
                    i = int(np.searchsorted(w, arrived))
                    if i < len(w):
                        lat.append((w[i] - stamp) * 1e3)
                if len(samples) > 1:
                    cpu += samples[-1][2] - samples[0][2]
                    scans += len(samples) - 1
        finally:
            for t in tasks:
                t.cancel()
    print(json.dumps({"lat_ms": lat, "cpu_s": cpu, "scans": scans, "outcomes": outcomes}))

asyncio.run(main())
"""

MIN_SCANS = 400  # per round: most of one leg (27 s of driving)


def drive(tree: Path) -> dict:
    return json.loads(run_tree(tree, ["-c", DRIVE, str(MIN_SCANS)], timeout=400.0).strip().splitlines()[-1])


def main() -> int:
    import os

    before = rev_label(BEFORE_ONE_CODEC)
    after = rev_label("HEAD")
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with checkout(BEFORE_ONE_CODEC, extra=("etc",)) as old:
        trees = {"before": old, "after": REPO}
        for k in ROUNDS:
            r = drive(trees[k])
            runs[k].append(r)
            print(f"  {k:<6} round: {len(r['lat_ms'])} scans, median {np.median(r['lat_ms']):.1f} ms, "
                  f"{r['cpu_s'] * 1e3 / max(r['scans'], 1):.1f} ms CPU/scan, {r['outcomes']}, "
                  f"load {os.getloadavg()[0]:.1f}", flush=True)
    print(f"before: {before} (generated codec)   after: {after} (one encoder, one decoder)")
    print(f"  {'':<28}{'before':>10}{'after':>10}{'after/before':>14}")
    rows = {}
    for k, rs in runs.items():
        lat = np.concatenate([r["lat_ms"] for r in rs])
        rows[k] = {"scans": len(lat), "median": float(np.median(lat)), "p90": float(np.percentile(lat, 90)),
                   "p99": float(np.percentile(lat, 99)),
                   "cpu": sum(r["cpu_s"] for r in rs) * 1e3 / max(sum(r["scans"] for r in rs), 1)}
    labels = {"scans": "scans", "median": "scan to wheels median (ms)", "p90": "p90 (ms)", "p99": "p99 (ms)",
              "cpu": "CPU per scan (ms)"}
    for key, label in labels.items():
        b, a = rows["before"][key], rows["after"][key]
        ratio = f"{a / b:14.2f}" if key != "scans" else ""
        print(f"  {label:<28}{b:10.1f}{a:10.1f}{ratio}" if key != "scans" else f"  {label:<28}{b:10d}{a:10d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
