"""AMCL alone on the hospital floor's five trips among its ten people, without the rest of the
robot: does it stay with the robot on a floor of look-alike corridors.

The truth is a unicycle driving the hospital scenario's trips (``etc/scenarios/hospital_ten_people.yaml``:
start (14, 18), goals (51, 18), (51, 51), (14, 51), (14, 18), (51, 18)) at 0.5 m/s, at the sim
LiDAR's scan rate; the odometry drifts (``amrd.sim.synthetic.DriftingOdometry``: 2 % scale, 1 deg/m);
the scan is the map's ray cast plus the scenario's people on the same clock
(``amrd.sim.obstacles.cast_shapes``, the sim LiDAR's caster; the truth walks through them, it only
has to be seen), with the sim A3's beam count, range noise (1 % to 3 m, 2 % to 5 m, 2.5 % beyond)
and dropouts. AMCL runs with the shipped config and the laser at the robot's mount, under three
rules: ``rule`` (the shipped one: a far cluster becomes the estimate only with
``amcl.global_jump_min_weight`` of the weight), ``nav2`` (the heaviest cluster, whatever its
weight, as Nav2 does) and ``norec`` (no random injection: recovery_alpha_* = 0), and any
``--candidate`` configurations, every one of a seed on the same scans and odometry.

Printed per seed and configuration: the updates, the largest, median and 95th-percentile position
error, how many updates were more than 0.5 m off, how often the truth lies outside the estimate's
own 1-sigma and 95 % ellipses (and in one dimension along the truth's heading, along the corridor,
and across it), the median std along the heading, the updates with random injection, the jumps
held / taken / dismissed, the global relocalizations (a lost tracked pose), and AMCL's own time.
Not a timing figure: run it outside the benchmark lock (``python bench/bench_floor_localization.py
[--seeds N] [--rules rule,nav2,norec] [--candidate NAME:FIELD=VALUE,...]``); ``python -m bench
floor_localization`` runs the default (1 seed, every rule, about 3 minutes a rule on a quiet machine).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent
MOUNT = (0.10, 0.0, 0.0)  # config.robot.laser default
TRACE_COLUMNS = ("t_s", "true_x", "true_y", "true_theta", "x", "y", "theta", "std_x_m", "std_y_m",
                 "std_theta_rad", "beams", "readings_short", "p_random", "particles", "clusters", "n_eff", "jump", "odom_jump", "tracked_loss")
RULES = {"rule": {}, "nav2": {"global_jump_min_weight": 1e-9},
         "norec": {"recovery_alpha_slow": 0.0, "recovery_alpha_fast": 0.0}}


def _truth(goals, start, rate_hz: float, stand_s: float) -> np.ndarray:
    """The unicycle truth of the trips at ``rate_hz``, standing ``stand_s`` at each goal (as the
    robot does between trips, at a corridor crossing, the people walking past)."""
    from amrd.sim.synthetic import drive_route

    legs, here = [np.asarray([start])], start
    for g in goals:
        leg = drive_route([g], here, speed_mps=0.5, rate_hz=rate_hz)[1:]
        here = tuple(float(v) for v in leg[-1])
        legs += [leg, np.repeat(leg[-1:], int(round(stand_s * rate_hz)), axis=0)]
    return np.concatenate(legs)


def _sim_lidar_noise(r: np.ndarray, rng: np.random.Generator, lidar) -> np.ndarray:
    """The sim A3's range noise (``sim.lidar.noise_pct_*``: 1 % to 3 m, 2 % to 5 m, 2.5 % beyond)."""
    pct = np.where(r <= 3.0, lidar.noise_pct_near, np.where(r <= 5.0, lidar.noise_pct_mid, lidar.noise_pct_far))
    with np.errstate(invalid="ignore"):
        return r * (1.0 + 0.01 * pct * rng.standard_normal(r.shape))


