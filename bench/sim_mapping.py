"""The simulated mapping phase (``amrd sim --mapping``) on the shipped hospital floor against the
seed room, measured in the same run: ``python bench/sim_mapping.py [--case NAME ...] [--length M]``
(run it under the machine-wide benchmark lock: it does not take it itself).

Each case runs the seed room's fixed loop (0.25 m/s) and then a closed tour planned on the
hospital floor (``mapping.plan_route``, from (14, 18), 0.5 m/s), both through the daemon as
``amrd sim --mapping`` drives them, and prints per map: the share of the true walls with a built
wall within one cell (all of them, and those the laser could see from the path), the share of
built walls on true ones (precision), slam/pose's error against the truth, the scan matcher's
counters (lost scans, loops) and the hospital's figures over the seed room's. Cases:
``plain`` (the matcher alone), ``odom`` (with the wheel odometry), ``odom_loops`` (and the live
loop closure), ``loops`` (loop closure without wheel odometry), ``default`` (the shipped config).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

CASES: dict[str, dict | None] = {
    "default": None,
    "plain": {"use_wheel_odometry": False, "loop_closure.enabled": False},
    "odom": {"use_wheel_odometry": True, "loop_closure.enabled": False},
    "loops": {"use_wheel_odometry": False, "loop_closure.enabled": True},
    "odom_loops": {"use_wheel_odometry": True, "loop_closure.enabled": True},
}


def _line(label: str, r: dict) -> str:
    h = r["scan_matcher"]
    loops = (f", loops {h.get('loops_accepted', 0)} accepted / {h.get('loop_searches', 0)} searches, "
             f"{h.get('optimisations', 0)} optimisations" if "key_poses" in h else "")
    return (f"  {label:12s} {r['route_m']:5.0f} m in {r['sim_s']:5.0f} sim s ({r['wall_time_s']:4.0f} s wall): "
            f"walls {100 * r['recall']:5.1f} % of all, {100 * r['seen_recall']:5.1f} % of seen; precision "
            f"{100 * r['precision']:5.1f} %; pose error worst {r['pose_error_max_m']:.3f} m, median {r['pose_error_median_m']:.3f} m, "
            f"final {r['pose_error_final_m']:.3f} m; lost {h.get('lost_scans', 0)}, dropped {h.get('dropped', 0)}, "
            f"collisions {r['collisions']}{loops}")


async def run_case(name: str, length_m: float, time_scale: float, seed: int, route_seed: int, out: str) -> None:
    from amrd.experiment import mapping as MP
    from amrd.experiment.runner import load_base_config

    slam = CASES[name]
    res = {}
    for world in ("seed_room", "hospital"):
        base = load_base_config(str(REPO / "etc" / "sim.yaml"))
        assert base.sim is not None
        if world == "seed_room":
            opts = MP.MappingOptions(out=out, name=f"{name}_seed_room", seed=seed, time_scale=time_scale, slam=slam)
        else:
            base.sim.map_file = str(REPO / "etc" / "maps" / "hospital_floor.yaml")
            base.sim.start.x_m, base.sim.start.y_m, base.sim.start.theta_rad = 14.0, 18.0, 0.0
            opts = MP.MappingOptions(out=out, name=f"{name}_hospital", seed=seed, time_scale=time_scale, slam=slam, route=None,
                                     route_length_m=length_m, route_seed=route_seed,
                                     turn_in_place_rad=MP.PLANNED_TURN_IN_PLACE_RAD, max_speed_mps=MP.PLANNED_MAX_SPEED_MPS)
        t0 = time.monotonic()
        res[world] = await MP.run_mapping(base, opts, progress=lambda m, t0=t0: print(f"    [{time.monotonic() - t0:5.0f} s] {m}", flush=True))
        print(_line(world, res[world]), flush=True)
    s, h = res["seed_room"], res["hospital"]
    print(f"  hospital / seed room: walls seen {h['seen_recall'] / s['seen_recall']:.3f}, precision "
          f"{h['precision'] / s['precision']:.3f} (target: both >= 1)", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="case(s) to run (default: odom, odom_loops)")
    ap.add_argument("--length", type=float, default=250.0, help="the hospital tour's length (m)")
    ap.add_argument("--time-scale", type=float, default=2.0, help="sim seconds per wall second")
    ap.add_argument("--seed", type=int, default=1, help="the sim's noise seed")
    ap.add_argument("--route-seed", type=int, default=2, help="the tour's random points' seed")
    args = ap.parse_args(argv)
    out = tempfile.mkdtemp(prefix="sim_mapping_")
    print(f"sim mapping phase: seed room (fixed loop) and hospital floor (planned tour {args.length:.0f} m, route seed "
          f"{args.route_seed}), sim seed {args.seed}, time scale {args.time_scale:g}; load {os.getloadavg()[0]:.2f}", flush=True)
    for name in args.case or ["odom", "odom_loops"]:
        print(f"case {name}: slam {CASES[name] or 'as shipped'}", flush=True)
        t0 = time.monotonic()
        asyncio.run(run_case(name, args.length, args.time_scale, args.seed, args.route_seed, out))
        print(f"  ({time.monotonic() - t0:.0f} s; load {os.getloadavg()[0]:.2f}; maps in {out})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
