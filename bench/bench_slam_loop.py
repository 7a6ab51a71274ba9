"""Loop closure (``amrd/slam/loopclosure.py``): what it does to accuracy and what it costs.

``python -m bench slam_loop`` (``python -m bench slam`` runs it after the front end's bench):
  1. the pose graph's solver: a 3001-node synthetic graph (75 laps of a 10 m square, 1 m
     steps, 83 loops) optimised by GTSAM and by SciPy's least_squares: time and final cost;
  2. ACES without odometry, loop closure off and on: the relative-pose error (Kümmerle et al.)
     as a ratio to Cartographer's 0.0375 m and split into the relations under ``SPLIT_S`` and
     the longer ones, the loops found / accepted / dropped, and the time loop closure adds to
     the matcher's (issue 13: at most +20 %);
  3. every variant of ACES (``bench/slam_variants.py``) with loop closure: against GMapping's
     0.060 m, next to the same variant without it;
  4. the hospital floor route (``bench/slam_hospital.py``) with and without loop closure.
``BENCH_SLAM_LOOP_VARIANTS=0`` leaves out 3, ``BENCH_SLAM_LOOP_HOSPITAL=0`` leaves out 4 (an outcome run,
minutes on a loaded machine: ``python -m bench.slam_hospital`` outside the lock). Times are wall and CPU (the process's, over the
matcher's calls and over the loop closure's): on a loaded machine the CPU ratio is the steadier.
The logs are looked for in ``<repo>/../shared/data/slam`` (``AMRD_SLAM_DATA`` overrides it).
Timings are one run on a shared machine (the bench lock keeps other benches off it, not other
work); the ratio to the matcher's time in the same run is the figure to read.
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DATA = Path(os.environ.get("AMRD_SLAM_DATA") or REPO.parent / "shared" / "data" / "slam")
CARTOGRAPHER_M = 0.0375
GMAPPING_M = 0.060
TIME_TARGET = 0.20  # issue 13: loop closure adds at most 20 % to a log's time
SPLIT_S = 5.0  # relations spanning less: the front end's local accuracy; longer: revisits, what loop closure corrects
LOCAL_MAP_LENGTHS_M = (0.0, 8.0)  # slam.local_map_length_m: the whole map (the default), local maps


def solver_comparison() -> None:
    from amrd.geometry import between, compose
    from amrd.slam.posegraph import EDGE_LOOP, PoseGraph, optimise

    rng = np.random.default_rng(1)
    truth = [(0.0, 0.0, 0.0)]
    for _lap in range(75):
        for _side in range(4):
            for k in range(10):
                truth.append(compose(truth[-1], (1.0, 0.0, math.pi / 2 if k == 9 else 0.0)))
    g = PoseGraph()
    g.add_node(truth[0])
    info = np.diag([1 / 0.02 ** 2, 1 / 0.02 ** 2, 1 / 0.005 ** 2])
    pose = truth[0]
    for k, (a, b) in enumerate(zip(truth[:-1], truth[1:])):
        d = between(a, b)
        d = (d[0] + rng.normal(0, 0.02), d[1] + rng.normal(0, 0.02), d[2] + rng.normal(0, 0.005))
        pose = compose(pose, d)
        g.add_node(pose)
        g.add_edge(k, k + 1, d, info)
    n = len(truth)
    for step in (1, 5, 20):
        for i in range(0, n - 40 * step, 97):
            g.add_edge(i, i + 40 * step, between(truth[i], truth[i + 40 * step]), np.diag([400.0, 400.0, 1e4]), EDGE_LOOP)
    p, ij, z, L, kind = g.arrays()
    t = np.asarray(truth)
    print(f"  pose graph: {n} nodes, {ij.shape[0] - n + 1} loops; dead-reckoned worst error "
          f"{np.hypot(*(p[:, :2] - t[:, :2]).T).max():.2f} m")
    for backend in ("gtsam", "scipy"):
        t0 = time.perf_counter()
        r = optimise(p, ij, z, L, kind, backend=backend)
        wall = time.perf_counter() - t0
        print(f"    {backend:6s} {wall:6.2f} s ({r.solves} solves), cost {r.cost_before:.0f} -> {r.cost_after:.1f}, "
              f"worst error {np.hypot(*(r.poses[:, :2] - t[:, :2]).T).max():.3f} m")


def aces(variants: bool = True) -> None:
    from amrd.config import AmrdConfig
    from amrd.slam.evaluation import read_relations, relation_errors
    from amrd.slam.logs import read_log
    from amrd.slam.offline import run_offline

    aces_dir = DATA / "aces"
    if not (aces_dir / "aces.clf.gz").exists():
        print(f"  ACES log not found under {aces_dir} (set AMRD_SLAM_DATA): skipped")
        return
    scans = list(read_log(aces_dir / "aces.clf.gz"))
    rel = read_relations(aces_dir / "aces.relations")
    cfg = AmrdConfig().slam
    run_offline(scans[:50], cfg, loop_closure=True)  # compile / load every kernel and import GTSAM first
    print(f"  ACES, no odometry ({len(scans)} scans), the front end against the whole map and against local maps (slam.local_map_length_m):")
    for length, on in [(length, on) for length in LOCAL_MAP_LENGTHS_M for on in (False, True)]:
        res = run_offline(scans, cfg.replaced(local_map_length_m=length), loop_closure=on)
        err = relation_errors(res.stamps, res.poses, rel)
        s, sp = err.summary(), err.by_span(SPLIT_S)
        match_s = float(res.process_s.sum())
        line = (f"    local map {length:g} m, loop closure {'on ' if on else 'off'} trans {s['trans_mean_m']:.4f} +- {s['trans_std_m']:.4f} m "
                f"(/ Cartographer {CARTOGRAPHER_M}: x{s['trans_mean_m'] / CARTOGRAPHER_M:.2f}; relations under {SPLIT_S:g} s "
                f"{sp['short_trans_mean_m']:.4f} m ({sp['short']}), longer {sp['long_trans_mean_m']:.4f} m ({sp['long']})), "
                f"rot {s['rot_mean_deg']:.3f} deg; matcher {match_s:.2f} s")
        c = res.loop_closer
        if c is not None:
            line += (f"; loop closure {res.loop_s:.2f} s = +{100 * res.loop_s / match_s:.0f} % (target +{100 * TIME_TARGET:.0f} %: "
                     f"x{res.loop_s / match_s / TIME_TARGET:.1f}), CPU {res.loop_cpu_s:.2f} s against the matcher's "
                     f"{res.match_cpu_s:.2f} s = +{100 * res.loop_cpu_s / max(res.match_cpu_s, 1e-9):.0f} %; of which optimisation {c.optimise_s:.2f} s "
                     f"({len(c.optimisations)}), search {c.search_s:.2f} s ({c.candidates}, {c.search_lookups / 1e6:.1f} M endpoints looked up); {c.graph.nodes} key poses, "
                     f"{c.accepted_loops} loops accepted, {c.rejected_loops} dropped")
        print(line, flush=True)
    if not variants:
        return
    try:
        from bench import slam_variants
    except ImportError:  # run as a script from bench/
        import slam_variants  # type: ignore[no-redef]
    print("  ACES variants, no odometry, loop closure off / on (/ GMapping 0.060 m):")
    for name, variant in slam_variants.VARIANTS.items():
        out = []
        for on in (False, True):
            s, res, _o = slam_variants.run_variant(scans, variant, cfg.replaced(loop_closure={**cfg.loop_closure.model_dump(),
                                                                                               "enabled": on}), rel)
            out.append((s["trans_mean_m"], res))
        (off, _r0), (lc, r1) = out
        c = r1.loop_closer
        print(f"    {name:32s} {off:.4f} -> {lc:.4f} m (x{off / GMAPPING_M:.2f} -> x{lc / GMAPPING_M:.2f}); "
              f"lost {r1.matcher.lost_scans} scans in {r1.matcher.lost_events} events; "
              f"{c.accepted_loops if c else 0} loops, {c.rejected_loops if c else 0} dropped; "
              f"+{100 * r1.loop_s / float(r1.process_s.sum()):.0f} % time", flush=True)


def main() -> int:
    print("loop closure: pose graph, branch-and-bound loop search, robust optimisation")
    solver_comparison()
    # BENCH_SLAM_LOOP_VARIANTS=0: ACES itself only (the variants take most of the bench's time)
    aces(variants=os.environ.get("BENCH_SLAM_LOOP_VARIANTS", "1") != "0")
    try:
        from bench import slam_hospital
    except ImportError:  # run as a script from bench/
        import slam_hospital  # type: ignore[no-redef]
    if os.environ.get("BENCH_SLAM_LOOP_HOSPITAL", "1") != "0":
        slam_hospital.run(loop_closure=(False, True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
