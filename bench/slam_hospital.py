"""Offline mapping of the shipped hospital floor (``etc/maps/hospital_floor.yaml``, 102 m
square): a closed route planned through random free points, back to the first (``route``; the
planner, 0.6 m inflation; seed 1: 327 m, 6864 scans), a
differential drive along it (0.5 m/s, turns in place at 1 rad/s, 10 Hz), 720-beam A3-like
ray-cast scans (5 mm + 0.5 % noise, 2 % dropouts, 25 m), the matcher with the default config,
without odometry and with odometry of 2 % scale error. Printed: lost scans, the worst and
final position error, time per scan, and the map against the true one (built occupied cells
within one cell of a true wall; seen true walls within one cell of a built one), the figures
the sim mapping phase reports for the seed room (100 % / 82.7 %).

A stand-in for ``amrd sim --mapping`` on the hospital floor (the daemon drives the seed room's
route only): the same matcher, without the bus. ``python -m bench.slam_hospital [SEED] [WAYPOINTS]``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent


def _dilate(a: np.ndarray, iterations: int = 1) -> np.ndarray:
    a = a.copy()
    for _ in range(iterations):
        b = a.copy()
        b[1:] |= a[:-1]
        b[:-1] |= a[1:]
        c = b.copy()
        c[:, 1:] |= b[:, :-1]
        c[:, :-1] |= b[:, 1:]
        a = c
    return a


def route(grid, rng, waypoints: int, max_tries: int = 400):
    """A closed route: ``waypoints`` random free points, each reachable from the one before and
    with a way back to the first, then back to the first (the planner refuses a goal inside its
    inflation that it accepts as a start, so a point is kept only as a goal it reached)."""
    from amrd.config import AmrdConfig
    from amrd.planning.planner import GridPlanner, PlanningError

    cfg = AmrdConfig()
    planner = GridPlanner(grid, cfg.planner.replaced(inflation_radius_m=0.6, clearance_margin_m=0.0), cfg.robot)
    free = np.argwhere(grid.data == 0)

    def sample():
        r, c = free[rng.integers(len(free))]
        return ((c + 0.5) * grid.resolution + grid.origin[0], (r + 0.5) * grid.resolution + grid.origin[1])

    def plan(a, b):
        try:
            return planner.plan(a, b).points
        except PlanningError:
            return None

    start = None
    for _ in range(max_tries):  # the start must be a goal the planner reaches: the route ends there
        s, t = sample(), sample()
        if plan(t, s) is not None:
            start = s
            break
    if start is None:
        raise RuntimeError(f"no start the planner reaches in {max_tries} tries")
    legs, cur, kept = [], start, 1
    for _ in range(max_tries):
        if kept >= waypoints:
            break
        w = sample()
        leg = plan(cur, w)
        if leg is None or plan(w, start) is None:
            continue
        legs.append(leg)
        cur, kept = w, kept + 1
    back = plan(cur, start)
    assert back is not None  # every kept point has a way back
    legs.append(back)
    return np.vstack(legs)


def drive(path, v=0.5, w_max=1.0, dt=0.1):
    from amrd.geometry import wrap_angle

    x, y = path[0]
    th = math.atan2(path[1, 1] - y, path[1, 0] - x)
    poses = []
    for px, py in path[1:]:
        while True:
            d = math.hypot(px - x, py - y)
            if d < 1e-6:
                break
            e = wrap_angle(math.atan2(py - y, px - x) - th)
            th = wrap_angle(th + max(-w_max * dt, min(w_max * dt, e)))
            if abs(e) > 0.3:  # turn in place first
                poses.append((x, y, th))
                continue
            step = min(v * dt, d)
            x, y = x + step * math.cos(th), y + step * math.sin(th)
            poses.append((x, y, th))
            if step < v * dt:
                break
    return poses


def map_scores(built, truth):
    g = truth
    occ = np.argwhere(built.data == 100)
    c = ((built.origin[0] + (occ[:, 1] + 0.5) * built.resolution - g.origin[0]) / g.resolution).astype(int)
    r = ((built.origin[1] + (occ[:, 0] + 0.5) * built.resolution - g.origin[1]) / g.resolution).astype(int)
    inb = (c >= 0) & (r >= 0) & (c < g.width) & (r < g.height)
    true_occ = g.data == 100
    precision = float(np.mean(_dilate(true_occ)[r[inb], c[inb]])) if inb.any() else 0.0
    built_occ = np.zeros(g.data.shape, bool)
    built_occ[r[inb], c[inb]] = True
    kn = np.argwhere(built.data >= 0)
    kc = ((built.origin[0] + (kn[:, 1] + 0.5) * built.resolution - g.origin[0]) / g.resolution).astype(int)
    kr = ((built.origin[1] + (kn[:, 0] + 0.5) * built.resolution - g.origin[1]) / g.resolution).astype(int)
    ki = (kc >= 0) & (kr >= 0) & (kc < g.width) & (kr < g.height)
    known = np.zeros(g.data.shape, bool)
    known[kr[ki], kc[ki]] = True
    seen = true_occ & _dilate(known, 2)
    recall = float(np.mean(_dilate(built_occ)[seen])) if seen.any() else 0.0
    return precision, recall


def run(seed: int = 1, waypoints: int = 8, loop_closure: tuple[bool, ...] = (False,), **slam_changes) -> None:
    """``loop_closure``: run each case without (False) and / or with (True) the back end;
    ``slam_changes``: the ``slam`` section's parameters changed from their defaults."""
    from amrd.config import AmrdConfig
    from amrd.geometry import between, compose
    from amrd.maps import load_map
    from amrd.sim.raycast import RayCaster
    from amrd.slam import ScanMatcher

    grid = load_map(REPO / "etc" / "maps" / "hospital_floor.yaml").grid
    rng = np.random.default_rng(seed)
    path = route(grid, rng, waypoints)
    poses = drive(path)
    length = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
    caster = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    bear = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    print(f"hospital floor, offline mapping: seed {seed}, loop route of {length:.0f} m through {waypoints} "
          f"random points, {len(poses)} scans at 10 Hz")
    from amrd.slam.loopclosure import LoopCloser

    for use_odom, with_loops in [(o, lc) for o in (False, True) for lc in loop_closure]:
        noise = np.random.default_rng(seed + 1)
        cfg = AmrdConfig().slam.replaced(**slam_changes)
        m = ScanMatcher(cfg, initial_pose=poses[0])
        m.warm_up()
        closer = LoopCloser(cfg) if with_loops else None
        if closer is not None:
            closer.warm_up()
        times, worst, odom = [], 0.0, poses[0]
        loop_s = 0.0
        fe_poses = []
        for k, p in enumerate(poses):
            r = caster.scan(p, bear, 25.0)
            r = r + noise.normal(0.0, 0.005 + 0.005 * np.where(np.isfinite(r), r, 0.0), r.shape)
            keep = np.isfinite(r) & (noise.uniform(size=r.shape) > 0.02)
            if k:
                d = between(poses[k - 1], p)
                odom = compose(odom, (1.02 * d[0], d[1], d[2]))
            t0 = time.perf_counter()
            res = m.process(0.1 * k, r[keep], bear[keep], odom=odom if use_odom else None)
            t1 = time.perf_counter()
            times.append(t1 - t0)
            fe_poses.append(res.pose)
            if closer is not None:
                closer.add(0.1 * k, res.pose, res.covariance, m.points, res.status)
                loop_s += time.perf_counter() - t1
        t = np.array(times) * 1e3
        est = np.asarray(fe_poses)
        built = m.map
        label = 'odometry (2 % scale error)' if use_odom else 'no odometry'
        if closer is not None:
            t1 = time.perf_counter()
            closer.finish()
            est = closer.corrected(0.1 * np.arange(len(poses)), est)
            loop_s += time.perf_counter() - t1
            if closer.graph.loop_edges:
                built = closer.render()
            label += ", loop closure"
        err = np.hypot(est[:, 0] - np.asarray(poses)[:, 0], est[:, 1] - np.asarray(poses)[:, 1])
        worst = float(err.max())
        prec, rec = map_scores(built.to_occupancy_grid(), grid)
        print(f"  {label:41s} lost {m.lost_scans} scans, "
              f"{m.recoveries} recoveries, {m.recentres} window moves; position error worst {worst:.2f} m, "
              f"final {float(err[-1]):.2f} m; per scan median {np.median(t):.3f} "
              f"p99 {np.percentile(t, 99):.2f} ms; map: {prec * 100:.1f} % of built walls on true walls, "
              f"{rec * 100:.1f} % of seen true walls built (seed room: 82.7 % / 100 %)")
        if closer is not None:
            print(f"  {'':41s} loop closure: {closer.graph.nodes} key poses, {closer.candidates} searches, "
                  f"{closer.accepted_loops} loops accepted, {closer.rejected_loops} dropped, {len(closer.optimisations)} "
                  f"optimisations {closer.optimise_s:.2f} s; {loop_s:.1f} s in all = +{100 * loop_s / max(t.sum() / 1e3, 1e-9):.0f} % "
                  f"of the matcher's {t.sum() / 1e3:.1f} s")


if __name__ == "__main__":
    run(int(sys.argv[1]) if len(sys.argv) > 1 else 1, int(sys.argv[2]) if len(sys.argv) > 2 else 8, (False, True))
