"""``amrd slam --log FILE --out TRAJ.txt [--map-out NAME] [--use-odom] [--no-loop-closure]``: the
scan matcher and its loop closure offline over a CARMEN log, an amrd recording or an MCAP
recording (see ``amrd/slam/logs.py``)."""

from __future__ import annotations

import argparse
import sys

from .tool_config import add_config_argument, tool_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log", required=True, help="CARMEN log (.clf / .log, gzip or plain), amrd recording (.amrdlog) or MCAP recording (amrd record)")
    p.add_argument("--out", required=True, help="trajectory file to write: one line per scan (see --format)")
    p.add_argument("--format", choices=("amrd", "tum"), default="amrd",
                   help="amrd: 'timestamp x y theta'; tum: 'timestamp tx ty tz qx qy qz qw' (TUM RGB-D, read by evo)")
    p.add_argument("--map-out", metavar="NAME", help="also save the map as NAME.pgm + NAME.yaml (ROS map_server)")
    p.add_argument("--use-odom", action="store_true", help="use the log's odometry as the prediction of each match")
    p.add_argument("--loop-closure", action=argparse.BooleanOptionalAction, default=True,
                   help="pose graph, loop search and optimisation behind the matcher; the trajectory and the map "
                        "from the optimised poses (on by default; --no-loop-closure: the matcher alone)")
    add_config_argument(p, "its slam and robot.laser sections")
    p.add_argument("--max-range", type=float, default=None, help="readings at or beyond this (m) are 'no return' (CARMEN FLASER)")
    p.add_argument("--max-scans", type=int, default=None, help="stop after this many scans")
    p.add_argument("--relations", help="reference relations file: print the Kümmerle et al. relative-pose error")
    p.add_argument("--quiet", action="store_true", help="no progress output")


def run(args: argparse.Namespace) -> int:
    from ..slam.logs import LogError, read_log
    from ..slam.offline import run_offline, write_trajectory, write_trajectory_tum

    cfg = tool_config(args.config, "amrd slam")
    if cfg is None:
        return 2

    from ..warmup import announce_first_run, groups

    if not args.quiet:
        kernel_groups = groups("scan matcher", "loop closure") if args.loop_closure else groups("scan matcher")
        announce_first_run("amrd slam", kernel_groups, lambda t: print(t, file=sys.stderr, flush=True))

    def progress(i, m):
        if not args.quiet and i % 500 == 0:
            print(f"scan {i}: pose ({m.pose[0]:.2f}, {m.pose[1]:.2f}, {m.pose[2]:.2f}) {m.status}, "
                  f"lost {m.lost_scans}", file=sys.stderr)

    try:
        scans = read_log(args.log, args.max_range, cfg.slam.log_reorder_window_s)
        result = run_offline(scans, cfg.slam, use_odom=args.use_odom,
                             progress=progress, max_scans=args.max_scans,
                             laser_pose=(cfg.robot.laser.x_m, cfg.robot.laser.y_m, cfg.robot.laser.theta_rad),
                             loop_closure=args.loop_closure)
    except (LogError, ValueError) as exc:
        print(f"amrd slam: {exc}", file=sys.stderr)
        return 1
    (write_trajectory_tum if args.format == "tum" else write_trajectory)(args.out, result.stamps, result.poses)
    m = result.matcher
    t = result.process_s * 1e3
    print(f"log: {scans.scans} scans in time order; {scans.reordered} put back in order (window "
          f"{scans.window_s:g} s), {scans.duplicates} exact duplicates dropped")
    print(f"{len(result.stamps)} scans -> {args.out}; lost {m.lost_scans} scans in {m.lost_events} events, "
          f"{m.recoveries} recoveries ({m.jumps} of them matches farther than the robot can have moved), {m.map_updates} map updates; per scan median {float(__import__('numpy').median(t)):.3f} ms")
    if m.local_maps is not None:
        print(f"front end: matched against the latest {0.5 * m.local_maps.length_m:g}-{m.local_maps.length_m:g} m of travel "
              f"(slam.local_map_length_m), {m.local_maps.begun} local maps")
    lc = result.loop_closer
    if lc is not None:
        print(f"loop closure: {lc.graph.nodes} key poses, {len(lc.submaps)} submaps; {lc.candidates} loop searches, "
              f"{lc.accepted_loops} loops accepted, {lc.rejected_loops} dropped by the optimisation as inconsistent; "
              f"{len(lc.optimisations)} optimisations in {lc.optimise_s:.2f} s; loop closure {result.loop_s:.2f} s in all, "
              f"matcher {float(result.process_s.sum()):.2f} s")
    if args.map_out:
        from ..maps import save_map

        grid = lc.render().to_occupancy_grid() if lc is not None and lc.graph.loop_edges else m.map.to_occupancy_grid()
        path = save_map(grid, args.map_out)
        print(f"map -> {path}{' (drawn from the optimised poses)' if lc is not None and lc.graph.loop_edges else ''}")
    if args.relations:
        from ..slam.evaluation import read_relations, relation_errors

        s = relation_errors(result.stamps, result.poses, read_relations(args.relations)).summary()
        print(f"relations: {s['used']} used, {s['skipped']} skipped; translational {s['trans_mean_m']:.4f} +- "
              f"{s['trans_std_m']:.4f} m, rotational {s['rot_mean_deg']:.3f} +- {s['rot_std_deg']:.3f} deg")
    return 0
