"""Relative-pose error of ``amrd slam`` on the ACES log (Kümmerle et al. 2009 metric).

``python -m bench.slam_accuracy`` runs the offline front end (the same ``ScanMatcher`` as the
service, default config) over ``<repo>/../shared/data/slam/aces/aces.clf.gz`` without odometry and
with ``--use-odom``, and prints translational / rotational mean +- std over all relations (and of
their squares), next to the published baselines of ``shared/data/slam/README.md``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ACES = REPO.parent / "shared" / "data" / "slam" / "aces"

# shared/data/slam/README.md (translational, m, mean +- std)
BASELINES = [
    ("scan matching only (Kümmerle 2009)", 0.173, 0.614),
    ("RBPF / GMapping (Kümmerle 2009)", 0.060, 0.049),
    ("graph mapping (Kümmerle 2009)", 0.044, 0.044),
    ("Cartographer (Hess et al. 2016)", 0.0375, 0.0426),
    ("hector_slam C++ with odometry (README, run here)", 0.103, 0.309),
]


def evaluate(use_odom: bool):
    from amrd.config import AmrdConfig
    from amrd.slam.evaluation import read_relations, relation_errors
    from amrd.slam.logs import read_log
    from amrd.slam.matcher import MatcherParams
    from amrd.slam.offline import run_offline

    scans = list(read_log(ACES / "aces.clf.gz"))  # parse first: parsing is not part of the timing
    t0 = time.perf_counter()
    res = run_offline(scans, MatcherParams.from_config(AmrdConfig().slam), use_odom=use_odom)
    wall = time.perf_counter() - t0
    err = relation_errors(res.stamps, res.poses, read_relations(ACES / "aces.relations"))
    return res, err.summary(), wall


def main() -> int:
    if not (ACES / "aces.clf.gz").exists():
        print(f"slam_accuracy: ACES log not found under {ACES} (shared/ must sit beside the repo)")
        return 1
    print("ACES (7374 scans, 1279 relations): relative-pose error, Kümmerle et al. 2009")
    rows = []
    for use_odom in (False, True):
        res, s, wall = evaluate(use_odom)
        m = res.matcher
        label = "amrd, with odometry prior" if use_odom else "amrd, no odometry"
        rows.append((label, s))
        print(f"  {label:28s} trans {s['trans_mean_m']:.4f} +- {s['trans_std_m']:.4f} m   "
              f"rot {s['rot_mean_deg']:.3f} +- {s['rot_std_deg']:.3f} deg   "
              f"(squares: {s['trans2_mean_m2']:.4f} +- {s['trans2_std_m2']:.4f} m^2, "
              f"{s['rot2_mean_deg2']:.3f} +- {s['rot2_std_deg2']:.3f} deg^2)")
        print(f"  {'':28s} {s['used']} relations used, {s['skipped']} skipped; lost {m.lost_scans} scans in "
              f"{m.lost_events} events, {m.recoveries} recoveries; non-finite poses: "
              f"{int((~__import__('numpy').isfinite(res.poses)).any(axis=1).sum())}; {wall:.1f} s for the log")
    print("  published translational error on ACES (m, mean +- std):")
    best = rows[0][1]["trans_mean_m"]
    for name, mean, std in BASELINES:
        print(f"    {name:48s} {mean:.4f} +- {std:.4f}   amrd (no odometry) / this = {best / mean:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
