"""AMCL benchmark: one full filter update, compiled kernels vs the same update in plain numpy.

One update = odometry motion model on every particle + likelihood field of 60 beams + KLD
systematic resampling + the cluster estimate (amrd), in the hospital floor's likelihood field,
with the particle count pinned (min = max) so both columns do the same work:

* amrd:  ``Amcl.update`` (beam selection, kernels, the estimate, the resampling).
* numpy: ``amrd.amcl.reference`` -- the same motion model, the same table lookups (an n x 60
         gather), systematic resampling by binary search, a weighted mean and covariance.

Printed: median and p90 per update (ms), particles x beams per second, the numpy/amrd ratio,
the filter's resident arrays and the peak of Python-side allocations during one update; the cost
of the defences against unmapped obstacles and of the kidnap check with people in view, as
ratios to the clear-view update of the same run; then the
likelihood-field precompute of the 2048 x 2048 hospital map (exact EDT, distance and log-p tables)
against the 0.3 s the issue quotes for Nav2's, and the dense first update of a global
localization on that floor. Baselines measured in the same run: the numpy update, and
``scipy.ndimage.distance_transform_edt`` (C) for the exact EDT of the whole map. Figures only: this machine is shared, so timings are noisy and only
the ratios measured in the same run mean much. Targets (issue 5): <= 3 ms median at 5000
particles; Nav2's C core measured 21 ms there (6.5 ms at 2000).

Run: ``python -m bench amcl`` or ``python bench/bench_amcl.py [--repeat 200]``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from amrd.amcl import (
    Amcl,
    LikelihoodField,
    beam_endpoints,
    distance_field,
    motion_noise,
    odometry_increment,
    warm_up,
)
from amrd.amcl.reference import systematic_resample_np, weigh_np
from amrd.config.amcl import AmclConfig
from amrd.config.sim import SimConfig
from amrd.geometry import compose, inverse
from amrd.maps import load_map
from amrd.sim.raycast import RayCaster

NAV2_UPDATE_MS = {5000: 21.0, 2000: 6.5}
NAV2_FIELD_S = 0.3
MOUNT = (0.10, 0.0, 0.0)


def _scan(grid, pose, rng, beams=720, shapes=None):
    """A scan of ``grid`` from ``pose`` (and of the people or boxes ``shapes``, rows of
    ``amrd.sim.obstacles.SHAPE_COLUMNS``, that the map does not hold), 1 % range noise."""
    b = np.linspace(-math.pi, math.pi, beams, endpoint=False)
    caster = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    r = caster.scan(pose, b, shapes=shapes) * (1.0 + 0.01 * rng.standard_normal(beams))
    ok = np.isfinite(r)
    return r[ok].astype(np.float32), b[ok].astype(np.float32)


def _people_round(centre, count: int, dist_m: float, radius_m: float = 0.25) -> np.ndarray:
    """``count`` people (discs) standing evenly round ``centre``, their centres ``dist_m`` from it."""
    a = 2.0 * math.pi * np.arange(count) / count + 0.3
    rows = np.zeros((count, 6))  # kind 0: a disc of radius a
    rows[:, 1], rows[:, 2], rows[:, 4] = centre[0] + dist_m * np.cos(a), centre[1] + dist_m * np.sin(a), radius_m
    return rows


def _numpy_update(poses, weights, step, ex, ey, field, cfg, rng):
    rot1, trans, rot2 = step
    sd = motion_noise(rot1, trans, rot2, (cfg.odom_alpha1, cfg.odom_alpha2, cfg.odom_alpha3, cfg.odom_alpha4))
    noise = rng.standard_normal(poses.shape)
    r1 = rot1 - sd[0] * noise[:, 0]
    t = trans - sd[1] * noise[:, 1]
    r2 = rot2 - sd[2] * noise[:, 2]
    poses = np.column_stack([poses[:, 0] + t * np.cos(poses[:, 2] + r1), poses[:, 1] + t * np.sin(poses[:, 2] + r1),
                             np.mod(poses[:, 2] + r1 + r2 + np.pi, 2 * np.pi) - np.pi])
    w, _, _ = weigh_np(poses, weights, ex, ey, field, cfg.nonfree_log_penalty)
    mean_xy = w @ poses[:, :2]
    th = math.atan2(w @ np.sin(poses[:, 2]), w @ np.cos(poses[:, 2]))
    d = np.column_stack([poses[:, :2] - mean_xy, np.mod(poses[:, 2] - th + np.pi, 2 * np.pi) - np.pi])
    cov = (d * w[:, None]).T @ d
    idx = systematic_resample_np(w, poses.shape[0], rng.random())
    return poses[idx], np.full(poses.shape[0], 1.0 / poses.shape[0]), (mean_xy, th, cov)


def _fixed_config(n: int, recovery: bool = False, **kw) -> AmclConfig:
    """``n`` particles throughout, resampled on every update, no recovery (``recovery``: the
    defaults' random injection and kidnap check); the initial pose (unless given) near the truth
    (50.0, 51.0, 0.3) of the benches' scan."""
    if not recovery:
        kw.update(recovery_alpha_slow=0.0, recovery_alpha_fast=0.0)
    kw.setdefault("initial_pose", {"x_m": 50.0, "y_m": 51.0, "theta_rad": 0.3, "sigma_xy_m": 0.3, "sigma_theta_rad": 0.2})
    return AmclConfig(min_particles=n, max_particles=n, selective_resampling=False, seed=1, **kw)


def _timed_updates(grid, field, cfg, repeat, rng):
    """A fresh localizer with ``cfg`` on the one scan (10 cm off the truth), updated once, then
    ``repeat`` times 2 cm and 0.005 rad of odometry apart: (the localizer, the scan's ranges and
    bearings, the last odometry pose, per-update times in s, the timed updates' results)."""
    amcl = Amcl(cfg, MOUNT, seed=1)
    amcl.set_map(grid, field)
    ranges, bearings = _scan(grid, (50.1, 51.0, 0.3), rng)
    odom = (0.0, 0.0, 0.0)
    amcl.update(odom, ranges, bearings)
    times, results = [], []
    for _k in range(repeat):
        odom = (odom[0] + 0.02 * math.cos(odom[2]), odom[1] + 0.02 * math.sin(odom[2]), odom[2] + 0.005)
        t0 = time.perf_counter()
        results.append(amcl.update(odom, ranges, bearings))
        times.append(time.perf_counter() - t0)
    return amcl, ranges, bearings, odom, np.array(times), results


def bench_unmapped_obstacle_defences(grid, field, n, repeat):
    """The same update with the defences against unmapped obstacles (short-reading rejection, beam
    skipping: issue 12) on and off, interleaved so the machine's load hits both alike."""
    variants = {"defaults (short-reading rejection)": {},
                "+ beam skipping": dict(laser_beam_skip=True),
                "both off": dict(laser_short_reading_rejection=False, laser_beam_skip=False)}
    times: dict[str, list] = {k: [] for k in variants}
    for _ in range(4):
        for name, kw in variants.items():
            times[name].append(_timed_updates(grid, field, _fixed_config(n, **kw), repeat // 4, np.random.default_rng(3))[4])
    med = {k: float(np.median(np.concatenate(v))) * 1e3 for k, v in times.items()}
    off = med["both off"]
    print(f"  {n:5d} particles: " + " | ".join(f"{k} {v:.2f} ms ({v / off:.2f}x)" for k, v in med.items())
          + " (medians, interleaved runs)")


WARM_UPDATES = 30  # clear-view updates before the timed ones: enough to localize from the initial pose


def _drive_poses(start, n, step):
    """The true poses of a robot moving ``step`` (forward m, turn rad) per update from ``start``,
    as the exact odometry the bench feeds says (each update's scan is taken at its pose)."""
    poses = [tuple(start)]
    for _k in range(n - 1):
        x, y, t = poses[-1]
        poses.append((x + step[0] * math.cos(t), y + step[0] * math.sin(t), t + step[1]))
    return poses


def _tracked_updates(grid, field, cfg, poses, scans):
    """A fresh localizer with ``cfg`` (its initial pose near ``poses[0]``) moving along ``poses``
    on exact odometry, ``scans`` per update, the first ``WARM_UPDATES`` untimed (it must be
    localized and tracking by then): (per-update times in s of the others, the localizer)."""
    amcl = Amcl(cfg, MOUNT, seed=1)
    amcl.set_map(grid, field)
    first_inv = inverse(poses[0])
    times, res = [], None
    for k, scan in enumerate(scans):
        t0 = time.perf_counter()
        r = amcl.update(compose(first_inv, poses[k]), *scan)
        if k >= WARM_UPDATES:
            times.append(time.perf_counter() - t0)
        elif r is not None:
            res = r
        if k == WARM_UPDATES - 1:
            assert res is not None and res.localized, f"the bench's localizer is not localized at {poses[0]} after {k + 1} updates"
    return np.array(times), amcl


def bench_kidnap_check(grid, field, n, repeat, start, step, where):
    """What the kidnap check costs while tracking with short readings: the update with people in
    view, recovery off and on (its random injection and the kidnap check: an extra weighing of
    the particles near the tracked pose on the readings no person could have made), beside the
    clear-view update without recovery at the same place; a few people in front of the walls
    (short readings under ``laser_short_reading_max_fraction``: rejected, no extra weighing) and
    a crowd round the robot (more than that share: every reading weighed, and the extra weighing
    on the others), moving with it. The robot moves ``step`` an update on exact odometry, each
    scan taken where it is (a scan that stays while the odometry moves would be a kidnapping).
    Interleaved rounds, so the machine's load hits all alike. A relocalization in the timed
    updates (the people taken for a kidnapping) times another update: printed, and that case's
    figure left out."""
    rng = np.random.default_rng(5)
    poses = _drive_poses(start, WARM_UPDATES + repeat // 4, step)
    laser = [compose(p, MOUNT) for p in poses]
    clear = [_scan(grid, lp, rng) for lp in laser]
    views = {"a few people": (2, 1.5), "a crowd round the robot": (5, 0.6)}
    scans = {name: clear[:WARM_UPDATES] + [_scan(grid, laser[k], rng, shapes=_people_round(poses[k], *v))
                                           for k in range(WARM_UPDATES, len(poses))] for name, v in views.items()}
    walls = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    b = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    shares = {name: float(np.mean(walls.scan(laser[-1], b, shapes=_people_round(poses[-1], *v)) < walls.scan(laser[-1], b) - 1e-9))
              for name, v in views.items()}
    init = {"x_m": start[0] - 0.1, "y_m": start[1], "theta_rad": start[2], "sigma_xy_m": 0.3, "sigma_theta_rad": 0.2}
    cases = {"clear view, recovery off": (False, clear)}
    for name, seq in scans.items():
        cases[f"{name}, recovery off"] = (False, seq)
        cases[f"{name}, recovery on"] = (True, seq)
    times: dict[str, list] = {k: [] for k in cases}
    relocalized: dict[str, int] = dict.fromkeys(cases, 0)
    for _ in range(4):
        for name, (recovery, seq) in cases.items():
            t, amcl = _tracked_updates(grid, field, _fixed_config(n, recovery, initial_pose=init), poses, seq)
            relocalized[name] += amcl.relocalizations
            times[name].append(t)
    med = {k: float(np.median(np.concatenate(v))) * 1e3 for k, v in times.items()}
    base = med["clear view, recovery off"]
    print(f"  {where}, {n:5d} particles, tracking: clear view, recovery off {base:.2f} ms (1.00x, medians, interleaved runs)")
    for name in views:
        off, on = med[f"{name}, recovery off"], med[f"{name}, recovery on"]
        line = (f"        {name} ({shares[name]:.0%} of the readings on people): recovery off {off:.2f} ms ({off / base:.2f}x) | ")
        if relocalized[f"{name}, recovery on"]:
            line += (f"recovery on: RELOCALIZED {relocalized[f'{name}, recovery on']}x in 4 drives (the people taken for a "
                     f"kidnapping), no figure")
        else:
            line += f"recovery on, the kidnap check {on:.2f} ms ({on / base:.2f}x; {on / off:.2f}x recovery off)"
        print(line)


def bench_update(grid, field, n, repeat, rng):
    cfg = _fixed_config(n)
    amcl, ranges, bearings, odom, times, results = _timed_updates(grid, field, cfg, repeat, rng)
    assert all(res is not None and res.particles == n and res.beams == 60 for res in results)
    tracemalloc.start()
    odom = (odom[0] + 0.02, odom[1], odom[2])
    amcl.update(odom, ranges, bearings)
    _, peak_update = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    pf = amcl.pf
    resident = sum(a.nbytes for a in (pf.poses, pf.weights, pf._scratch, pf._noise, pf._rough_sd, pf._buf,
                                      pf._keys, pf._vals, pf._bins, pf._label))

    # numpy baseline: same cloud, same beams, same steps
    ex, ey = beam_endpoints(ranges, bearings, range_min=cfg.laser_min_range_m, range_max=cfg.laser_max_range_m,
                            max_beams=60, mount=MOUNT)
    poses = pf.particles()[0].copy()
    weights = np.full(n, 1.0 / n)
    step = odometry_increment((0.0, 0.0, 0.0), (0.02, 0.0, 0.005))
    np_times = []
    for _k in range(max(10, repeat // 5)):
        t0 = time.perf_counter()
        poses, weights, _ = _numpy_update(poses, weights, step, ex, ey, field, cfg, rng)
        np_times.append(time.perf_counter() - t0)
    tracemalloc.start()
    _numpy_update(poses, weights, step, ex, ey, field, cfg, rng)
    _, peak_np = tracemalloc.get_traced_memory()
    tracemalloc.stop()

    med, p90 = np.median(times) * 1e3, np.percentile(times, 90) * 1e3
    np_med = np.median(np_times) * 1e3
    print(f"  {n:5d} particles x 60 beams: amrd median {med:.2f} ms (p90 {p90:.2f}), "
          f"{n * 60 / (med / 1e3) / 1e6:.0f} M particle-beams/s | numpy {np_med:.2f} ms, "
          f"{n * 60 / (np_med / 1e3) / 1e6:.1f} M/s | numpy/amrd {np_med / med:.1f}x | vs Nav2's quoted "
          f"{NAV2_UPDATE_MS[n]} ms: {NAV2_UPDATE_MS[n] / med:.1f}x")
    print(f"        memory: filter arrays {resident / 1e6:.2f} MB resident, Python-side peak during one update "
          f"{peak_update / 1e3:.0f} kB (numpy baseline {peak_np / 1e6:.1f} MB)")
    return med


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_amcl")
    p.add_argument("--map", default=str(REPO / "etc" / "maps" / "hospital_floor.yaml"))
    p.add_argument("--repeat", type=int, default=200)
    p.add_argument("--skip-global", action="store_true", help="skip the dense global-localization update")
    args = p.parse_args(argv if argv is not None else [])
    rng = np.random.default_rng(7)
    t0 = time.perf_counter()
    warm_up()
    print(f"== amcl: kernels warm-up (numba cache) {time.perf_counter() - t0:.2f} s")
    grid = load_map(args.map).grid
    params = AmclConfig()
    LikelihoodField(grid, params)  # first call pays page faults of the fresh arrays
    builds = []
    for _ in range(3):
        t0 = time.perf_counter()
        field = LikelihoodField(grid, params)
        builds.append(time.perf_counter() - t0)
    b = float(np.median(builds))
    print(f"  likelihood field of {Path(args.map).name} ({grid.width}x{grid.height}, max dist {params.laser_likelihood_max_dist_m} m): "
          f"median {b * 1e3:.0f} ms of {len(builds)} (two exact EDT passes -- outside and inside the walls -- "
          f"+ distance and log-p tables + free cells) | Nav2's quoted {NAV2_FIELD_S} s: {NAV2_FIELD_S / b:.1f}x")
    occupied = grid.occupied_mask()
    try:
        from scipy import ndimage
    except ImportError:  # pragma: no cover - bench-only dependency
        print("  scipy is not installed (pip install 'amrd[bench]'): EDT baseline skipped")
    else:
        ours, theirs = [], []
        for _ in range(3):  # alternate, so load bursts from other users hit both alike
            t0 = time.perf_counter()
            d_ours = distance_field(occupied, grid.resolution)
            ours.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            d_scipy = ndimage.distance_transform_edt(~occupied, sampling=grid.resolution)
            theirs.append(time.perf_counter() - t0)
        err = float(np.max(np.abs(d_ours - d_scipy)))
        o, t = float(np.median(ours)), float(np.median(theirs))
        print(f"  one exact EDT of the whole map (unsaturated): amrd {o * 1e3:.0f} ms | scipy.ndimage "
              f"{t * 1e3:.0f} ms | scipy/amrd {t / o:.1f}x | max difference {err:.1e} m")
    print("  one full update (motion + likelihood field + KLD resampling + cluster estimate):")
    for n in (5000, 2000):
        bench_update(grid, field, n, args.repeat, rng)
    print("  the defences against unmapped obstacles (people in front of the walls), their cost:")
    for n in (5000, 2000):
        bench_unmapped_obstacle_defences(grid, field, n, args.repeat)
    print("  the kidnap check while tracking with people in view (recovery on), its cost:")
    room = load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid
    room_field = LikelihoodField(room, params)
    for n in (5000, 2000):
        # the seed room turning in place (the localization tests' kidnap place A), the hospital's lobby driving on
        bench_kidnap_check(room, room_field, n, args.repeat, (0.5, 0.6, 0.0), (0.0, 1.12 / 15.0), "seed room")
        bench_kidnap_check(grid, field, n, args.repeat, (50.1, 51.0, 0.3), (0.02, 0.005), "hospital lobby")
    if not args.skip_global:
        cfg = AmclConfig(global_localization_at_start=True, seed=3)
        amcl = Amcl(cfg, MOUNT, seed=3)
        amcl.set_map(grid, field)
        ranges, bearings = _scan(grid, (49.0, 50.0, 0.5), rng)
        t0 = time.perf_counter()
        res = amcl.update((0.0, 0.0, 0.0), ranges, bearings)
        dt = time.perf_counter() - t0
        print(f"  global localization, dense first update: {amcl.pf.global_particle_count():,} particles over "
              f"{field.n_free * grid.resolution ** 2:,.0f} m^2 free in {dt:.2f} s "
              f"({amcl.pf.global_particle_count() * 60 / dt / 1e6:.0f} M particle-beams/s), tempering beta "
              f"{res.beta:.3f}, resampled to {res.particles}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main(sys.argv[1:]))
