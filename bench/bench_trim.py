"""``malloc_trim`` on the daemon's event loop or in a thread: what each costs the loop.

The daemon trims every ``allocator.trim_period_s`` (10 s) from its health loop; the call and the
arena statistics read after it (``malloc_info``, ``mallinfo2``: each walks every arena's free
lists under its lock) run on the event loop, which also runs the 20 Hz controller. In a thread,
ctypes releases the GIL for the call, so the loop runs on, but glibc holds each arena's lock while
it trims that arena: the loop's next ``malloc`` from that arena waits for it. Which is the better
is a measurement, not an argument.

The simulated daemon (``etc/sim.yaml``, as the soak builds it) drives legs back and forth in the
seed room while the soak's attacker sends garbage, oversized payloads and bad goals (the heap
the soak's trims see: about 10 MB freed between two trims). The daemon's own trim is off; the
bench trims every ``--period-s`` (10) in the mode of the turn, the modes in ABBA order (``loop``:
as the daemon did, on the loop; ``thread``: ``asyncio.to_thread``), and half-way between two trims
it takes a window with no trim (``none``: what the loop's own work costs it). Each window, a
probe on the loop asks to run every millisecond for ``--window-ms`` (60): the lateness of its
first tick is how long the loop could run nothing once the trim began, its largest in the window
what the loop's other work (scan matching, AMCL: callbacks of 10-30 ms) adds. Printed per mode:
both, median, 90th percentile and the largest, the trim's own duration and the MB it gave back;
and the ratio of each mode's medians to the no-trim windows' of the same run.

``python -m bench trim`` (about 6 minutes: ``--trims 32``); ``python bench/bench_trim.py --trims N``.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run as a script
    sys.path.insert(0, str(REPO))

from amrd import allocator  # noqa: E402
from amrd.bus import free_tcp_port  # noqa: E402
from bench.bench_soak import ATTACKER  # noqa: E402


def trim_and_note(trimmer: allocator.Trimmer) -> tuple[float, float]:
    """What the daemon's health loop does at a trim: ``malloc_trim(0)`` and the arena statistics;
    returns the seconds the whole took and the MB the trim gave back."""
    t0 = time.perf_counter()
    released, _took, _after = allocator.trim()
    trimmer.note_arenas()
    return time.perf_counter() - t0, released / 1e6


async def probe(window_s: float, step_s: float = 0.001) -> tuple[float, float]:
    """A callback asked for every ``step_s`` over ``window_s``: the lateness of the first (how long
    the loop could run nothing after the window began) and the largest in the window (s)."""
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    late: list[float] = []
    end = loop.time() + window_s

    def tick(due: float) -> None:
        now = loop.time()
        late.append(now - due)
        if now >= end:
            done.set_result(None)
        else:
            loop.call_at(now + step_s, tick, now + step_s)

    first = loop.time() + step_s
    loop.call_at(first, tick, first)
    await done
    return late[0], max(late)


async def trim_windows(args: argparse.Namespace, stop: asyncio.Event, out: dict[str, list]) -> None:
    """Every ``period_s`` a trim in the turn's mode (ABBA) with a probe window; half-way between
    two trims a window without one."""
    trimmer = allocator.Trimmer(0.0)
    order = ["loop", "thread", "thread", "loop"]
    k = 0
    while not stop.is_set() and k < args.trims:
        await asyncio.sleep(args.period_s / 2)
        out["none"].append((*await probe(args.window_ms / 1e3), float("nan"), float("nan")))
        await asyncio.sleep(args.period_s / 2)
        mode = order[k % 4]
        window = asyncio.ensure_future(probe(args.window_ms / 1e3))
        await asyncio.sleep(0)  # the probe's first tick is scheduled before the trim starts
        if mode == "loop":
            took, released = trim_and_note(trimmer)
        else:
            took, released = await asyncio.to_thread(trim_and_note, trimmer)
        out[mode].append((*await window, took, released))
        k += 1
    stop.set()


async def drive(args: argparse.Namespace) -> dict[str, list]:
    from amrd.cli import sim as sim_cli
    from amrd.config.allocator import AllocatorConfig
    from amrd.simulation import drive_to_goal, sim_daemon

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    parser = argparse.ArgumentParser()
    sim_cli.add_arguments(parser)
    ns = parser.parse_args(["--listen", endpoint, "--time-scale", str(args.time_scale)])
    shipped = AllocatorConfig()
    config = sim_cli.build_config(ns).model_copy(update={"allocator": {**shipped.model_dump(), "trim_period_s": 0.0}})
    legs = [(3.8, 2.8), (config.sim.start.x_m, config.sim.start.y_m)]
    out: dict[str, list] = {"loop": [], "thread": [], "none": []}
    outcomes: dict[str, int] = {}
    async with sim_daemon(config) as run:
        first = await drive_to_goal(run, legs[0], timeout_s=240.0)  # numba warm, localized
        outcomes[f"warm-up {first.outcome}"] = 1
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
        attacker = subprocess.Popen([sys.executable, "-c", ATTACKER, endpoint, "3600", "garbage"], env=env,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        stop = asyncio.Event()
        windows = asyncio.ensure_future(trim_windows(args, stop, out))
        try:
            k = 1
            while not stop.is_set():
                r = await drive_to_goal(run, legs[k % 2], timeout_s=240.0)
                outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
                k += 1
                if r.collision:
                    break
            await windows
        finally:
            stop.set()
            windows.cancel()
            attacker.terminate()
            try:
                attacker.wait(10)
            except subprocess.TimeoutExpired:
                attacker.kill()
    out["outcomes"] = [outcomes]
    return out


def main(argv: list[str] | None = None) -> int:
    from amrd.log import configure_logging

    p = argparse.ArgumentParser(prog="bench_trim")
    p.add_argument("--trims", type=int, default=32, help="trims in all (half on the loop, half in a thread)")
    p.add_argument("--period-s", type=float, default=10.0, help="between two trims (s): the daemon's allocator.trim_period_s")
    p.add_argument("--window-ms", type=float, default=60.0, help="the probe's window from the trim's start (ms)")
    p.add_argument("--time-scale", type=float, default=2.0, help="the sim clock, as the soak runs it")
    args = p.parse_args(argv if argv is not None else [])
    if not allocator.available():
        print("== trim: not glibc's malloc: nothing to measure")
        return 0
    shipped = __import__("amrd.config.allocator", fromlist=["AllocatorConfig"]).AllocatorConfig()
    allocator.apply_policy(shipped.arena_max, shipped.mmap_threshold_kb * 1024, shipped.trim_threshold_kb * 1024)
    configure_logging("error", "console", stream=sys.stderr)
    print(f"== trim: malloc_trim(0) and the arena statistics every {args.period_s:g} s on the event loop or in a thread, "
          f"the simulated daemon driving under the soak's garbage; load {os.getloadavg()[0]:.2f}", flush=True)
    r = asyncio.run(drive(args))
    print(f"  legs: {r['outcomes'][0]}; load at the end {os.getloadavg()[0]:.2f}")
    base_first = float(np.median([w[0] for w in r["none"]])) * 1e3 if r["none"] else float("nan")
    base_worst = float(np.median([w[1] for w in r["none"]])) * 1e3 if r["none"] else float("nan")
    for mode in ("none", "loop", "thread"):
        first = np.array([x[0] for x in r[mode]]) * 1e3
        worst = np.array([x[1] for x in r[mode]]) * 1e3
        if not len(first):
            continue
        line = (f"  {mode:>6}: {len(first)} windows; the loop's first tick late by median {np.median(first):.2f} ms "
                f"(p90 {np.percentile(first, 90):.2f}, max {first.max():.2f}); its worst in {args.window_ms:g} ms median "
                f"{np.median(worst):.2f} ms (p90 {np.percentile(worst, 90):.2f}, max {worst.max():.2f})")
        if mode != "none":
            took = np.array([x[2] for x in r[mode]]) * 1e3
            rel = np.array([x[3] for x in r[mode]])
            line += (f"; the trim and statistics took {np.median(took):.2f} ms median ({took.max():.2f} max) and gave back "
                     f"{np.median(rel):.1f} MB median; medians x{np.median(first) / base_first:.2f} (first tick), "
                     f"x{np.median(worst) / base_worst:.2f} (worst) the no-trim windows'")
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
