"""A map without a size limit, proven at building scale: an L-shaped corridor 500 m east then
500 m north (a 500 m x 500 m bounding box at 0.05 m: 10^8 cells), driven by the scan matcher
(360 1-degree beams, 25 m range, 0.2 m per scan, odometry = the true motion: this bench is
about the map's memory and its file, not about drift), in its default 2048-cell window.

Printed: the memory of the window (fixed) and of the pieces it left behind against the area
seen (known cells), bytes per square metre seen, the dense equivalents of the bounding box, the
process's peak RSS, and the one map_server PGM + YAML written at the end, read back with Pillow
and PyYAML (what map_server's own loader reads) and checked against the true walls.

The world is generated in 80 m chunks round the robot (the true building would be 10^8 cells
too), each ray-cast with the simulator's ``RayCaster``; the corridor is 3 m wide with a 1 m door
niche every 4 m on alternating sides (features along it).
"""

from __future__ import annotations

import math
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from amrd.config.sim import SimConfig

RES = 0.05
LEG_M = 500.0
WIDTH_M = 3.0
STEP_M = 0.2
CHUNK_M = 80.0  # ray-cast world round the robot; rebuilt every CHUNK_STEP_M of travel
CHUNK_STEP_M = 20.0
RANGE_M = 25.0
WALL_TOL_CELLS = 3  # a built wall cell counts as right within 0.15 m of a true one


