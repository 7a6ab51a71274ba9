"""Time per 1600-point scan of the obstacle layer (``ObstacleLayer.update_scan``: re-centre the
rolling window, clear along every beam, mark the endpoints, clear the footprint), beside the scan
matcher (``ScanMatcher.process``) on the same scans.

Scans: 1600 beams ray cast in the true world (RayCaster, A3-like 1 % noise) along a scripted
drive, once in the seed room (short beams, 1-5 m) and once in the hospital floor's corridors with
ten people around the robot (long beams: clearing runs to the raytrace range). The layer uses
the default ``costmap`` config (8 m window at 0.05 m, marking to 4 m, clearing to 5 m).
Each scan's fastest of ``REPEATS`` runs is kept (against the load of a shared machine).
Target (issue 12): at most 1 ms per 1600-point scan; printed as median / target and p99 / target.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent
TARGET_MS = 1.0
REPEATS = 3
BEAMS = 1600
MOUNT = (0.10, 0.0, 0.0)


def drive(start, waypoints, step_m=0.05):
    """Poses every ``step_m`` along straight legs through ``waypoints`` (heading along the leg)."""
    out = []
    x, y = start
    for wx, wy in waypoints:
        d = math.hypot(wx - x, wy - y)
        th = math.atan2(wy - y, wx - x)
        n = max(1, int(d / step_m))
        for k in range(n):
            out.append((x + (wx - x) * k / n, y + (wy - y) * k / n, th))
        x, y = wx, wy
    return out


def world_scans(map_file, poses, obstacles=(), seed=0):
    from amrd.config import config_from_dict
    from amrd.maps import load_map
    from amrd.sim.obstacles import ObstacleSet
    from amrd.sim.raycast import RayCaster

    grid = load_map(REPO / map_file).grid
    caster = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    specs = config_from_dict({"sim": {"obstacles": list(obstacles)}}).sim.obstacles
    obs = ObstacleSet(specs)
    rng = np.random.default_rng(seed)
    bear = np.linspace(-math.pi, math.pi, BEAMS, endpoint=False)
    out = []
    for i, p in enumerate(poses):
        t = i / 15.0
        c, s = math.cos(p[2]), math.sin(p[2])
        laser = (p[0] + c * MOUNT[0], p[1] + s * MOUNT[0], p[2])
        r = caster.scan(laser, bear, 25.0, obs.shapes_at(t) if len(obs) else None)
        r = r * (1.0 + rng.normal(0.0, 0.01, BEAMS))
        ok = np.isfinite(r)
        out.append((t, p, r[ok], bear[ok]))
    return out


def time_layer(scans):
    from amrd.config import AmrdConfig
    from amrd.costmap import ObstacleLayer

    cfg = AmrdConfig()
    cm, fp = cfg.costmap, cfg.robot.footprint
    best = np.full(len(scans), np.inf)
    for _ in range(REPEATS):
        layer = ObstacleLayer(cm, fp)
        layer.warm_up()
        for i, (_t, pose, r, a) in enumerate(scans):
            t0 = time.perf_counter()
            layer.update_scan(pose, MOUNT, a, r)
            best[i] = min(best[i], (time.perf_counter() - t0) * 1e3)
    return best


def time_matcher(scans):
    from amrd.config import AmrdConfig
    from amrd.slam.matcher import ScanMatcher

    best = np.full(len(scans), np.inf)
    for _ in range(REPEATS):
        m = ScanMatcher(AmrdConfig().slam)
        m.warm_up()
        for i, (t, _pose, r, a) in enumerate(scans):
            t0 = time.perf_counter()
            m.process(t, r, a)
            best[i] = min(best[i], (time.perf_counter() - t0) * 1e3)
    return best


def main() -> int:
    cases = [("seed room", "etc/maps/seed_room.yaml",
              drive((0.0, 0.0), [(1.0, 0.0), (1.0, 2.6), (3.8, 2.8), (3.8, 0.2), (0.3, 0.2)]), ())]
    from amrd.sim.obstacles import load_scenario, scenario_run

    hospital = REPO / "etc" / "scenarios" / "hospital_ten_people.yaml"
    run = scenario_run(hospital)
    cases.append(("hospital corridors, 10 people", run["map"], drive(run["start"][:2], run["goals"][:2]),
                  [s.model_dump() for s in load_scenario(hospital)]))
    print(f"obstacle layer, time per {BEAMS}-point scan (ms), fastest of {REPEATS} runs per scan; "
          f"target <= {TARGET_MS:g} ms")
    for name, map_file, poses, obstacles in cases:
        scans = world_scans(map_file, poses, obstacles)
        lay = time_layer(scans)
        mat = time_matcher(scans)
        pts = float(np.mean([len(s[2]) for s in scans]))
        lm, lp = float(np.median(lay)), float(np.percentile(lay, 99))
        mm = float(np.median(mat))
        print(f"  {name} ({len(scans)} scans, {pts:.0f} points each on average):")
        print(f"    obstacle layer  median {lm:.3f}  p99 {lp:.3f}  max {float(lay.max()):.3f}"
              f"  | median / target x{lm / TARGET_MS:.2f}, p99 / target x{lp / TARGET_MS:.2f}")
        print(f"    scan matcher    median {mm:.3f}  p99 {float(np.percentile(mat, 99)):.3f}"
              f"  | obstacle layer / scan matcher x{lm / mm:.2f} (medians)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
