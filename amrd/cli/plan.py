"""``amrd plan``: plan a path on a map file and print it as JSON (seed §5.1-5.3, Fig. 5.2).

    amrd plan --map etc/maps/seed_room.yaml --start 0 0 --goal 3.8 2.8 [--inflation seed_square]
              [--image out.png]

Prints one JSON object: ``ok``, the map, start, goal, ``path_length_m``, ``planning_time_s``,
``expanded`` and ``points`` ([[x, y], ...] in the map frame); a refused request prints ``ok:
false`` with ``reason`` and ``error`` and exits 1. ``--image`` writes the debug picture of the
seed's Fig. 5.2: free white, obstacles black, unknown grey, the inflation dark grey, the cells the
search touched green, the path red, the start (blue disc) and goal (magenta cross), a scale bar
and a legend; cells are scaled up so the map is at least 800 px wide. Defaults come from the config (``--config``) or the built-in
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
    # the options override the config's planner section, which checks them; --inflation none (a
    # point robot, which the robot's config does not offer) is the round inflation of radius 0
    point_robot = args.inflation == "none"
    if point_robot and args.radius not in (None, 0.0):
        return _fail(f"--radius {args.radius:g} contradicts --inflation none (a point robot)")
    options = (("inflation", "--inflation", "round" if point_robot else args.inflation),
               ("boundary_cells", "--boundary-cells", args.boundary_cells),
               ("inflation_radius_m", "--radius", 0.0 if point_robot else args.radius),
               ("algorithm", "--algorithm", args.algorithm), ("neighbours", "--neighbours", args.neighbours),
               ("heuristic", "--heuristic", args.heuristic), ("path_spacing_m", "--spacing", args.spacing),
               ("clearance_margin_m", "--margin", args.margin), ("goal_snap_radius_m", "--snap", args.snap),
               ("smooth", "--no-smooth", False if args.no_smooth else None),
               ("unknown_is_free", "--unknown-free", True if args.unknown_free else None))
    try:
        pc = cfg.planner.replaced(**{key: value for key, _option, value in options if value is not None})
    except ConfigError as exc:
        option_of = {key: option for key, option, _value in options}
        return _fail("; ".join(option_of.get(line.split(":")[0], line.split(":")[0]) + line[line.index(":"):]
                               for line in exc.errors))
    inflation = "none" if point_robot else pc.inflation
    try:
        mf = load_map(resolve_map_path(args.map))
    except MapError as exc:
        return _fail(str(exc))
    try:
        planner = GridPlanner(mf.grid, pc, cfg.robot, image=mf.image if inflation == "seed_square" else None)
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
            write_debug_image(args.image, mf, planner, None, args.start, args.goal)
        return 1
    out.update(ok=True, path_length_m=round(res.length_m, 4), planning_time_s=round(res.planning_time_s, 6),
               expanded=res.expanded, goal_snapped=res.goal_snapped, start_snapped=res.start_snapped, clearance=res.clearance,
               points=[[round(float(x), 4), round(float(y), 4)] for x, y in res.points])
    if args.image:
        try:
            write_debug_image(args.image, mf, planner, res, args.start, args.goal)
        except OSError as exc:
            return _fail(f"cannot write {args.image}: {exc.strerror or exc}")
        out["image"] = args.image
    print(json.dumps(out))
    return 0


# Fig. 5.2's colours, and the markers drawn over them
COLOURS = {"free": (255, 255, 255), "unknown": (205, 205, 205), "inflated": (90, 90, 90), "obstacle": (0, 0, 0),
           "explored": (0, 200, 0), "path": (230, 0, 0), "start": (0, 90, 255), "goal": (255, 0, 200)}
MIN_IMAGE_WIDTH_PX = 800


def _nice_length_m(max_m: float) -> float:
    """The largest 1, 2 or 5 x 10^k metres not above ``max_m`` (a scale bar's length)."""
    k = math.floor(math.log10(max_m))
    for m in (5, 2, 1):
        if m * 10 ** k <= max_m:
            return float(m * 10 ** k)
    return float(10 ** k)


def debug_image(mf, planner, res, start=None, goal=None, *, min_width_px: int = MIN_IMAGE_WIDTH_PX):
    """Fig. 5.2 as an RGB image: the map, the inflation, the explored cells, the path, the start
    and goal markers, a scale bar and a legend below the map. Each cell is a k x k block, k the
    smallest integer that makes the map at least ``min_width_px`` wide (1 for big maps)."""
    import numpy as np
    from PIL import Image, ImageDraw, ImageFont

    from ..maps import map_to_image
    from ..planning import INFLATED, OBSTACLE, UNKNOWN

    cls = planner.classes[::-1]
    rgb = np.full(cls.shape + (3,), 255, dtype=np.uint8)
    rgb[cls == UNKNOWN] = COLOURS["unknown"]
    rgb[cls == INFLATED] = COLOURS["inflated"]
    rgb[cls == OBSTACLE] = COLOURS["obstacle"]
    if res is not None and res.explored is not None:
        rgb[res.explored[::-1]] = COLOURS["explored"]
    g = mf.grid
    k = max(1, math.ceil(min_width_px / g.width))
    rgb = np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)
    map_h, map_w = rgb.shape[:2]
    font_px = max(12, min(28, map_w // 60))
    font = ImageFont.load_default(size=font_px)
    line_h = int(font_px * 1.6)
    legend = [("free", "free"), ("obstacle", "obstacle"), ("inflated", "inflation (robot radius)"), ("unknown", "unknown"),
              ("explored", "explored by the search"), ("path", "path"), ("start", "start"), ("goal", "goal")]
    per_row = 4
    legend_h = line_h * math.ceil(len(legend) / per_row) + line_h // 2
    im = Image.new("RGB", (map_w, map_h + legend_h), (255, 255, 255))
    im.paste(Image.fromarray(rgb, mode="RGB"), (0, 0))
    draw = ImageDraw.Draw(im)

    def to_px(x: float, y: float) -> tuple[float, float]:
        r, c = map_to_image(np.array([x]), np.array([y]), resolution=g.resolution, height=g.height, origin=g.origin)
        return float(c[0]) * k, float(r[0]) * k  # map_to_image: fractional cells, centres at +0.5

    width = max(2, k // 2, map_w // 400)
    if res is not None:
        draw.line([to_px(float(x), float(y)) for x, y in res.points], fill=COLOURS["path"], width=width, joint="curve")
    radius = max(5, 3 * width)
    if start is not None:
        cx, cy = to_px(*start)
        draw.ellipse([cx - radius, cy - radius, cx + radius, cy + radius], fill=COLOURS["start"], outline=(0, 0, 0))
    if goal is not None:
        cx, cy = to_px(*goal)
        draw.line([cx - radius, cy - radius, cx + radius, cy + radius], fill=COLOURS["goal"], width=max(3, width))
        draw.line([cx - radius, cy + radius, cx + radius, cy - radius], fill=COLOURS["goal"], width=max(3, width))
    # scale bar, bottom left of the map, on a white box so that it reads over any cell
    px_per_m = k / g.resolution
    bar_m = _nice_length_m(0.25 * map_w / px_per_m)
    bar_px = int(round(bar_m * px_per_m))
    label = f"{bar_m:g} m"
    x0, y1 = line_h // 2, map_h - line_h // 2
    text_w = draw.textlength(label, font=font)
    draw.rectangle([x0 - 4, y1 - line_h - 8, x0 + max(bar_px, text_w) + 4, y1 + 4], fill=(255, 255, 255), outline=(0, 0, 0))
    draw.rectangle([x0, y1 - 6, x0 + bar_px, y1], fill=(0, 0, 0))
    draw.text((x0, y1 - line_h - 4), label, fill=(0, 0, 0), font=font)
    # legend below the map
    cell_w = map_w // per_row
    for i, (key, text) in enumerate(legend):
        lx = (i % per_row) * cell_w + line_h // 2
        ly = map_h + line_h // 4 + (i // per_row) * line_h
        sw = line_h - 8
        draw.rectangle([lx, ly + 2, lx + sw, ly + 2 + sw], fill=COLOURS[key], outline=(0, 0, 0))
        draw.text((lx + sw + 6, ly + 2), text, fill=(0, 0, 0), font=font)
    return im


def write_debug_image(path: str, mf, planner, res, start=None, goal=None) -> None:
    from amrd.fsutil import atomic_writer

    ext = path.rsplit(".", 1)[-1].lower() if "." in path else "png"
    with atomic_writer(path) as fh:
        debug_image(mf, planner, res, start, goal).save(fh, format={"jpg": "JPEG", "pgm": "PPM", "ppm": "PPM"}.get(ext, ext.upper()))
