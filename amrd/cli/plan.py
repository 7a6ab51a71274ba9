"""``amrd plan``: plan a path on a map file and print it as JSON (seed §5.1-5.3, Fig. 5.2).

    amrd plan --map etc/maps/seed_room.yaml --start 0 0 --goal 3.8 2.8 [--inflation seed_square]
              [--image out.png]

Prints one JSON object: ``ok``, the map, start, goal, ``path_length_m``, ``planning_time_s``,
``expanded`` and ``points`` ([[x, y], ...] in the map frame); a refused request prints ``ok:
false`` with ``reason`` and ``error`` and exits 1. ``--image`` writes the debug picture of the
seed's Fig. 5.2: free white, obstacles black, unknown grey, the inflation dark grey, the cells the
search touched green, the path red. Defaults come from the config (``--config``) or the built-in
defaults; the options override them. Exit codes: 0 planned, 1 refused, 2 bad map or options.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="ROS map_server YAML (PGM or PNG image)")
    p.add_argument("--start", nargs=2, type=float, required=True, metavar=("X", "Y"), help="start in the map frame (m)")
    p.add_argument("--goal", nargs=2, type=float, required=True, metavar=("X", "Y"), help="goal in the map frame (m)")
    p.add_argument("--config", help="amrd YAML config for the planner/robot defaults")
    p.add_argument("--inflation", choices=["round", "seed_square", "none"], help="obstacle inflation (default: config)")
    p.add_argument("--boundary-cells", type=int, help="seed_square boundary B in cells (seed: 5)")
    p.add_argument("--radius", type=float, help="round inflation radius (m); default the robot radius")
    p.add_argument("--neighbours", choices=["8", "rays"], help="8-connected, or the seed's ray neighbours")
    p.add_argument("--algorithm", choices=["jps", "astar"], help="8-connected search algorithm")
    p.add_argument("--heuristic", choices=["octile", "euclidean"], help="A* heuristic")
    p.add_argument("--spacing", type=float, help="spacing of the output points (m)")
    p.add_argument("--no-smooth", action="store_true", help="keep the raw 8-connected path (no line-of-sight shortcuts)")
    p.add_argument("--margin", type=float, help="preferred extra clearance beyond the inflation (m); 0 = shortest path")
    p.add_argument("--snap", type=float, help="snap a blocked goal to the nearest free cell within this radius (m)")
    p.add_argument("--unknown-free", action="store_true", help="treat unknown cells as traversable")
    p.add_argument("--image", metavar="OUT.png", help="write the Fig. 5.2 debug image")


def _fail(msg: str) -> int:
    print(f"amrd plan: {msg}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    from ..config import AmrdConfig, ConfigError, load_config
    from ..maps import MapError, load_map, resolve_map_path
    from ..planning import GridPlanner, PlanningError

    try:
        cfg = load_config(args.config) if args.config else AmrdConfig()
    except ConfigError as exc:
        return _fail(str(exc))
    pc = cfg.planner
    inflation = args.inflation or pc.inflation
    radius = args.radius if args.radius is not None else (pc.inflation_radius_m if pc.inflation_radius_m is not None else cfg.robot.footprint.effective_radius_m)
    boundary = args.boundary_cells if args.boundary_cells is not None else pc.boundary_cells
    spacing = args.spacing if args.spacing is not None else pc.path_spacing_m
    snap = args.snap if args.snap is not None else pc.goal_snap_radius_m
    margin = args.margin if args.margin is not None else pc.clearance_margin_m
    for name, v, ok in (("--radius", radius, radius >= 0), ("--boundary-cells", boundary, boundary >= 0),
                        ("--spacing", spacing, spacing > 0), ("--snap", snap, snap >= 0), ("--margin", margin, margin >= 0)):
        if not (ok and math.isfinite(v)):
            return _fail(f"{name} must be a finite number {'> 0' if name == '--spacing' else '>= 0'}, got {v}")
    try:
        mf = load_map(resolve_map_path(args.map))
    except MapError as exc:
        return _fail(str(exc))
    try:
        planner = GridPlanner(mf.grid, inflation=inflation, boundary_cells=boundary, inflation_radius_m=radius,
                              free_threshold_byte=pc.free_threshold_byte, unknown_is_free=args.unknown_free or pc.unknown_is_free,
                              image=mf.image if inflation == "seed_square" else None,
                              algorithm=args.algorithm or pc.algorithm, neighbours=args.neighbours or pc.neighbours,
                              heuristic=args.heuristic or pc.heuristic, ray_count=pc.ray_count,
                              ray_length_cells=pc.ray_length_cells, smooth=not args.no_smooth and pc.smooth,
                              spacing_m=spacing, goal_snap_radius_m=snap, clearance_margin_m=margin)
        from ..warmup import announce_first_run, groups

        announce_first_run("amrd plan", groups("planner"), lambda t: print(t, file=sys.stderr, flush=True))
        planner.warm_up()
    except ValueError as exc:
        return _fail(str(exc))
    out: dict = {"map": mf.yaml_path, "start": list(args.start), "goal": list(args.goal), "inflation": inflation,
                 "algorithm": planner.algorithm, "neighbours": planner.neighbours}
    try:
        res = planner.plan(tuple(args.start), tuple(args.goal), record=bool(args.image))
    except PlanningError as exc:
        out.update(ok=False, reason=exc.reason, error=str(exc))
        print(json.dumps(out))
        if args.image:
            write_debug_image(args.image, mf, planner, None)
        return 1
    out.update(ok=True, path_length_m=round(res.length_m, 4), planning_time_s=round(res.planning_time_s, 6),
               expanded=res.expanded, goal_snapped=res.goal_snapped, start_snapped=res.start_snapped, clearance=res.clearance,
               points=[[round(float(x), 4), round(float(y), 4)] for x, y in res.points])
    if args.image:
        try:
            write_debug_image(args.image, mf, planner, res)
        except OSError as exc:
            return _fail(f"cannot write {args.image}: {exc.strerror or exc}")
        out["image"] = args.image
    print(json.dumps(out))
    return 0


def debug_image(mf, planner, res):
    """RGB array (top row first) of Fig. 5.2: the map, the inflation, the explored cells, the path."""
    import numpy as np
    from PIL import Image, ImageDraw

    from ..maps import map_to_image
    from ..planning import INFLATED, OBSTACLE, UNKNOWN

    cls = planner.classes[::-1]
    rgb = np.full(cls.shape + (3,), 255, dtype=np.uint8)
    rgb[cls == UNKNOWN] = (205, 205, 205)
    rgb[cls == INFLATED] = (90, 90, 90)
    rgb[cls == OBSTACLE] = (0, 0, 0)
    if res is not None and res.explored is not None:
        rgb[res.explored[::-1]] = (0, 200, 0)
    im = Image.fromarray(rgb, mode="RGB")
    if res is not None:
        g = mf.grid
        rows, cols = map_to_image(res.points[:, 0], res.points[:, 1], resolution=g.resolution, height=g.height, origin=g.origin)
        draw = ImageDraw.Draw(im)
        width = max(1, max(g.shape) // 400)
        # map_to_image gives fractional pixels with centres at +0.5; PIL addresses pixel centres
        draw.line([(float(c) - 0.5, float(r) - 0.5) for r, c in zip(rows, cols)], fill=(230, 0, 0), width=width)
    return im


def write_debug_image(path: str, mf, planner, res) -> None:
    from amrd.fsutil import atomic_writer

    ext = path.rsplit(".", 1)[-1].lower() if "." in path else "png"
    with atomic_writer(path) as fh:
        debug_image(mf, planner, res).save(fh, format={"jpg": "JPEG", "pgm": "PPM", "ppm": "PPM"}.get(ext, ext.upper()))
