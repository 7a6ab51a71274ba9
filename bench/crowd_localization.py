"""Localization among people, offline: the scan matcher's virtual odometry and AMCL on it, against
the truth, in the seed room with a scenario's people walking round the robot.

The robot drives the planner's path from the scenario's start to its first goal (8 s at rest
first, then ``--speed`` m/s) and stands while a person is within 0.55 m ahead of it (what the
collision monitor makes it do); the people walk as the simulator walks them (``ObstacleSet``),
the LiDAR is the simulator's ray caster with the A3's 1 % range noise (1066 beams at 15 Hz).
Each scan goes through ``ScanMatcher`` (odometry mode, no wheel odometry: the seed room's
configuration) and its pose, as the ``odom`` the daemon publishes, through ``Amcl`` with the
same scan: the whole localization chain of the daemon, with no bus, no clock and no machine load
(a live run on a loaded machine adds late and dropped scans; ``bench/bench_scenarios.py`` runs
that).

Figures per case (seeds 1..N, default 5): the virtual odometry's increment over 1 s against the
truth's (mean, p95, max over every scan of every seed), AMCL's position error (mean, max), and
the same with the people's returns taken out of every scan ("no people's returns": the people
still hide the walls): the most that any rejection of moving points in the matcher could win.
Cases: no people; the scenario's people; the first 3 of them; 8 (three more walking the same
loops half a loop behind); the scenario's people walking twice as fast.

Run: ``python -m bench.crowd_localization [--seeds 5] [--scenario FILE] [--set FIELD=VALUE ...]``. Outcome figures, not
timings: run it outside the benchmark lock (``nice``); each case takes seconds per seed.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import yaml

from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

SCENARIO = REPO / "etc" / "scenarios" / "seed_five_people_amcl.yaml"
RATE_HZ = 15.0
BEAMS = 1066  # the emulated A3 at 16 kHz and 15 Hz
MOUNT = (0.10, 0.0, 0.0)
STAND_S = 8.0
BLOCK_M = 0.55  # a person this near ahead of the robot's centre holds it


def route(path: Path, speed_mps: float) -> tuple[np.ndarray, tuple[float, float, float]]:
    """The planner's path of the scenario's first trip, driven by a unicycle at ``speed_mps``."""
    from amrd.config import load_config
    from amrd.maps import load_map
    from amrd.planning import make_planner
    from amrd.sim.obstacles import scenario_run
    from amrd.sim.synthetic import drive_route

    run = scenario_run(path)
    cfg = load_config(REPO / "etc" / "sim.yaml")
    grid = load_map(REPO / run["map"]).grid
    start = tuple(float(v) for v in run["start"])
    plan = make_planner(grid, cfg.planner, cfg.robot).plan(start[:2], run["goals"][0])
    pts = [tuple(map(float, p)) for p in np.asarray(plan.points)[1:]]
    return drive_route(pts, start, speed_mps=speed_mps, rate_hz=RATE_HZ, max_turn_radps=0.6), start  # type: ignore[arg-type]


def people(path: Path, count: int | None = None, speed_factor: float = 1.0) -> list:
    """The scenario's people: the first ``count`` of them, or, for more than there are, the extra
    ones walking the same loops half a loop behind; speeds times ``speed_factor``."""
    from amrd.sim.obstacles import _Walk, load_scenario

    specs = [s for s in load_scenario(path) if s.type == "person"]
    out = [s.replaced(speed_mps=s.speed_mps * speed_factor) for s in specs]
    if count is not None and count <= len(out):
        return out[:count]
    extra = []
    for s in out[: (count or len(out)) - len(out)]:
        walk = _Walk(s.waypoints, s.speed_mps, s.loop, s.start_s)
        extra.append(s.replaced(start_s=s.start_s + 0.5 * walk.length / s.speed_mps))
    return out + extra


def drive(path: Path, specs: list, seed: int, *, speed_mps: float = 0.12, remove_people_returns: bool = False,
          amcl_set: dict | None = None) -> dict:
    """One drive of the chain; the figures of ``summary`` for it; ``amcl_set``: ``amcl`` fields to
    change (``--set``)."""
    from amrd.amcl import Amcl
    from amrd.config import load_config
    from amrd.geometry import between, compose
    from amrd.maps import load_map
    from amrd.sim.obstacles import ObstacleSet, scenario_run
    from amrd.sim.raycast import RayCaster
    from amrd.slam.matcher import ScanMatcher

    run = scenario_run(path)
    cfg = load_config(REPO / "etc" / "sim.yaml")
    grid = load_map(REPO / run["map"]).grid
    path_poses, start = route(path, speed_mps)
    obstacles = ObstacleSet(specs)
    caster = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    rng = np.random.default_rng(seed)
    bearings = np.linspace(-math.pi, math.pi, BEAMS, endpoint=False)
    matcher = ScanMatcher(cfg.slam, initial_pose=start, laser_pose=MOUNT)
    acfg = cfg.amcl.replaced(seed=seed, initial_pose=cfg.amcl.initial_pose.replaced(
        x_m=start[0], y_m=start[1], theta_rad=start[2]), **(amcl_set or {}))
    amcl = Amcl(acfg, MOUNT, seed=seed, max_speed=(cfg.robot.max_linear_speed_mps, cfg.robot.max_angular_speed_radps))
    amcl.set_map(grid)
    truth, odom, est = [], [], []
    i, k = 0, 0
    while i < len(path_poses) - 1:
        t = k / RATE_HZ
        pose = tuple(float(v) for v in path_poses[i])
        shapes = obstacles.shapes_at(t)
        lp = compose(pose, MOUNT)
        r = caster.scan(lp, bearings, shapes=shapes)
        r = r * (1.0 + 0.01 * rng.standard_normal(BEAMS))
        ok = np.isfinite(r) & (r >= cfg.slam.laser_min_range_m) & (r < 12.0)
        if remove_people_returns and shapes.shape[0]:
            ok &= np.abs(caster.scan(lp, bearings) - caster.scan(lp, bearings, shapes=shapes)) < 1e-9
        rr, aa = r[ok].astype(np.float32), bearings[ok].astype(np.float32)
        o = matcher.process(t, rr, aa).pose
        res = amcl.update(o, rr, aa, None, t)
        truth.append(pose)
        odom.append(o)
        est.append(res.pose if res is not None else amcl.pose_in_map(o))
        k += 1
        if t >= STAND_S and not _blocked(pose, shapes):
            i += 1
    truth_a, odom_a, est_a = np.asarray(truth), np.asarray(odom), np.asarray(est)
    w = int(RATE_HZ)
    inc = np.array([math.hypot(*np.subtract(between(tuple(odom_a[j - w]), tuple(odom_a[j])),
                                            between(tuple(truth_a[j - w]), tuple(truth_a[j])))[:2])
                    for j in range(w, len(truth_a))])
    loc = np.hypot(est_a[:, 0] - truth_a[:, 0], est_a[:, 1] - truth_a[:, 1])
    return {"inc": inc, "loc": loc, "drive_s": k / RATE_HZ}


def _blocked(pose, shapes: np.ndarray) -> bool:
    if not shapes.shape[0]:
        return False
    dx, dy = shapes[:, 1] - pose[0], shapes[:, 2] - pose[1]
    ahead = dx * math.cos(pose[2]) + dy * math.sin(pose[2]) > 0.0
    return bool(np.any(ahead & (np.hypot(dx, dy) - shapes[:, 4] < BLOCK_M)))


def summary(drives: list[dict]) -> dict:
    inc = np.concatenate([d["inc"] for d in drives])
    return {"inc_mean_cm": 100 * float(inc.mean()), "inc_p95_cm": 100 * float(np.percentile(inc, 95)),
            "inc_max_cm": 100 * float(inc.max()),
            "loc_mean_m": float(np.mean([d["loc"].mean() for d in drives])),
            "loc_max_m": float(max(d["loc"].max() for d in drives)),
            "loc_max_per_seed_m": [round(float(d["loc"].max()), 3) for d in drives]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--scenario", type=Path, default=SCENARIO)
    ap.add_argument("--speed", type=float, default=0.12, help="the robot's speed along the path (m/s)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="change an amcl field for every drive (repeatable), e.g. odom_alpha3=0.5")
    a = ap.parse_args(argv)
    amcl_set = {}
    for item in a.set:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            ap.error(f"--set: expected FIELD=VALUE, got {item!r}")
        amcl_set[key.strip()] = yaml.safe_load(value)  # a number, a bool: as the config file would say it
    n = len(people(a.scenario))
    cases = [("no people", []), (f"{n} people (the scenario)", people(a.scenario)),
             ("3 people", people(a.scenario, 3)), ("8 people", people(a.scenario, 8)),
             (f"{n} people, twice as fast", people(a.scenario, speed_factor=2.0))]
    print(f"localization among people, offline ({a.scenario.name}, seeds 1-{a.seeds}, robot {a.speed} m/s"
          + (f", amcl {amcl_set}" if amcl_set else "") + "):")
    print("| case | returns | odom 1-s increment error mean / p95 / max (cm) | AMCL error mean / max (m) | AMCL max per seed (m) |")
    print("|---|---|---|---|---|")
    for name, specs in cases:
        for removed in ((False, True) if specs else (False,)):
            try:
                s = summary([drive(a.scenario, specs, seed, speed_mps=a.speed, remove_people_returns=removed,
                                   amcl_set=amcl_set) for seed in range(1, a.seeds + 1)])
            except ValueError as exc:  # a --set the amcl section refuses
                ap.error(f"--set: {exc}")
            print(f"| {name} | {'no people' + chr(39) + 's returns' if removed else 'all'} | {s['inc_mean_cm']:.2f} / "
                  f"{s['inc_p95_cm']:.2f} / {s['inc_max_cm']:.2f} | {s['loc_mean_m']:.3f} / {s['loc_max_m']:.3f} | "
                  f"{', '.join(f'{v:.3f}' for v in s['loc_max_per_seed_m'])} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