def free_space(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The corridor's floor at world points: leg 1 along y in [0, W] for x in [-1, LEG + W],
    leg 2 along x in [LEG, LEG + W] for y in [0, LEG]; niches 1 m wide, 0.5 m deep."""
    w = WIDTH_M
    leg1 = (x >= -1.0) & (x <= LEG_M + w) & (y >= 0.0) & (y <= w)
    leg2 = (x >= LEG_M) & (x <= LEG_M + w) & (y >= 0.0) & (y <= LEG_M)
    ph1, ph2 = np.mod(x, 8.0), np.mod(y, 8.0)
    n1 = (x >= 1.0) & (x <= LEG_M - 2.0) & (((ph1 >= 2.0) & (ph1 < 3.0) & (y > w) & (y <= w + 0.5))
                                            | ((ph1 >= 6.0) & (ph1 < 7.0) & (y < 0.0) & (y >= -0.5)))
    n2 = (y >= w + 2.0) & (y <= LEG_M - 2.0) & (((ph2 >= 2.0) & (ph2 < 3.0) & (x > LEG_M + w) & (x <= LEG_M + w + 0.5))
                                                | ((ph2 >= 6.0) & (ph2 < 7.0) & (x < LEG_M) & (x >= LEG_M - 0.5)))
    return leg1 | leg2 | n1 | n2


def wall_cells(free: np.ndarray, thickness: int = 3) -> np.ndarray:
    """Occupied: cells within ``thickness`` cells (4-neighbour steps) of the floor, not floor."""
    grown = free.copy()
    for _ in range(thickness):
        g = grown.copy()
        g[1:, :] |= grown[:-1, :]
        g[:-1, :] |= grown[1:, :]
        g[:, 1:] |= grown[:, :-1]
        g[:, :-1] |= grown[:, 1:]
        grown = g
    return grown & ~free


def chunk(center):
    """The true world in a CHUNK_M square round ``center`` (an OccupancyGrid, whole cells of
    the global 0.05 m lattice, so chunks agree with each other)."""
    from amrd.maps.grid import OccupancyGrid

    n = int(CHUNK_M / RES)
    c0 = math.floor((center[0] - 0.5 * CHUNK_M) / RES)
    r0 = math.floor((center[1] - 0.5 * CHUNK_M) / RES)
    xs = (c0 + np.arange(n) + 0.5) * RES
    ys = (r0 + np.arange(n) + 0.5) * RES
    free = free_space(xs[None, :], ys[:, None])
    data = np.where(wall_cells(free), 100, 0).astype(np.int8)
    return OccupancyGrid(data, RES, (c0 * RES, r0 * RES, 0.0))


def route():
    """Poses every STEP_M along the corridor's centre line, a turn in place at the corner."""
    c = 0.5 * WIDTH_M
    out = [(x, c, 0.0) for x in np.arange(1.0, LEG_M + c, STEP_M)]
    out += [(LEG_M + c, c, 0.5 * math.pi * k / 10) for k in range(1, 11)]
    out += [(LEG_M + c, y, 0.5 * math.pi) for y in np.arange(c + STEP_M, LEG_M, STEP_M)]
    return out


def main() -> int:
    import yaml
    from PIL import Image

    from amrd.config import AmrdConfig
    from amrd.maps import save_map
    from amrd.sim.raycast import RayCaster
    from amrd.slam import LOST, ScanMatcher

    Image.MAX_IMAGE_PIXELS = None  # a 500 m x 500 m map is 10^8 pixels, over Pillow's decompression-bomb warning
    cfg = AmrdConfig().slam
    path = route()
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    rng = np.random.default_rng(1)
    m = ScanMatcher(cfg, initial_pose=path[0])
    m.warm_up()
    caster, built_at = None, None
    lost, worst = 0, 0.0
    t0 = time.perf_counter()
    t_match = 0.0
    for i, p in enumerate(path):
        if built_at is None or max(abs(p[0] - built_at[0]), abs(p[1] - built_at[1])) > CHUNK_STEP_M:
            built_at = (p[0], p[1])
            caster = RayCaster(chunk(built_at), occupied_threshold=SimConfig().physics.obstacle_threshold)
        r = caster.scan(p, bear, RANGE_M) + rng.normal(0.0, 0.01, bear.size)
        ok = np.isfinite(r)
        ts = time.perf_counter()
        res = m.process(0.1 * i, r[ok], bear[ok], odom=p)
        t_match += time.perf_counter() - ts
        lost += res.status == LOST
        worst = max(worst, math.hypot(res.pose[0] - p[0], res.pose[1] - p[1]))
        if i % 1000 == 0:
            print(f"  scan {i} of {len(path)} at ({p[0]:.0f}, {p[1]:.0f}) m, {len(m.map.pieces)} pieces, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    drive_s = time.perf_counter() - t0
    window = sum(a.nbytes for g in m.map.levels for a in (g.logodds, g.value, g.marks, g.hit_mean))
    pieces = sum(pc.nbytes for pc in m.map.pieces)
    seen_cells = sum(int(pc.known.sum()) for pc in m.map.pieces) + int(m.map.finest.known_mask().sum())
    seen_m2 = seen_cells * RES * RES
    t1 = time.perf_counter()
    grid = m.map.to_occupancy_grid()
    with tempfile.TemporaryDirectory() as tmp:
        ypath = save_map(grid, str(Path(tmp) / "corridor_500m"))
        save_s = time.perf_counter() - t1
        meta = yaml.safe_load(Path(ypath).read_text())
        ipath = Path(tmp) / meta["image"]
        size_mb = ipath.stat().st_size / 1e6
        with Image.open(ipath) as im:
            img = np.asarray(im)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    width_m, height_m = grid.width * RES, grid.height * RES
    # every occupied cell of the saved image within WALL_TOL_CELLS of a true wall cell
    occ = np.argwhere(img == 0)
    wx = meta["origin"][0] + (occ[:, 1] + 0.5) * RES
    wy = meta["origin"][1] + (img.shape[0] - 1 - occ[:, 0] + 0.5) * RES
    near = np.zeros(len(occ), dtype=bool)
    k = WALL_TOL_CELLS
    for i in range(-k, k + 1):
        for j in range(-k, k + 1):
            x, y = wx + i * RES, wy + j * RES
            wall = ~free_space(x, y)
            grown = np.zeros(len(occ), dtype=bool)
            for a in range(-3, 4):
                for b in range(-3, 4):
                    if abs(a) + abs(b) <= 3 and (a or b):
                        grown |= free_space(x + a * RES, y + b * RES)
            near |= wall & grown
    dense_f32 = grid.width * grid.height * 5  # the pieces' format (float32 log-odds + known) over the bounding box
    dense_window = grid.width * grid.height * 24 * 4 / 3  # the matcher's window format over it, all levels
    print(f"L corridor {LEG_M:.0f} m + {LEG_M:.0f} m at {RES} m: {len(path)} scans in {drive_s:.0f} s "
          f"(matcher {1e3 * t_match / len(path):.2f} ms per scan, machine load included), lost {lost}, "
          f"worst pose error {worst:.3f} m, {m.recentres} window moves")
    print(f"  map {grid.width} x {grid.height} cells = {width_m:.0f} m x {height_m:.0f} m; "
          f"area seen {seen_m2:.0f} m^2 ({100 * seen_cells / (grid.width * grid.height):.2f} % of the bounding box)")
    print(f"  memory: window {window / 1e6:.0f} MB (fixed, {cfg.size_cells} cells, {cfg.levels} levels); "
          f"pieces {pieces / 1e6:.1f} MB in {len(m.map.pieces)} = {pieces / seen_m2:.0f} B per m^2 seen "
          f"(dense bounding box: {dense_f32 / 1e6:.0f} MB as pieces, {dense_window / 1e9:.1f} GB as a window); "
          f"peak RSS {peak_mb:.0f} MB (includes rendering the whole map once for the file)")
    print(f"  saved one map_server PGM + YAML in {save_s:.1f} s: {meta['image']} {img.shape[1]} x {img.shape[0]} px, "
          f"{size_mb:.0f} MB, resolution {meta['resolution']}, read back with Pillow / PyYAML; "
          f"{100 * near.mean():.1f} % of its {len(occ)} occupied cells within {WALL_TOL_CELLS * RES:.2f} m of a true wall")
    ok = (width_m >= LEG_M and height_m >= LEG_M and lost == 0 and near.mean() > 0.95
          and img.shape == (grid.height, grid.width))
    print(f"  >= 500 m x 500 m: {'yes' if ok else 'NO'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
