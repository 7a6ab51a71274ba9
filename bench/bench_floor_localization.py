"""AMCL alone on the hospital floor's five trips among its ten people, without the rest of the
robot: does it stay with the robot on a floor of look-alike corridors.

The truth is a unicycle driving the hospital scenario's trips (``etc/scenarios/hospital_ten_people.yaml``:
start (14, 18), goals (51, 18), (51, 51), (14, 51), (14, 18), (51, 18)) at 0.5 m/s, 10 Hz; the
odometry drifts (``amrd.sim.synthetic.DriftingOdometry``: 2 % scale, 1 deg/m); the scan is the map's
ray cast plus the scenario's people on the same clock (``amrd.sim.obstacles.cast_shapes``, the sim
LiDAR's caster; the truth walks through them, it only has to be seen), 720 beams, 1 % range noise,
5 % dropouts. AMCL runs with the shipped config and the laser at the robot's mount, under three
rules: ``rule`` (the shipped one: a far cluster becomes the estimate only with
``amcl.global_jump_min_weight`` of the weight), ``nav2`` (the heaviest cluster, whatever its
weight, as Nav2 does) and ``norec`` (no random injection: recovery_alpha_* = 0).

Printed per seed and rule: the updates, the largest and 95th-percentile position error, the
updates with random injection, the jumps held / taken, and how many updates were more than 0.5 m
off. Not a timing figure: run it outside the benchmark lock (``python bench/bench_floor_localization.py
[--seeds N] [--rules rule,nav2,norec]``); ``python -m bench floor_localization`` runs the default
(1 seed, every rule, about 3 minutes a rule on a quiet machine).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
MOUNT = (0.10, 0.0, 0.0)  # config.robot.laser default
RULES = {"rule": {}, "nav2": {"global_jump_min_weight": 1e-9},
         "norec": {"recovery_alpha_slow": 0.0, "recovery_alpha_fast": 0.0}}


def run(seed: int, rule: str) -> dict:
    from amrd.amcl import Amcl
    from amrd.config.amcl import AmclConfig
    from amrd.geometry import compose
    from amrd.maps import load_map
    from amrd.sim.obstacles import ObstacleSet, cast_shapes, load_scenario, scenario_run
    from amrd.sim.raycast import RayCaster
    from amrd.sim.synthetic import DriftingOdometry, drive_route

    path = REPO / "etc" / "scenarios" / "hospital_ten_people.yaml"
    sc = scenario_run(path)
    grid = load_map(REPO / sc["map"]).grid
    people = ObstacleSet(load_scenario(path))
    start = tuple(float(v) for v in sc["start"])
    truth = drive_route([tuple(g[:2]) for g in sc["goals"]], start, speed_mps=0.5)
    cfg = AmclConfig(seed=seed, **RULES[rule])
    amcl = Amcl(cfg, MOUNT, seed=seed, max_speed=(1.0, 2.0))
    amcl.set_map(grid)
    amcl.set_initial_pose(start, np.diag([0.1 ** 2, 0.1 ** 2, 0.05 ** 2]))
    rng = np.random.default_rng(seed)
    odo = DriftingOdometry(rng)
    caster = RayCaster(grid)
    bearings = -math.pi + (np.arange(720) + 0.5) * (2.0 * math.pi / 720)
    errs, injected = [], 0
    t0 = time.monotonic()
    for k in range(len(truth)):
        if k:
            odo.step(tuple(truth[k - 1]), tuple(truth[k]))
        tp = tuple(float(v) for v in truth[k])
        lp = compose(tp, MOUNT)
        r = caster.scan(lp, bearings, 25.0)
        shapes = people.shapes_at(0.1 * k)
        if len(shapes):
            rr = np.full(r.shape, np.inf)
            cast_shapes(np.full(r.shape, lp[0]), np.full(r.shape, lp[1]), lp[2] + bearings, shapes, rr)
            r = np.minimum(r, rr)
        noisy = r * (1.0 + 0.01 * rng.standard_normal(r.shape))
        keep = np.isfinite(noisy) & (noisy >= 0.2) & (noisy < 25.0) & (rng.random(r.shape) >= 0.05)
        res = amcl.update(odo.pose, noisy[keep].astype(np.float32), bearings[keep].astype(np.float32), stamp=0.1 * k)
        if res is None:
            continue
        errs.append(math.hypot(res.pose[0] - tp[0], res.pose[1] - tp[1]))
        injected += res.p_random > 0.0
    e = np.asarray(errs)
    return {"seed": seed, "rule": rule, "updates": int(e.size), "max_err_m": float(e.max()),
            "p95_err_m": float(np.percentile(e, 95)), "over_0_5_m": int((e > 0.5).sum()), "injected": injected,
            "jumps_held": amcl.jumps_held, "jumps_taken": amcl.jumps_taken, "wall_s": time.monotonic() - t0}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--rules", default="rule,nav2,norec", help="comma-separated: " + ", ".join(RULES))
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    rules = [r for r in args.rules.split(",") if r]
    for r in rules:
        if r not in RULES:
            p.error(f"--rules: unknown rule {r!r} (known: {', '.join(RULES)})")
    print("| seed | rule | updates | max err m | p95 err m | updates > 0.5 m | with injection | jumps held | jumps taken | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for rule in rules:
            d = run(seed, rule)
            print(f"| {d['seed']} | {d['rule']} | {d['updates']} | {d['max_err_m']:.3f} | {d['p95_err_m']:.3f} | "
                  f"{d['over_0_5_m']} | {d['injected']} | {d['jumps_held']} | {d['jumps_taken']} | {d['wall_s']:.0f} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
