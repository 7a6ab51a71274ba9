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

A scenario's header may also give ``# time_scale: S`` (the sim time scale it runs at unless
``--time-scale`` says otherwise) and ``# set: KEY=VALUE ...`` (config overrides, e.g. the hospital
floor's ``controller.law=rpp``). Every drive also reports whether the world kept up with the time
scale (``max_step_gap_s``, ``min_real_time_factor`` from ``health/sim_world``); the summary is one
Markdown table row per scenario (seeds, outcomes, collisions, contacts, clearances, replans,
stops, drive times, the largest localization error, the largest physics step gap, late drives).

Run: ``python -m bench scenarios --timeout 7200`` (every file, 5 seeds;
``AMRD_BENCH_SCENARIOS=crossing,head_on``, ``AMRD_BENCH_SEEDS=N``, ``AMRD_BENCH_FIRST_SEED=K``,
``AMRD_BENCH_TIME_SCALE=S``, ``AMRD_BENCH_GOAL_TIMEOUT_S=T`` and ``AMRD_BENCH_MAX_GOALS=G`` narrow it), or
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

import numpy as np

from amrd.bus import free_tcp_port

REPO = Path(__file__).resolve().parent.parent
SCENARIOS = REPO / "etc" / "scenarios"


def scenario_config(path: Path, seed: int, time_scale: float | None = None):
    """The daemon's config for one run of a scenario and its run (``scenario_run``); a
    ``time_scale`` of None takes the scenario's own (``# time_scale:``, else 1)."""
    from amrd.config import config_from_dict, load_config
    from amrd.experiment.setup import set_dotted
    from amrd.paths import resolve_data_path
    from amrd.sim.obstacles import load_scenario, scenario_run

    run = scenario_run(path)
    if time_scale is None:
        time_scale = run["time_scale"] or 1.0
    cfg = load_config(resolve_data_path("etc/sim.yaml"))
    if run["overrides"]:
        d = cfg.model_dump(mode="python")
        for key, value in run["overrides"].items():
            set_dotted(d, key, value)
        cfg = config_from_dict(d, source=f"{path.name} '# set:' overrides")
    cfg.logging.level = "error"
    cfg.bus.listen = [f"tcp/127.0.0.1:{free_tcp_port()}"]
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


#: A physics step gap (sim seconds) beyond this means the world or the daemon fell behind the
#: time scale: the robot travels on its last command while nothing is sensed (20 physics steps,
#: 1.5 scan periods).
LATE_STEP_GAP_S = 0.1


#: Goal refusals that say "not yet" rather than "no" (the planner still taking in the map, a stale
#: pose, a navigator that has not had the pose the bench saw localized, a plan query that timed
#: out on a loaded machine): the bench asks again for up to 60 sim s.
RETRY_REFUSALS = ("no_map", "map_loading", "stale_pose", "no_pose", "no_planner")


