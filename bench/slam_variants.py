"""Variants of a real log that real logs have: re-timed (stamp jitter, middleware bursts,
swapped neighbours), decimated, with range noise; and the relative-pose error of ``amrd slam``'s
default (the matcher and its loop closure; ``--no-loop-closure``: the matcher alone) on each,
against the reference relations of the original clock.

Each variant is a function ``(scans, rng) -> list[LogScan]`` in FILE order, which the offline
front end puts in time order (``TimeOrdered``, as ``amrd slam`` does), so a variant exercises
the reader as well as the matcher. ``where`` of every variant record is the index of the
original scan, so a pose is scored at the original stamp (the relations' clock) whatever stamp
the variant gave it.

Used by ``bench.slam_accuracy`` (every variant, whole log) and ``tests/test_slam_timing.py``
(one short case).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from amrd.slam.logs import TimeOrdered

BURST_GAP_S = 0.009  # scans of one middleware burst are stamped this far apart


def _copy(scans, stamps=None, ranges=None):
    out = []
    for i, s in enumerate(scans):
        out.append(dataclasses.replace(s, stamp=float(stamps[i]) if stamps is not None else s.stamp,
                                       ranges=ranges[i] if ranges is not None else s.ranges,
                                       where=s.where if s.where.startswith("#") else f"#{i}"))
    return out


def original(scans, rng):
    return _copy(scans)


def jitter(scans, rng, amplitude_s: float = 0.05):
    """Every stamp moved by a uniform +-amplitude (neighbours closer than that swap order)."""
    st = np.array([s.stamp for s in scans]) + rng.uniform(-amplitude_s, amplitude_s, len(scans))
    return _copy(scans, st)


def bursts(scans, rng, max_burst: int = 4):
    """A middleware that holds scans and hands them on in bursts of 1..max_burst, each stamped
    on receipt: the burst's last scan's time plus BURST_GAP_S per scan. Gaps become a few ms
    inside a burst and several scan periods between bursts; no stamp goes back."""
    st = np.array([s.stamp for s in scans])
    out = st.copy()
    i = 0
    while i < len(st):
        k = int(rng.integers(1, max_burst + 1))
        j = min(i + k, len(st))
        out[i:j] = st[j - 1] + BURST_GAP_S * np.arange(j - i)
        i = j
    return _copy(scans, out)


def swapped(scans, rng, share: float = 0.1):
    """A share of neighbouring records swapped in the file, stamps intact (the reader restores
    their order)."""
    c = _copy(scans)
    i = 0
    while i + 1 < len(c):
        if rng.uniform() < share:
            c[i], c[i + 1] = c[i + 1], c[i]
            i += 2
        else:
            i += 1
    return c


def decimate(k: int):
    """Every k-th scan from ``phase`` (``run_variant`` passes seed % k, so seeds 0..k-1 cover
    every phase: each is another log, a turn's decisive scan falls in one and not another)."""
    def every_kth(scans, rng, phase: int = 0):
        return [s for i, s in enumerate(_copy(scans)) if i % k == phase % k]

    every_kth.phases = k  # type: ignore[attr-defined]

    every_kth.__name__ = f"every_{k}"
    return every_kth


def noisy(sigma_m: float):
    def with_noise(scans, rng):
        rs = []
        for s in scans:
            r = s.ranges + rng.normal(0.0, sigma_m, s.ranges.shape)
            rs.append(np.where(np.isfinite(s.ranges), np.maximum(r, 0.0), s.ranges))
        return _copy(scans, ranges=rs)

    with_noise.__name__ = f"noise_{sigma_m * 1000:g}mm"
    return with_noise


#: name -> variant; the targets of issue 13 hold on each of them
VARIANTS: dict[str, Callable] = {
    "jitter +-50 ms": jitter,
    "middleware bursts (9 ms apart)": bursts,
    "10 % neighbours swapped": swapped,
    "every 2nd scan": decimate(2),
    "every 3rd scan": decimate(3),
    "range noise 1 cm": noisy(0.01),
}


def run_variant(scans, variant, params, relations, *, seed: int = 0, use_odom: bool = False,
                loop_closure: bool | None = None):
    """(summary of the relation errors, OfflineResult, TimeOrdered) of ``variant`` of ``scans``;
    ``loop_closure`` as ``run_offline`` takes it (None: ``params.loop_closure.enabled``, the live
    service's switch, off by default; ``amrd slam`` runs it unless told not to)."""
    from amrd.slam.evaluation import relation_errors
    from amrd.slam.offline import run_offline

    rng = np.random.default_rng(seed)
    phases = getattr(variant, "phases", 0)
    recs = variant(scans, rng, phase=seed % phases) if phases else variant(scans, rng)
    ordered = TimeOrdered(recs, params.log_reorder_window_s, "variant")
    true_stamp = {}
    for r in recs:
        true_stamp.setdefault(r.stamp, scans[int(r.where[1:])].stamp)
    res = run_offline(ordered, params, use_odom=use_odom, loop_closure=loop_closure)
    stamps = np.array([true_stamp[t] for t in res.stamps])
    order = np.argsort(stamps, kind="stable")
    summary = relation_errors(stamps[order], res.poses[order], relations).summary()
    if res.frontend_poses is not None:  # the matcher's own, before the loop closure
        summary["frontend_trans_mean_m"] = relation_errors(stamps[order], res.frontend_poses[order],
                                                           relations).summary()["trans_mean_m"]
    return summary, res, ordered


SEEDS = (0, 1, 2)


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.slam_variants [--no-loop-closure] [SEED ...]``: every variant of ACES x
    seed (decimation: seed % k is the phase), no odometry, ``amrd slam``'s default (loop closure
    on; ``--no-loop-closure``: the matcher alone); one line per run and the worst per variant.
    A lost event is the front end's. Outcome figures, not timings: run it outside the benchmark
    lock (``nice``)."""
    import argparse
    import sys

    from amrd.config import AmrdConfig
    from amrd.slam.evaluation import read_relations

    try:
        from bench import slam_accuracy
    except ImportError:  # run as a script from bench/
        import slam_accuracy  # type: ignore[no-redef]
    ap = argparse.ArgumentParser(prog="python -m bench.slam_variants")
    ap.add_argument("--loop-closure", action=argparse.BooleanOptionalAction, default=True,
                    help="the matcher's loop closure behind it, as amrd slam runs by default")
    ap.add_argument("seeds", nargs="*", type=int)
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    seeds = tuple(args.seeds) or SEEDS
    if not (slam_accuracy.ACES / "aces.clf.gz").exists():
        print(f"slam_variants: ACES log not found under {slam_accuracy.ACES}")
        return 1
    scans = slam_accuracy._scans()
    rel = read_relations(slam_accuracy.ACES / "aces.relations")
    cfg = AmrdConfig().slam
    under = runs = 0
    print(f"ACES variants, no odometry, {'with loop closure' if args.loop_closure else 'the matcher alone'}: "
          f"relative-pose error (m) against GMapping's {slam_accuracy.GMAPPING_M} m; lost = lost scans / events")
    for name, variant in VARIANTS.items():
        phases = getattr(variant, "phases", 0)
        worst = 0.0
        for seed in seeds:
            if phases and seed >= phases and seed % phases in [s % phases for s in seeds if s < seed]:
                continue  # the same phase again: the same log
            s, res, _o = run_variant(scans, variant, cfg, rel, seed=seed, loop_closure=args.loop_closure)
            m = res.matcher
            c = res.loop_closer
            loops = (f"  loops {c.accepted_loops} ({c.rejected_loops} dropped), front end {s['frontend_trans_mean_m']:.4f} m"
                     if c is not None else "")
            ok = s["trans_mean_m"] < slam_accuracy.GMAPPING_M and m.lost_events == 0
            under += ok
            runs += 1
            worst = max(worst, s["trans_mean_m"])
            print(f"  {name:32s} {'phase' if phases else 'seed'} {seed % phases if phases else seed}: "
                  f"{s['trans_mean_m']:.4f} m  rot {s['rot_mean_deg']:.3f} deg  lost {m.lost_scans}/{m.lost_events}  "
                  f"recoveries {m.recoveries} (jumps {m.jumps}){loops}  {'ok' if ok else 'MISSED'}",
                  flush=True)
        print(f"  {name:32s} worst {worst:.4f} m (x{worst / slam_accuracy.GMAPPING_M:.2f} of GMapping)")
    print(f"  {under} of {runs} runs under GMapping's {slam_accuracy.GMAPPING_M} m with no lost event")
    return 0 if under == runs else 2


if __name__ == "__main__":
    raise SystemExit(main())
