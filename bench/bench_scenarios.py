"""The shipped scenarios (``etc/scenarios/*.yaml``), each driven over several seeds in the whole
simulated robot, with the result JSON of every drive and a verdict per scenario.

Each scenario file's header comments give its run (``amrd.sim.obstacles.scenario_run``): the map
(the true world's and the robot's; the obstacles are in the true world only), the start (also
AMCL's initial pose), the goals in order (several: trips one after the other in one daemon) and
the expected outcome (``succeeded``, or ``failed REASON``). For every seed and goal the daemon
(``etc/sim.yaml``, every service) drives with ``amrd.simulation.drive_to_goal`` and the result
JSON (``result_json``: outcome, reason, reached, drive_time_s, path_length_m, collisions,
contacts_total, min_clearance_static_m, min_clearance_obstacles_m, replans, stops) is printed
as one line, with the largest localization error against the truth during the drive. A scenario
passes when every drive has the expected outcome (and reason), no collision, the true robot at
the goal when it succeeded, and (``# loc_tolerance_m:``) the localization error within tolerance.

Run: ``python -m bench scenarios`` (every file, 5 seeds; ``AMRD_BENCH_SCENARIOS=crossing,head_on``,
``AMRD_BENCH_SEEDS=N``, ``AMRD_BENCH_FIRST_SEED=K``, ``AMRD_BENCH_TIME_SCALE=S``,
``AMRD_BENCH_GOAL_TIMEOUT_S=T`` and ``AMRD_BENCH_MAX_GOALS=G`` narrow it), or
``python bench/bench_scenarios.py [--seeds N] [--time-scale S] [NAME ...]`` (NAME: part of a file name).
These are long runs (a trip is sim seconds to minutes, at the time scale the machine keeps up with).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "etc" / "scenarios"


def scenario_config(path: Path, seed: int, time_scale: float):
    from amrd.config import load_config
    from amrd.paths import resolve_data_path
    from amrd.sim.obstacles import load_scenario, scenario_run

    run = scenario_run(path)
    cfg = load_config(resolve_data_path("etc/sim.yaml"))
    cfg.logging.level = "error"
    cfg.bus.listen = [f"tcp/127.0.0.1:{_free_port()}"]
    cfg.sim.map_file = cfg.map_server.map_file = resolve_data_path(run["map"])
    x, y, th = run["start"]
    for section, (kx, ky, kt) in ((cfg.sim.start, ("x_m", "y_m", "theta_rad")),
                                  (cfg.amcl.initial_pose, ("x_m", "y_m", "theta_rad"))):
        setattr(section, kx, x)
        setattr(section, ky, y)
        setattr(section, kt, th)
    cfg.sim.seed = seed
    cfg.amcl.seed = seed
    cfg.sim.time_scale = time_scale
    cfg.sim.obstacles = load_scenario(path)
    return cfg, run


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def run_scenario(path: Path, seed: int, time_scale: float, timeout_s: float, inspect=None,
                       max_goals: int = 0) -> list[dict]:
    """Every goal of the scenario in one daemon; one result dict per goal (the result JSON plus
    ``goal``, ``seed``, ``max_loc_error_m``). The world's figures (collisions, clearances, path
    length) count from the start of the daemon, over the trips so far. ``inspect(sim, goal,
    result)``, optional, is called after each drive (tests read the truth there)."""
    from amrd.simulation import drive_to_goal, result_json, sim_daemon

    cfg, run = scenario_config(path, seed, time_scale)
    out = []
    async with sim_daemon(cfg) as sim:
        for goal in run["goals"][: max_goals or None]:
            res = await drive_to_goal(sim, goal, timeout_s=timeout_s, localize_timeout_s=60.0)
            t_wait = sim.clock.now()
            # a large map (the hospital floor) takes the planner seconds to take in: ask again
            while res.refused and res.reason == "no_map" and sim.clock.now() - t_wait < 60.0:
                await sim.clock.sleep(2.0)
                res = await drive_to_goal(sim, goal, timeout_s=timeout_s, localize_timeout_s=60.0)
            doc = result_json(res, sim, goal)
            errs = [e for _t, e, _v in res.samples if math.isfinite(e)]
            doc.update(goal=list(goal), seed=seed, max_loc_error_m=round(max(errs), 3) if errs else None)
            out.append(doc)
            if inspect is not None:
                inspect(sim, goal, res)
            if res.reason in ("not_localized", "service_failed") or doc["collisions"]:
                break  # the rest of the trips would say nothing more
    return out


def verdict(run: dict, docs: list[dict]) -> tuple[bool, str]:
    want, want_reason = run["expect"], run["expect_reason"]
    bad = []
    for d in docs:
        if d["collisions"]:
            bad.append(f"seed {d['seed']} goal {d['goal']}: {d['collisions']} collision(s)")
        if d["outcome"] != want or (want_reason and d["reason"] != want_reason):
            bad.append(f"seed {d['seed']} goal {d['goal']}: {d['outcome']} {d['reason']}".rstrip())
        elif want == "succeeded" and not d.get("reached"):
            bad.append(f"seed {d['seed']} goal {d['goal']}: succeeded but the true robot is not at the goal")
        tol = run.get("loc_tolerance_m")
        if tol is not None and (d.get("max_loc_error_m") is None or d["max_loc_error_m"] > tol):
            bad.append(f"seed {d['seed']} goal {d['goal']}: localization error {d.get('max_loc_error_m')} m > {tol} m")
    if len(docs) < len(run["goals"]):
        bad.append(f"only {len(docs)} of {len(run['goals'])} goals driven")
    return not bad, "; ".join(bad)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    env = os.environ
    p.add_argument("names", nargs="*", default=[n for n in env.get("AMRD_BENCH_SCENARIOS", "").split(",") if n],
                   help="part of a scenario file name (default: all)")
    p.add_argument("--seeds", type=int, default=int(env.get("AMRD_BENCH_SEEDS", "5")))
    p.add_argument("--first-seed", type=int, default=int(env.get("AMRD_BENCH_FIRST_SEED", "1")))
    p.add_argument("--time-scale", type=float, default=float(env.get("AMRD_BENCH_TIME_SCALE", "1.0")))
    p.add_argument("--timeout", type=float, default=float(env.get("AMRD_BENCH_GOAL_TIMEOUT_S", "240")),
                   help="sim seconds per goal")
    p.add_argument("--max-goals", type=int, default=int(env.get("AMRD_BENCH_MAX_GOALS", "0")),
                   help="drive at most this many of a scenario's goals (0: all)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    from amrd.sim.obstacles import scenario_run

    files = sorted(f for f in SCENARIOS.glob("*.yaml") if not args.names or any(n in f.name for n in args.names))
    print(f"scenarios: {len(files)} file(s), {args.seeds} seed(s) each, time scale {args.time_scale:g}")
    summary = []
    for f in files:
        run = scenario_run(f)
        docs = []
        t0 = time.monotonic()
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            try:
                got = asyncio.run(run_scenario(f, seed, args.time_scale, args.timeout, max_goals=args.max_goals))
            except Exception as exc:  # a crash of one run is a failed run, not the end of the bench
                got = [{"outcome": "error", "reason": type(exc).__name__, "detail": str(exc)[:200], "goal": None,
                        "seed": seed, "collisions": 0}]
            for d in got:
                print(f"  {f.stem} {json.dumps(d, separators=(',', ':'))}", flush=True)
            docs += got
        if args.max_goals:
            run = {**run, "goals": run["goals"][: args.max_goals]}
        ok, why = verdict(run, docs)
        drives = [d for d in docs if d.get("outcome") != "error"]
        summary.append((f.stem, ok, why, drives, time.monotonic() - t0))
    print("summary (expected outcome and no collision on every drive):")
    for name, ok, why, drives, wall in summary:
        def agg(key, fn):
            vals = [d[key] for d in drives if isinstance(d.get(key), (int, float))]
            return fn(vals) if vals else float("nan")
        print(f"  {name:28s} {'PASS' if ok else 'FAIL'}  drives {len(drives)}, collisions {agg('collisions', sum)}, "
              f"contacts {agg('contacts_total', sum)}, min clearance static {agg('min_clearance_static_m', min):.3f} m / "
              f"obstacles {agg('min_clearance_obstacles_m', min):.3f} m, replans {agg('replans', sum)}, "
              f"stops {agg('stops', sum)}, mean drive {agg('drive_time_s', lambda v: sum(v) / len(v)):.1f} s, "
              f"max loc error {agg('max_loc_error_m', max):.3f} m, wall {wall:.0f} s" + (f"\n      {why}" if why else ""))
    return 0 if all(ok for _n, ok, _w, _d, _t in summary) else 1


if __name__ == "__main__":
    sys.exit(main())