class KeepUp:
    """The sim world's own gauges (``health/sim_world``: ``max_step_gap_s``, ``real_time_factor``,
    reset every wall second), sampled during a drive: did the world keep up with the time scale.
    Only a window that began in the drive counts: the one open when the goal was sent holds the
    daemon's start-up (its services' first calls, on the world's event loop) before the drive."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self.max_step_gap_s = 0.0
        self.min_real_time_factor = math.inf
        self._next = 0.0
        self._since = sim.clock.now()

    def sample(self, t: float, *_args) -> None:
        if t < self._next:
            return
        c = self.sim.daemon.health().get("sim_world", {}).get("counters", {})
        if float(c.get("gauge_window_start_s", -math.inf)) < self._since:
            return
        self._next = t + 0.5
        gap, rtf = c.get("max_step_gap_s"), c.get("real_time_factor")
        if isinstance(gap, (int, float)):
            self.max_step_gap_s = max(self.max_step_gap_s, float(gap))
        if isinstance(rtf, (int, float)) and rtf > 0:
            self.min_real_time_factor = min(self.min_real_time_factor, float(rtf))


class Trace:
    """A drive's timeline for explaining what happened (``--trace DIR``): the true robot and the
    obstacles at every poll of the drive, and every ``scan`` (its stamp and end),
    ``cmd/vel/arbitrated``, ``cmd/vel/safe``, ``collision_monitor/state`` and ``cmd/wheels`` (what
    the i2c_writer wrote) as it arrived, each with the sim time and the wall time. One JSON
    object a line, written by ``save``."""

    def __init__(self, sim) -> None:
        from amrd.messages.types import CollisionState, LaserScan, VelocityCommand, WheelCommand

        self.sim = sim
        self.events: list[dict] = []
        self._subs = {"scan": sim.bus.subscribe("scan", LaserScan, maxsize=None),
                      "arbitrated": sim.bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=None),
                      "safe": sim.bus.subscribe("cmd/vel/safe", VelocityCommand, maxsize=None),
                      "monitor": sim.bus.subscribe("collision_monitor/state", CollisionState, maxsize=None),
                      "wheels": sim.bus.subscribe("cmd/wheels", WheelCommand, maxsize=None)}
        self._tasks = [asyncio.ensure_future(self._pump(k, sub)) for k, sub in self._subs.items()]

    def _rec(self, kind: str, **fields) -> None:
        fields.update(kind=kind, t=round(self.sim.clock.now(), 4), wall=round(time.monotonic(), 4))
        self.events.append(fields)

    async def _pump(self, kind: str, sub) -> None:
        def num(v):
            return round(float(v), 4) if math.isfinite(v) else None

        async for m in sub:
            if kind == "scan":
                self._rec(kind, stamp=num(m.stamp), end=num(m.stamp + m.scan_time), points=len(m.range))
            elif kind == "monitor":
                self._rec(kind, state=m.state, zone=m.zone, closest_m=num(m.closest_distance_m), closest_x=num(m.closest_x_m),
                          closest_y=num(m.closest_y_m), ttc_s=num(m.time_to_collision_s), scale=num(m.scale), reason=m.reason)
            elif kind == "wheels":
                self._rec(kind, stamp=num(m.stamp), dc_right=num(m.dc_right), dc_left=num(m.dc_left), enabled=m.enabled)
            else:
                self._rec(kind, stamp=num(m.stamp), v=num(m.v_mps), omega=num(m.omega_radps), enabled=m.enabled,
                          source=m.source, reason=m.reason)

    def sample(self, t: float, fb, _res) -> None:
        world = self.sim.world
        st = world.state
        rows = world.obstacles.truth_rows(st.t) if len(world.obstacles) else np.zeros((0, 7))
        self._rec("truth", world_t=round(st.t, 4), x=round(st.x, 4), y=round(st.y, 4), theta=round(st.theta, 4),
                  v=round(st.v, 4), omega=round(st.omega, 4), nav=fb.state if fb is not None else None,
                  obstacles=[[int(r[0]), round(float(r[2]), 3), round(float(r[3]), 3)] for r in rows])

    def save(self, path: Path) -> None:
        for task in self._tasks:
            task.cancel()
        for sub in self._subs.values():
            sub.close()
        with open(path, "w") as f:
            for e in self.events:
                f.write(json.dumps(e, separators=(",", ":")) + "\n")


def _collision_event(sim) -> dict | None:
    """The world's last contact against the robot (where, when, which obstacle, how fast the robot
    moved toward it), or None."""
    ev = getattr(sim.world.physics, "last_collision", None)
    if ev is None:
        return None
    return {"t": round(ev.t, 3), "x": round(ev.x, 3), "y": round(ev.y, 3), "theta": round(ev.theta, 3),
            "obstacle": ev.obstacle, "closing_speed_mps": round(ev.closing_speed_mps, 4)}


async def run_scenario(path: Path, seed: int, time_scale: float | None, timeout_s: float | None, inspect=None,
                       max_goals: int = 0, trace_dir: Path | None = None) -> list[dict]:
    """Every goal of the scenario in one daemon; one result dict per goal (the result JSON plus
    ``goal``, ``seed``, ``time_scale``, ``max_loc_error_m``, AMCL's cluster jumps so far
    ``amcl_jumps_held`` / ``amcl_jumps_taken`` / ``amcl_jumps_dismissed`` / ``amcl_relocalizations``, with wheel odometry how the scan
    matcher judges it ``matcher_odom_baselines`` / ``matcher_odom_error_pct``, the true robot's distance to the goal at the end
    ``true_goal_distance_m``, and the world's keep-up figures
    ``max_step_gap_s`` / ``min_real_time_factor``). The world's figures (collisions, clearances,
    path length) count from the start of the daemon, over the trips so far. ``inspect(sim, goal,
    result)``, optional, is called after each drive (tests read the truth there). ``time_scale``
    None: the scenario's own. ``trace_dir``: each drive's ``Trace`` goes to
    ``<scenario>_s<seed>_g<goal index>.jsonl`` there."""
    from amrd.simulation import drive_to_goal, result_json, sim_daemon

    cfg, run = scenario_config(path, seed, time_scale)
    out = []
    async with sim_daemon(cfg) as sim:
        # the scenario's times count from a started daemon: sim_world starts first and the other
        # services may then compile for a minute (the first run after a change), while people
        # walked their timed walks without the robot
        sim.world.start_scenario()
        for k, goal in enumerate(run["goals"][: max_goals or None]):
            keep = KeepUp(sim)
            trace = Trace(sim) if trace_dir is not None else None

            def progress(t, fb, res, keep=keep, trace=trace):
                keep.sample(t, fb, res)
                if trace is not None:
                    trace.sample(t, fb, res)

            res = await drive_to_goal(sim, goal, timeout_s=timeout_s, localize_timeout_s=60.0, progress=progress)
            t_wait = sim.clock.now()
            # a large map (the hospital floor) takes the planner seconds to take in, and a pose
            # that a loaded machine let go stale for a moment refuses a goal too: ask again
            while res.refused and res.reason in RETRY_REFUSALS and sim.clock.now() - t_wait < 60.0:
                await sim.clock.sleep(2.0)
                res = await drive_to_goal(sim, goal, timeout_s=timeout_s, localize_timeout_s=60.0, progress=progress)
            doc = result_json(res, sim, goal)
            if res.collision:
                doc.update(detail=res.detail, collision_event=_collision_event(sim))
            if trace is not None and trace_dir is not None:
                trace.save(trace_dir / f"{path.stem}_s{seed}_g{k}.jsonl")
            errs = [e for _t, e, _v in res.samples if math.isfinite(e)]
            # AMCL's relocations so far (cumulative over the trips): held to the tracked pose / taken /
            # dismissed (a look-alike against a tracked pose that still fits) / global relocalizations
            # of a tracked pose the kidnap rule judged lost
            amcl = sim.daemon.health().get("amcl", {}).get("counters", {})
            doc.update(amcl_jumps_held=amcl.get("jumps_held"), amcl_jumps_taken=amcl.get("jumps_taken"),
                       amcl_jumps_dismissed=amcl.get("jumps_dismissed"),
                       amcl_relocalizations=amcl.get("relocalizations"))
            # with wheel odometry: how the scan matcher judges it (baselines learned, error per metre)
            matcher = sim.daemon.health().get("scan_matcher", {}).get("counters", {})
            if "odom_baselines" in matcher:
                doc.update(matcher_odom_baselines=matcher.get("odom_baselines"),
                           matcher_odom_error_pct=matcher.get("odom_error_pct"))
            # where the true robot ended, against the goal tolerance: short by the law, or by the belief
            st = sim.world.state
            doc.update(true_goal_distance_m=round(math.hypot(st.x - goal[0], st.y - goal[1]), 3))
            doc.update(goal=list(goal), seed=seed, time_scale=cfg.sim.time_scale,
                       max_loc_error_m=round(max(errs), 3) if errs else None,
                       max_step_gap_s=round(keep.max_step_gap_s, 3),
                       min_real_time_factor=(round(keep.min_real_time_factor, 3)
                                             if math.isfinite(keep.min_real_time_factor) else None))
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


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def scenario_row(name: str, ok: bool, docs: list[dict], seeds: int, time_scale: float, wall_s: float) -> dict:
    """One scenario's line of the summary table, from its drives' result dicts."""
    drives = [d for d in docs if d.get("outcome") != "error"]

    def vals(key):
        return [d[key] for d in drives if isinstance(d.get(key), (int, float)) and not isinstance(d.get(key), bool)]

    outcomes: dict[str, int] = {}
    for d in docs:
        word = d["outcome"] + (f" {d['reason']}" if d.get("reason") and d["reason"] != d["outcome"] else "")
        outcomes[word] = outcomes.get(word, 0) + 1
    times = vals("drive_time_s")
    late = sum(1 for g in vals("max_step_gap_s") if g > LATE_STEP_GAP_S)
    return {
        "scenario": name, "verdict": "PASS" if ok else "FAIL", "seeds": seeds, "time_scale": time_scale,
        "drives": len(docs), "outcomes": ", ".join(f"{k} {n}" for k, n in sorted(outcomes.items())),
        # the world's counts are cumulative over a seed's trips: its last drive holds the seed's total
        "collisions": sum(_last_per_seed(drives, "collisions")),
        "contacts": sum(_last_per_seed(drives, "contacts_total")),
        "min_clear_static_m": min(vals("min_clearance_static_m"), default=None),
        "min_clear_obst_m": min(vals("min_clearance_obstacles_m"), default=None),
        "replans": sum(vals("replans")), "stops": sum(vals("stops")),
        "drive_s_mean": sum(times) / len(times) if times else None, "drive_s_max": max(times, default=None),
        "loc_err_max_m": max(vals("max_loc_error_m"), default=None),
        "step_gap_max_s": max(vals("max_step_gap_s"), default=None), "late_drives": late, "wall_s": wall_s,
    }


def _last_per_seed(drives: list[dict], key: str) -> list[int]:
    last: dict[int, int] = {}
    for d in drives:
        if isinstance(d.get(key), int):
            last[d["seed"]] = d[key]
    return list(last.values())


TABLE_COLUMNS = ("scenario", "verdict", "seeds", "time_scale", "outcomes", "collisions", "contacts",
                 "min_clear_static_m", "min_clear_obst_m", "replans", "stops", "drive_s_mean", "drive_s_max",
                 "loc_err_max_m", "step_gap_max_s", "late_drives", "wall_s")


def print_table(rows: list[dict]) -> None:
    """The summary as a Markdown table (one row per scenario)."""
    def cell(k, v):
        if isinstance(v, float):
            return _fmt(v, ".0f" if k == "wall_s" else ".1f" if k.startswith("drive_s") else
                        "g" if k == "time_scale" else ".3f")
        return "-" if v is None else str(v)

    print("| " + " | ".join(TABLE_COLUMNS) + " |")
    print("|" + "---|" * len(TABLE_COLUMNS))
    for r in rows:
        print("| " + " | ".join(cell(k, r[k]) for k in TABLE_COLUMNS) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    env = os.environ
    p.add_argument("names", nargs="*", default=[n for n in env.get("AMRD_BENCH_SCENARIOS", "").split(",") if n],
                   help="part of a scenario file name (default: all)")
    p.add_argument("--seeds", type=int, default=int(env.get("AMRD_BENCH_SEEDS", "5")))
    p.add_argument("--first-seed", type=int, default=int(env.get("AMRD_BENCH_FIRST_SEED", "1")))
    scale_env = env.get("AMRD_BENCH_TIME_SCALE")
    p.add_argument("--time-scale", type=float, default=float(scale_env) if scale_env else None,
                   help="sim time scale for every scenario (default: each scenario's '# time_scale:', else 1)")
    timeout_env = env.get("AMRD_BENCH_GOAL_TIMEOUT_S")
    p.add_argument("--timeout", type=float, default=float(timeout_env) if timeout_env else None,
                   help="sim seconds per goal (default: amrd sim's, 300 s or the planned path at 0.05 m/s)")
    p.add_argument("--max-goals", type=int, default=int(env.get("AMRD_BENCH_MAX_GOALS", "0")),
                   help="drive at most this many of a scenario's goals (0: all)")
    p.add_argument("--trace", type=Path, default=None, metavar="DIR",
                   help="write each drive's timeline (truth, scans, commands, monitor states) as JSON lines to DIR")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.trace is not None:
        args.trace.mkdir(parents=True, exist_ok=True)
    from amrd.sim.obstacles import scenario_run

    files = sorted(f for f in SCENARIOS.glob("*.yaml") if not args.names or any(n in f.name for n in args.names))
    print(f"scenarios: {len(files)} file(s), {args.seeds} seed(s) each, time scale "
          f"{'per scenario' if args.time_scale is None else format(args.time_scale, 'g')}")
    summary = []
    for f in files:
        run = scenario_run(f)
        scale = args.time_scale if args.time_scale is not None else (run["time_scale"] or 1.0)
        docs = []
        t0 = time.monotonic()
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            try:
                got = asyncio.run(run_scenario(f, seed, scale, args.timeout, max_goals=args.max_goals, trace_dir=args.trace))
            except Exception as exc:  # a crash of one run is a failed run, not the end of the bench
                got = [{"outcome": "error", "reason": type(exc).__name__, "detail": str(exc)[:200], "goal": None,
                        "seed": seed, "collisions": 0}]
            for d in got:
                print(f"  {f.stem} {json.dumps(d, separators=(',', ':'))}", flush=True)
            docs += got
        if args.max_goals:
            run = {**run, "goals": run["goals"][: args.max_goals]}
        ok, why = verdict(run, docs)
        summary.append((scenario_row(f.stem, ok, docs, args.seeds, scale, time.monotonic() - t0), why))
    print(f"summary (expected outcome and no collision on every drive; a late drive had a physics step gap "
          f"over {LATE_STEP_GAP_S} sim s: the world fell behind the time scale):")
    print_table([r for r, _w in summary])
    for r, why in summary:
        if why:
            print(f"  {r['scenario']}: {why}")
    return 0 if all(r["verdict"] == "PASS" for r, _w in summary) else 1


if __name__ == "__main__":
    sys.exit(main())