def _floor(people_speed_factor: float, stand_s: float) -> dict:
    """The hospital floor's world for the offline drives: the config (the scenario's '# set:'
    lines applied), the map, the people (speeds times ``people_speed_factor``), the start, the
    truth of the five trips at the LiDAR's scan rate, the sim A3, its bearings and the caster."""
    from amrd.config import config_from_dict, load_config
    from amrd.experiment.setup import set_dotted
    from amrd.maps import load_map
    from amrd.sim.obstacles import ObstacleSet, load_scenario, scenario_run
    from amrd.sim.raycast import RayCaster

    path = REPO / "etc" / "scenarios" / "hospital_ten_people.yaml"
    sc = scenario_run(path)
    full = load_config(REPO / "etc" / "sim.yaml")
    if sc["overrides"]:  # the scenario's '# set:' lines (the matcher on the wheel odometry)
        d = full.model_dump(mode="python")
        for key, value in sc["overrides"].items():
            set_dotted(d, key, value)
        full = config_from_dict(d, source=f"{path.name} '# set:' overrides")
    grid = load_map(REPO / sc["map"]).grid
    people = ObstacleSet([s.replaced(speed_mps=s.speed_mps * people_speed_factor)
                          if s.type == "person" else s for s in load_scenario(path)])
    start = tuple(float(v) for v in sc["start"])
    lidar = full.sim.lidar
    rate = lidar.scan_rate_hz
    beams = int(round(lidar.sample_rate_hz / rate))
    return {"config": full, "grid": grid, "people": people, "start": start, "lidar": lidar, "rate": rate,
            "truth": _truth([tuple(g[:2]) for g in sc["goals"]], start, rate, stand_s),
            "caster": RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold),
            "bearings": -math.pi + (np.arange(beams) + 0.5) * (2.0 * math.pi / beams)}


