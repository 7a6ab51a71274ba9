"""Time per scan of the scan matcher (matching + map update), log parsing excluded.

180 beams: the real ACES log (all 7374 scans); 360 and 1600 beams: a scripted drive through
the seed room (RayCaster scans with A3-like noise, 15 Hz), the default config throughout.
Figures: median and p90 of ``ScanMatcher.process`` per scan (each scan's fastest of
``REPEATS`` deterministic runs, against the load of a shared machine; the plain medians of
the runs are printed too), split into scans that only match and scans that also update the map
(every 0.1 m / 0.06 rad), the pre-search's share (the same scans with it off), and ratios
against hector_slam's
C++ figures measured on this machine (0.04 ms / 180 beams, 0.085 ms / 360 beams, median;
1600 beams: scaled per beam from 360). The in-run baseline is a numpy transform of the same
endpoints (machine load moves both), printed as a ratio too. Accuracy (an outcome, run outside
the benchmark lock): ``python -m bench.slam_accuracy``, ``python -m bench.slam_variants``.

The hector figures were measured with hector_mapping's node defaults, whose map update gate is
0.4 m / 0.9 rad (``map_update_distance_thresh`` / ``map_update_angle_thresh``), so it updates
its map on few scans; amrd's default gate is 0.1 m / 0.06 rad (a third of the seed-room scans
update the map). The product's default is what is measured first and what the target (issue 8:
within 2x of hector per beam, <= 0.17 ms at 360 beams) is judged on; the same scans with
hector's gate are printed after it, as the like-for-like comparison.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from amrd.config.sim import SimConfig

REPO = Path(__file__).resolve().parent.parent
ACES = Path(os.environ.get("AMRD_SLAM_DATA") or REPO.parent / "shared" / "data" / "slam") / "aces" / "aces.clf.gz"
HECTOR_MS = {180: 0.04, 360: 0.085}
HECTOR_ACES_MS = 0.053  # issue 13's figure of hector_slam on the ACES scans
HECTOR_GATE = dict(map_update_distance_m=0.4, map_update_angle_rad=0.9)  # hector_mapping's node defaults
TARGET_FACTOR = 2.0  # issue 8: within 2x of hector per beam
REPEATS = 3  # each case is run this often; each scan's fastest time is kept


def synthetic_scans(n_beams: int, rng):
    sys.path.insert(0, str(REPO / "tests"))
    from amrd.maps import load_map
    from amrd.sim.raycast import RayCaster

    caster = RayCaster(load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    from test_slam_matcher import scripted_path  # the same drive the accuracy test uses

    bear = np.linspace(-math.pi, math.pi, n_beams, endpoint=False)
    out = []
    for i, p in enumerate(scripted_path()):
        r = caster.scan(p, bear) + rng.normal(0.0, 0.01, n_beams)
        ok = np.isfinite(r)
        out.append((i / 15.0, r[ok], bear[ok]))
    return out


def aces_scans(n: int):
    from amrd.slam.logs import read_log

    out = []
    for i, s in enumerate(read_log(ACES)):
        if i >= n:
            break
        out.append((s.stamp, s.ranges, s.angles))
    return out  # (the first n scans of the log)


def time_scans(scans, repeats: int = REPEATS, **overrides):
    """Run the scans ``repeats`` times, each time with a fresh matcher (the runs are
    deterministic: every scan does the same work in each), and keep each scan's fastest time, so
    other processes on the machine inflate the figures less. Returns per-scan times (ms) of all
    scans, of those that only matched, of those that also updated the map, the in-run baseline,
    the last matcher and the plain median of each repeat (the spread that load causes)."""
    from amrd.config import AmrdConfig
    from amrd.slam.matcher import ScanMatcher

    best = np.full(len(scans), np.inf)
    best_base = np.full(len(scans), np.inf)
    run_medians = []
    for _ in range(repeats):
        m = ScanMatcher(AmrdConfig().slam.replaced(**overrides))
        m.warm_up()
        t_all, updated, base = [], [], []
        for stamp, r, a in scans:
            t0 = time.perf_counter()
            res = m.process(stamp, r, a)
            t_all.append(time.perf_counter() - t0)
            updated.append(res.map_updated)
            t0 = time.perf_counter()
            c, s = math.cos(res.pose[2]), math.sin(res.pose[2])
            fin = np.isfinite(r)
            px, py = r[fin] * np.cos(a[fin]), r[fin] * np.sin(a[fin])
            _ = (res.pose[0] + c * px - s * py, res.pose[1] + s * px + c * py)
            base.append(time.perf_counter() - t0)
        t = np.array(t_all) * 1e3
        run_medians.append(float(np.median(t)))
        best = np.minimum(best, t)
        best_base = np.minimum(best_base, np.array(base) * 1e3)
    upd = np.array(updated)
    return best, best[~upd], best[upd], best_base, m, run_medians


def main() -> int:
    rng = np.random.default_rng(0)
    cases = []
    if ACES.exists():
        cases.append((180, "ACES log, whole", aces_scans(10 ** 9)))
    else:
        print(f"bench_slam: {ACES} not found; 180 beams from the synthetic drive instead")
        cases.append((180, "seed-room drive", synthetic_scans(180, rng)))
    cases.append((360, "seed-room drive", synthetic_scans(360, rng)))
    cases.append((1600, "seed-room drive", synthetic_scans(1600, rng)))
    print("scan matcher, time per scan (ms): ScanMatcher.process = filter + Gauss-Newton on 3 levels + map update when due")
    medians = {}
    for beams, what, scans in cases:
        t_all, t_match, t_upd, base, m, runs = time_scans(scans)
        hector = HECTOR_MS.get(beams, HECTOR_MS[360] * beams / 360.0)
        medians[beams] = float(np.median(t_all))
        med, p90, p99 = (float(np.median(t_all)), float(np.percentile(t_all, 90)),
                         float(np.percentile(t_all, 99)))
        mm = float(np.median(t_match)) if t_match.size else float("nan")
        mu = float(np.median(t_upd)) if t_upd.size else float("nan")
        print(f"  {beams:5d} beams ({what}, {len(scans)} scans): median {med:.3f}  p90 {p90:.3f}  "
              f"p99 {p99:.3f} (issue 13: < 5 ms, x{p99 / 5.0:.2f})  "
              f"| match only {mm:.3f} ({t_match.size})  with map update {mu:.3f} ({t_upd.size})  "
              f"| lost {m.lost_scans}, recoveries {m.recoveries} | run medians {' '.join(f'{v:.3f}' for v in runs)}")
        print(f"        vs hector C++ {hector:.3f} ms{'' if beams in HECTOR_MS else ' (per-beam scaled)'}: "
              f"median x{med / hector:.2f}, match-only x{mm / hector:.2f}; vs numpy endpoint transform "
              f"(in-run baseline, {float(np.median(base)):.3f} ms): x{med / float(np.median(base)):.1f}; "
              f"15 Hz budget used: {100 * p90 / (1000 / 15):.1f} % at p90")
    print(f"  with hector_mapping's map update gate ({HECTOR_GATE['map_update_distance_m']} m / "
          f"{HECTOR_GATE['map_update_angle_rad']} rad), as the hector figures were measured:")
    for beams, _what, scans in cases:
        if beams not in HECTOR_MS:
            continue
        t_all, t_match, t_upd, _base, m, _runs = time_scans(scans, **HECTOR_GATE)
        med = float(np.median(t_all))
        print(f"  {beams:5d} beams: median {med:.3f} (map updated on {t_upd.size} of {t_all.size} scans, lost {m.lost_scans})"
              f"  vs hector C++ {HECTOR_MS[beams]:.3f} ms: x{med / HECTOR_MS[beams]:.2f}")
    # a ratio, not a verdict: timings on a shared machine move with its load (see the in-run baseline)
    print(f"  issue 8 target, {TARGET_FACTOR:g}x hector per beam (default config): median / target = "
          + ", ".join(f"x{medians[b] / (TARGET_FACTOR * HECTOR_MS[b]):.2f} at {b} beams "
                      f"(target {TARGET_FACTOR * HECTOR_MS[b]:.3f} ms{', the stated one' if b == 360 else ''})"
                      for b in sorted(HECTOR_MS)))
    if cases[0][1].startswith("ACES"):
        print(f"  issue 13 target on ACES: median within 2x of hector_slam on the same scans (issue 13 anchor "
              f"{HECTOR_ACES_MS} ms, so <= {2 * HECTOR_ACES_MS:.3f} ms): x{medians[180] / (2 * HECTOR_ACES_MS):.2f}")
        presearch_share(cases[0][2])
        local_front_end(cases[0][2])
    # accuracy is an outcome, not a timing: it runs outside the benchmark lock
    print("  accuracy: python -m bench.slam_accuracy (ACES, robustness), python -m bench.slam_variants "
          "(every variant x seed), python -m bench.slam_hospital")
    return 0


LOCAL_MAP_LENGTHS_M = (0.0, 8.0)  # the whole map, and the local front end (slam.local_map_length_m)


def local_front_end(scans) -> None:
    """The front end against the whole map and against local maps of the latest travel: the
    local maps take every insertion too (two of them, all levels) and empty a dropped one a
    little at each insertion."""
    for length in LOCAL_MAP_LENGTHS_M:
        t_all, t_match, t_upd, _base, m, _runs = time_scans(scans, local_map_length_m=length)
        lm = m.local_maps
        print(f"  local_map_length_m {length:g}{' (the whole map)' if not length else ''}: median {np.median(t_all):.3f}  "
              f"p99 {np.percentile(t_all, 99):.3f}  max {t_all.max():.2f} ms | match only {np.median(t_match):.3f}  "
              f"with map update {np.median(t_upd):.3f} ({t_upd.size}) | {lm.begun if lm else 0} local maps; "
              f"total {t_all.sum() / 1e3:.2f} s for the log")


def presearch_share(scans) -> None:
    """What the pre-search (``slam.presearch_*``) costs: the same scans with it off, and the
    share of scans it runs on (it starts a second match when the first is poor)."""
    from amrd.slam import matcher as matcher_mod

    calls = [0]
    orig = matcher_mod.ScanMatcher._presearch

    def counted(self, *a):
        calls[0] += 1
        return orig(self, *a)

    matcher_mod.ScanMatcher._presearch = counted  # type: ignore[method-assign]
    try:
        on, *_ = time_scans(scans)
    finally:
        matcher_mod.ScanMatcher._presearch = orig  # type: ignore[method-assign]
    off, *_ = time_scans(scans, presearch_below_match_fraction=0.0)
    share = calls[0] / (REPEATS * len(scans))
    print(f"  pre-search: runs on {100 * share:.1f} % of the ACES scans; median {np.median(on):.3f} ms with it, "
          f"{np.median(off):.3f} ms without (x{np.median(on) / np.median(off):.2f}); p99 {np.percentile(on, 99):.3f} / "
          f"{np.percentile(off, 99):.3f} ms; total {on.sum() / 1e3:.2f} / {off.sum() / 1e3:.2f} s for the log")


if __name__ == "__main__":
    sys.exit(main())
