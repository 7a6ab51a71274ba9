"""Relative-pose error of ``amrd slam`` on the ACES log (Kümmerle et al. 2009 metric).

``python -m bench.slam_accuracy`` runs the offline front end alone (the same ``ScanMatcher`` as
the service, default config; ``amrd slam --no-loop-closure``: ``amrd slam`` adds loop closure by
default, whose figures ``python -m bench slam_loop`` prints) over ``<repo>/../shared/data/slam/aces/aces.clf.gz`` without odometry and
with ``--use-odom``, and prints translational / rotational mean +- std over all relations (and of
their squares), next to the published baselines of ``shared/data/slam/README.md``; then issue
13's targets on the re-timed, decimated and noisy variants (``bench.slam_variants``).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
# the public logs sit in shared/ beside the repository; AMRD_SLAM_DATA names another folder (a worktree)
ACES = Path(os.environ.get("AMRD_SLAM_DATA") or REPO.parent / "shared" / "data" / "slam") / "aces"

# shared/data/slam/README.md (translational, m, mean +- std)
BASELINES = [
    ("scan matching only (Kümmerle 2009)", 0.173, 0.614),
    ("RBPF / GMapping (Kümmerle 2009)", 0.060, 0.049),
    ("graph mapping (Kümmerle 2009)", 0.044, 0.044),
    ("Cartographer (Hess et al. 2016)", 0.0375, 0.0426),
    ("hector_slam C++ with odometry (README, run here)", 0.103, 0.309),
]


# Robustness: the same log without odometry under small changes of the parameters. A matcher that
# is right only at its tuned point is not robust; every variation is printed, none is hidden.
VARIATIONS = [
    ("prior weights x0.5", dict(prior_weight_translation=2.0, prior_weight_rotation=2.0)),
    ("prior weights x2", dict(prior_weight_translation=8.0, prior_weight_rotation=8.0)),
    ("map update every 0.05 m / 0.03 rad", dict(map_update_distance_m=0.05, map_update_angle_rad=0.03)),
    ("map update every 0.2 m / 0.1 rad", dict(map_update_distance_m=0.2, map_update_angle_rad=0.1)),
    ("iterations (3, 3, 6)", dict(iterations_per_level=(3, 3, 6))),
    ("iterations (10, 10, 20)", dict(iterations_per_level=(10, 10, 20))),
    ("no early stop", dict(convergence_tol_cells=0.0, coarse_convergence_tol_cells=0.0)),
    ("free 2-D velocity model", dict(nonholonomic_prediction=False)),
    ("sub-cell surface off (cell centres)", dict(subcell_switch_cells=0.0)),
]

_SCANS = None


def _scans():
    global _SCANS
    from amrd.slam.logs import read_log

    if _SCANS is None:
        _SCANS = list(read_log(ACES / "aces.clf.gz"))  # parse first: parsing is not part of the timing
    return _SCANS


def evaluate(use_odom: bool, **overrides):
    from amrd.config import AmrdConfig
    from amrd.slam.evaluation import read_relations, relation_errors
    from amrd.slam.offline import run_offline

    scans = _scans()
    t0 = time.perf_counter()
    res = run_offline(scans, AmrdConfig().slam.replaced(**overrides), use_odom=use_odom)
    wall = time.perf_counter() - t0
    err = relation_errors(res.stamps, res.poses, read_relations(ACES / "aces.relations"))
    return res, err.summary(), wall


CARTOGRAPHER_M = 0.0375  # issue 13's anchors
GMAPPING_M = 0.060
P99_TARGET_MS = 5.0


def targets(rows) -> None:
    """Issue 13's targets as ratios: every re-timed / decimated / noisy variant of ACES (no
    odometry) against GMapping, the log with odometry against the odometry alone, p99 per scan."""
    import numpy as np

    from amrd.config import AmrdConfig
    from amrd.slam.evaluation import read_relations, relation_errors

    try:
        from bench import slam_variants
    except ImportError:  # run as a script from bench/
        import slam_variants  # type: ignore[no-redef]
    scans = _scans()
    rel = read_relations(ACES / "aces.relations")
    cfg = AmrdConfig().slam
    print("  issue 13 targets (no odometry unless said; ratio < 1 meets the target):")
    print(f"    ACES / Cartographer {CARTOGRAPHER_M} m: x{rows[0][1]['trans_mean_m'] / CARTOGRAPHER_M:.2f}")
    for name, variant in slam_variants.VARIANTS.items():
        s, res, o = slam_variants.run_variant(scans, variant, cfg, rel)
        m = res.matcher
        p99 = float(np.percentile(res.process_s, 99) * 1e3)
        print(f"    {name:32s} trans {s['trans_mean_m']:.4f} m / GMapping {GMAPPING_M}: x{s['trans_mean_m'] / GMAPPING_M:.2f}; "
              f"lost {m.lost_scans} scans in {m.lost_events} events, {m.recoveries} recoveries; {o.reordered} reordered, "
              f"{o.duplicates} duplicates; p99 {p99:.2f} ms (one run, machine load included)")
    odo = np.array([sc.odom for sc in scans])
    e_odo = relation_errors(np.array([sc.stamp for sc in scans]), odo, rel).summary()
    print(f"    with odometry {rows[1][1]['trans_mean_m']:.4f} m / odometry alone {e_odo['trans_mean_m']:.4f} m: "
          f"x{rows[1][1]['trans_mean_m'] / e_odo['trans_mean_m']:.2f}")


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
    print("  robustness, no odometry, one parameter changed at a time (translational / rotational mean +- std):")
    means = [rows[0][1]["trans_mean_m"]]
    for name, kw in VARIATIONS:
        res, v, _wall = evaluate(False, **kw)
        means.append(v["trans_mean_m"])
        print(f"    {name:36s} trans {v['trans_mean_m']:.4f} +- {v['trans_std_m']:.4f} m   rot {v['rot_mean_deg']:.3f} +- "
              f"{v['rot_std_deg']:.3f} deg   lost {res.matcher.lost_scans}, recoveries {res.matcher.recoveries}")
    good = sum(1 for v in means if v < 0.173)
    print(f"    {good} of {len(means)} settings beat the scan-matching-only baseline (0.173 m); worst mean {max(means):.4f} m, "
          f"median {sorted(means)[len(means) // 2]:.4f} m")
    targets(rows)
    print("  published translational error on ACES (m, mean +- std):")
    best = rows[0][1]["trans_mean_m"]
    for name, mean, std in BASELINES:
        print(f"    {name:48s} {mean:.4f} +- {std:.4f}   amrd (no odometry) / this = {best / mean:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