def _scan(w: dict, pose, t: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The sim A3's scan from the robot at ``pose`` at time ``t``: the map's ray cast and the
    people's, its range noise and dropouts; (ranges, bearings) of the valid readings."""
    from amrd.geometry import compose
    from amrd.sim.obstacles import cast_shapes

    lidar, bearings = w["lidar"], w["bearings"]
    lp = compose(pose, MOUNT)
    r = w["caster"].scan(lp, bearings, lidar.range_max_m)
    shapes = w["people"].shapes_at(t)
    if len(shapes):
        rr = np.full(r.shape, np.inf)
        cast_shapes(np.full(r.shape, lp[0]), np.full(r.shape, lp[1]), lp[2] + bearings, shapes, rr)
        r = np.minimum(r, rr)
    noisy = _sim_lidar_noise(r, rng, lidar)
    keep = (np.isfinite(noisy) & (noisy >= lidar.range_min_m) & (noisy < lidar.range_max_m)
            & (rng.random(r.shape) >= lidar.dropout_prob))
    return noisy[keep].astype(np.float32), bearings[keep].astype(np.float32)


def _drive(w: dict, seed: int, odometry: str, odom_lag_s: float):
    """The drive's scans, each with the odometry AMCL gets for it: (t, truth pose, ranges,
    bearings, odometry pose, its covariance or None). The same for every AMCL configuration of a
    seed (its own random stream), so candidates are compared on the same evidence."""
    from amrd.sim.synthetic import DriftingOdometry
    from amrd.slam.matcher import ScanMatcher

    full, start, truth, rate = w["config"], w["start"], w["truth"], w["rate"]
    rng = np.random.default_rng(seed)
    odo = DriftingOdometry(rng, pose=start)
    matcher = ScanMatcher(full.slam, initial_pose=start, laser_pose=MOUNT) if odometry == "matcher" else None
    lag_max = int(round(odom_lag_s * rate))
    odoms: list = []  # the odometry (pose, covariance) of every scan so far, and the one AMCL last got
    used = 0
    for k in range(len(truth)):
        t = k / rate
        if k:
            odo.step(tuple(truth[k - 1]), tuple(truth[k]))
        tp = tuple(float(v) for v in truth[k])
        rk, bk = _scan(w, tp, t, rng)
        if matcher is None:
            odom, odom_cov = odo.pose, None
        else:
            odom, odom_cov = matcher.process(t, rk, bk, odom=odo.pose).pose, matcher.odom_covariance
        if lag_max:
            # the newest odometry there is when the scan is taken up: never older than the last one
            odoms.append((odom, odom_cov))
            used = max(used, len(odoms) - 1 - int(rng.integers(0, lag_max + 1)))
            odom, odom_cov = odoms[used]
        yield t, tp, rk, bk, odom, odom_cov


#: chi-square quantiles, 2 degrees of freedom: the 1-sigma ellipse (holds 39.3 % of a Gaussian) and the 95 % one
CHI2_1SIGMA, CHI2_95 = 1.0, 5.991


class _Tally:
    """One AMCL configuration's figures over a drive: its error against the truth and how often
    the truth lies outside its own ellipses (1 sigma: 60.7 % expected outside; 95 %: 5 %), also
    in one dimension along the truth's heading (along the corridor) and across it."""

    def __init__(self, amcl) -> None:
        self.amcl = amcl
        self.errs: list[float] = []
        self.rows: list[tuple[float, ...]] = []
        self.injected = self.outside = self.outside_1s = self.outside_along = self.outside_across = 0
        self.outside_along_1s = self.outside_across_1s = 0
        self.along: list[float] = []
        self.t_s = 0.0

    def add(self, t: float, tp, res) -> None:
        self.errs.append(math.hypot(res.pose[0] - tp[0], res.pose[1] - tp[1]))
        self.injected += res.p_random > 0.0
        cov = res.covariance
        e2 = np.array([tp[0] - res.pose[0], tp[1] - res.pose[1]])
        try:
            m2 = float(e2 @ np.linalg.solve(cov[:2, :2], e2))
        except np.linalg.LinAlgError:
            m2 = math.inf
        self.outside += m2 > CHI2_95
        self.outside_1s += m2 > CHI2_1SIGMA
        u = np.array([math.cos(tp[2]), math.sin(tp[2])])  # along the truth's heading: along the corridor
        n_ = np.array([-u[1], u[0]])
        s_along = max(1e-9, math.sqrt(max(0.0, float(u @ cov[:2, :2] @ u))))
        s_across = max(1e-9, math.sqrt(max(0.0, float(n_ @ cov[:2, :2] @ n_))))
        self.along.append(s_along)
        # the same tests in one dimension (1 sigma: 31.7 % outside expected; 95 %: 1.96 sigma) along
        # the heading and across it: which direction the cloud is too sure in
        z_along, z_across = abs(float(u @ e2)) / s_along, abs(float(n_ @ e2)) / s_across
        self.outside_along += z_along > 1.96
        self.outside_across += z_across > 1.96
        self.outside_along_1s += z_along > 1.0
        self.outside_across_1s += z_across > 1.0
        self.rows.append((t, *tp, *res.pose, math.sqrt(max(0.0, cov[0, 0])), math.sqrt(max(0.0, cov[1, 1])),
                          math.sqrt(max(0.0, cov[2, 2])), res.beams, res.readings_short, res.p_random, res.particles,
                          res.clusters, res.n_eff,
                          {"": 0, "held": 1, "taken": 2, "dismissed": 3, "relocalized": 4}[res.jump],
                          float(res.odom_jump), res.tracked_loss))

    def figures(self, seed: int, rule: str, trace: Path | None) -> dict:
        e = np.asarray(self.errs)
        tr = np.asarray(self.rows)
        if trace is not None:
            np.savez_compressed(trace, trace=tr, columns=np.array(TRACE_COLUMNS))
        head_err = np.abs(np.mod(tr[:, 6] - tr[:, 3] + math.pi, 2 * math.pi) - math.pi)
        n, a = max(1, e.size), self.amcl
        return {"max_std_theta_rad": float(tr[:, 9].max()), "max_head_err_rad": float(head_err.max()),
                "seed": seed, "rule": rule, "updates": int(e.size), "max_err_m": float(e.max()),
                "p95_err_m": float(np.percentile(e, 95)), "median_err_m": float(np.median(e)),
                "over_0_5_m": int((e > 0.5).sum()), "injected": self.injected,
                "outside_95": self.outside / n, "outside_1s": self.outside_1s / n,
                "outside_along": self.outside_along / n, "outside_across": self.outside_across / n,
                "outside_along_1s": self.outside_along_1s / n, "outside_across_1s": self.outside_across_1s / n,
                "along_std_median_m": float(np.median(self.along)),
                "odom_jumps": a.odom_jumps, "jumps_held": a.jumps_held, "jumps_taken": a.jumps_taken,
                "jumps_dismissed": a.jumps_dismissed, "relocalizations": a.relocalizations, "wall_s": self.t_s}


def run_many(seed: int, configs: dict[str, dict], *, people_speed_factor: float = 1.0,
             trace_dir: Path | None = None, odometry: str = "matcher", stand_s: float = 5.0,
             odom_lag_s: float = 0.0) -> list[dict]:
    """One drive of the five trips with several AMCL configurations on the same scans and
    odometry: ``configs`` maps a name to its ``amcl`` fields (a rule's and ``--set``'s); the
    figures of each (``_Tally.figures``), in order; ``trace_dir``: each one's per-update trace
    (trace_SEED_NAME.npz)."""
    from amrd.amcl import Amcl

    w = _floor(people_speed_factor, stand_s)
    full, grid, start = w["config"], w["grid"], w["start"]
    robot = full.robot
    tallies = {}
    for name, fields in configs.items():
        cfg = type(full.amcl).model_validate({**full.amcl.model_dump(), "seed": seed, **fields})
        amcl = Amcl(cfg, MOUNT, seed=seed, max_speed=(robot.max_linear_speed_mps, robot.max_angular_speed_radps))
        amcl.set_map(grid)
        amcl.set_initial_pose(start, np.diag([0.1 ** 2, 0.1 ** 2, 0.05 ** 2]))
        tallies[name] = _Tally(amcl)
    for t, tp, rk, bk, odom, odom_cov in _drive(w, seed, odometry, odom_lag_s):
        for tally in tallies.values():
            t0 = time.monotonic()
            res = tally.amcl.update(odom, rk, bk, stamp=t, odom_cov=odom_cov)
            tally.t_s += time.monotonic() - t0
            if res is not None:
                tally.add(t, tp, res)
    return [tally.figures(seed, name, None if trace_dir is None else trace_dir / f"trace_{seed}_{name}.npz")
            for name, tally in tallies.items()]


def fit_along(seed: int, *, people_speed_factor: float = 1.0, stand_s: float = 5.0, every: int = 3,
              shifts_m: tuple[float, ...] = (1.0, 2.0, 3.3, 5.0), window: int = 15) -> dict:
    """How much better than the truth a pose shifted along the robot's heading (along the
    corridor it drives) explains the scans on this floor: the laser model's log-likelihood per
    beam at the truth shifted by each of ``shifts_m`` (both ways) minus at the truth, through
    AMCL's own beam choice (the candidates, the short-reading rejection from the truth,
    ``laser_max_beams``), on every ``every``-th scan of the drive while it moves. A shifted pose
    that scores higher is a split along the corridor the scan cannot refute: the spread of this
    gain is the noise a relocation's ``tracked_loss`` must stand out of. Also the gain's mean
    over ``window`` updates in a row (the evidence summed over a contention)."""
    from amrd.amcl import Amcl
    from amrd.amcl.filter import _candidate_beams, beam_endpoints

    w = _floor(people_speed_factor, stand_s)
    full, truth = w["config"], w["truth"]
    c = type(full.amcl).model_validate({**full.amcl.model_dump(), "seed": seed})
    amcl = Amcl(c, MOUNT, seed=seed)
    amcl.set_map(w["grid"])
    pf = amcl.pf
    assert pf is not None
    rng = np.random.default_rng(seed)
    gains: dict[float, list[float]] = {d: [] for d in shifts_m}
    t0 = time.monotonic()
    for k in range(1, len(truth), every):
        tp = tuple(float(v) for v in truth[k])
        if math.hypot(truth[k][0] - truth[k - 1][0], truth[k][1] - truth[k - 1][1]) < 1e-3:
            continue  # standing at a goal (a crossing): no corridor direction
        rk, bk = _scan(w, tp, k / w["rate"], rng)
        r, b, _ = _candidate_beams(rk, bk, None, c)
        amcl.map_odom, amcl.last_result = (0.0, 0.0, 0.0), None  # the estimate is the truth, no spread
        r, _short = amcl.reject_short_readings(tp, r, b)
        ex, ey = beam_endpoints(r, b, range_min=c.laser_min_range_m, range_max=c.laser_max_range_m,
                                max_beams=c.laser_max_beams, mount=MOUNT)
        nb = int(ex.shape[0])
        if nb == 0:
            continue
        scale = pf.field.beam_scales(tp, ex, ey)  # the beams' own hit sigmas, as AMCL's update takes them
        at = pf.pose_log_likelihood(tp, ex, ey, scale) / nb
        for d in shifts_m:
            best = max(pf.pose_log_likelihood((tp[0] + sgn * d * math.cos(tp[2]), tp[1] + sgn * d * math.sin(tp[2]), tp[2]),
                                              ex, ey, scale) / nb for sgn in (1.0, -1.0))
            gains[d].append(best - at)
    out: dict = {"seed": seed, "scans": len(gains[shifts_m[0]]), "wall_s": time.monotonic() - t0}
    for d, g in gains.items():
        a = np.asarray(g)
        win = np.convolve(a, np.ones(window) / window, mode="valid") if a.size >= window else a
        out[d] = {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "p999": float(np.percentile(a, 99.9)),
                  "max": float(a.max()), "above_0": float(np.mean(a > 0.0)), "win_max": float(win.max()),
                  "win_p99": float(np.percentile(win, 99))}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--first-seed", type=int, default=1)
    p.add_argument("--rules", default="rule,nav2,norec", help="comma-separated: " + ", ".join(RULES))
    p.add_argument("--people-speed-factor", type=float, default=1.0, help="every walker's speed times this")
    p.add_argument("--odometry", choices=("matcher", "drift"), default="matcher",
                   help="AMCL's motion input: the scan matcher on the drifting wheel odometry, or that odometry")
    p.add_argument("--stand-s", type=float, default=5.0, help="seconds the robot stands at each goal")
    p.add_argument("--odom-lag-s", type=float, default=0.0,
                   help="each scan reaches AMCL with the odometry of a scan up to this much older (s, uniform): a stale pose")
    p.add_argument("--trace-dir", type=Path, default=None,
                   help="write each run's per-update trace there (trace_SEED_RULE.npz)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="change an amcl field for every run (repeatable), e.g. global_jump_min_loss_per_beam=0")
    p.add_argument("--candidate", action="append", default=[], metavar="NAME:FIELD=VALUE[,FIELD=VALUE...]",
                   help="also run AMCL with these amcl fields (the shipped rule's, and --set's) on the same scans and "
                   "odometry as the rules (repeatable), e.g. alpha3:odom_alpha3=0.5")
    p.add_argument("--fit-along", action="store_true",
                   help="no filter: how much better than the truth poses shifted along the corridor fit the scans "
                   "(the noise a relocation's tracked_loss must stand out of)")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    amcl_set = _fields(p, "--set", args.set)
    if args.fit_along:
        print(f"people's speed x{args.people_speed_factor:g}: a pose shifted along the heading minus the truth, "
              "log-likelihood per beam (nats); every 3rd moving scan; window: the mean of 15 in a row")
        print("| seed | shift m | scans | p50 | p99 | p99.9 | max | share above 0 | window p99 | window max |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            f = fit_along(seed, people_speed_factor=args.people_speed_factor, stand_s=args.stand_s)
            for d in (1.0, 2.0, 3.3, 5.0):
                g = f[d]
                print(f"| {seed} | {d:g} | {f['scans']} | {g['p50']:.3f} | {g['p99']:.3f} | {g['p999']:.3f} | "
                      f"{g['max']:.3f} | {g['above_0']:.1%} | {g['win_p99']:.3f} | {g['win_max']:.3f} |", flush=True)
        return 0
    rules = [r for r in args.rules.split(",") if r]
    for r in rules:
        if r not in RULES:
            p.error(f"--rules: unknown rule {r!r} (known: {', '.join(RULES)})")
    configs = {r: {**RULES[r], **amcl_set} for r in rules}
    for item in args.candidate:
        name, sep, fields = item.partition(":")
        if not sep or not name.strip() or name.strip() in configs:
            p.error(f"--candidate: expected a new NAME:FIELD=VALUE[,FIELD=VALUE...], got {item!r}")
        configs[name.strip()] = {**amcl_set, **_fields(p, "--candidate", fields.split(","))}
    if not (args.people_speed_factor > 0 and math.isfinite(args.people_speed_factor)):
        p.error(f"--people-speed-factor must be a finite number > 0, got {args.people_speed_factor}")
    if args.trace_dir is not None:
        args.trace_dir.mkdir(parents=True, exist_ok=True)
    if not (args.odom_lag_s >= 0 and math.isfinite(args.odom_lag_s)):
        p.error(f"--odom-lag-s must be a finite number >= 0, got {args.odom_lag_s}")
    print(f"people's speed x{args.people_speed_factor:g}, odometry {args.odometry}, {args.stand_s:g} s at each goal"
          + (f", odometry up to {args.odom_lag_s:g} s stale" if args.odom_lag_s else "")
          + (f", amcl {amcl_set}" if amcl_set else "")
          + "".join(f"; {n}: {c}" for n, c in configs.items() if n not in RULES))
    print("every configuration of a seed on the same scans and odometry; truth outside the ellipse: "
          "1 sigma (2-D: 60.7 % expected; 1-D along / across the heading: 31.7 %), 95 % (5 %)")
    print("| seed | rule | updates | max err m | median err m | p95 err m | updates > 0.5 m | outside 1-sigma ellipse | "
          "outside 1 sigma along / across | truth outside 95 % ellipse | outside 95 % along / across the heading | "
          "median std along m | max heading err rad | max heading std rad | with injection | jumps held | "
          "jumps taken | jumps dismissed | relocalized | AMCL s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        try:
            rows = run_many(seed, configs, people_speed_factor=args.people_speed_factor, trace_dir=args.trace_dir,
                            odometry=args.odometry, stand_s=args.stand_s, odom_lag_s=args.odom_lag_s)
        except ValueError as exc:  # a --set or --candidate field the amcl section refuses
            p.error(f"--set / --candidate: {exc}")
        for d in rows:
            print(f"| {d['seed']} | {d['rule']} | {d['updates']} | {d['max_err_m']:.3f} | {d['median_err_m']:.3f} | "
                  f"{d['p95_err_m']:.3f} | {d['over_0_5_m']} | {d['outside_1s']:.1%} | "
                  f"{d['outside_along_1s']:.1%} / {d['outside_across_1s']:.1%} | {d['outside_95']:.1%} | "
                  f"{d['outside_along']:.1%} / {d['outside_across']:.1%} | {d['along_std_median_m']:.3f} | "
                  f"{d['max_head_err_rad']:.3f} | {d['max_std_theta_rad']:.3f} | "
                  f"{d['injected']} | {d['jumps_held']} | {d['jumps_taken']} | {d['jumps_dismissed']} | "
                  f"{d['relocalizations']} | {d['wall_s']:.0f} |", flush=True)
    return 0


def _fields(p: argparse.ArgumentParser, option: str, items: list[str]) -> dict:
    """``FIELD=VALUE`` items as a dict, each value as the config file would say it (a number, a bool)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            p.error(f"{option}: expected FIELD=VALUE, got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    return out


if __name__ == "__main__":
    sys.exit(main())
