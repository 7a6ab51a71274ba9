"""Writes ``sim_building.clf.gz``, ``sim_building.relations`` and ``sim_building.truth``: a
CARMEN log of a drive through a generated office building and its reference relations, in the
ACES log's formats (the suite's stand-in for ACES on a clean checkout, whose log cannot be
redistributed). ``python tests/data/sim_building/make_log.py`` from the repository; seeded, so
it writes the same files again.

The building (``building``): a 56 x 36 m floor, a 2.5 m wide corridor round a block of rooms,
a doorway every 3.5-5 m along both walls of the corridor, half of them open into a 3-4 m deep
room, half closed 0.2 m back (a door in its frame), and between each two a cabinet, bench or
cart 0.3-0.5 m out from the wall: ACES's kind of floor, where every stretch of corridor has
things within the laser's range that a beam meets across the corridor (a bare corridor longer
than the range cannot tell motion along it to any laser-only matcher: the hospital floor's
are). The drive: along the corridor's centre
line, counter-clockwise from its south-west corner, at 0.5 m/s with turns in place at 1 rad/s,
one scan every 0.2 s (10 cm of travel or 0.2 rad of turn between scans). The laser: a
SICK-like 180 deg front scanner at the robot's centre, 180 beams at 1 deg (CARMEN's FLASER
convention: the first at -90 deg), 25 m range, readings with 1 cm noise written in
centimetres, 1 % dropouts, no return written as 81.90 m (the LMS's maximum, as in ACES). The
odometry in each line: the true increments with a 2 % scale error in translation, 0.5 deg per
metre of heading drift and per-step noise (the matcher runs without it unless asked).
Relations (Kümmerle et al.'s ``t1 t2 x y z roll pitch yaw``, the truth at t2 in the robot frame
at t1): each second scan to the scan 1 s later, each tenth to the scan 5 s later.
``sim_building.truth``: the true pose of each scan in the building's frame (``amrd slam
--out``'s format).
"""

from __future__ import annotations

import gzip
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent.parent
RES_M = 0.05
SCANS = 600
SCAN_PERIOD_S = 0.2
BEAMS = 180
MAX_RANGE_M = 25.0
NO_RETURN_M = 81.90
RANGE_NOISE_M = 0.01
DROPOUT = 0.01
START_STAMP_S = 1000.0
SEED = 3
# the corridor: between the outer wall's inside (x0, y0)-(x1, y1) and the rooms' block inside it
OUTER_M = (3.0, 3.0, 53.0, 33.0)
WIDTH_M = 2.5


def building(rng: np.random.Generator):
    """The occupancy grid (0 free, 100 wall) of the floor."""
    from amrd.maps.grid import OccupancyGrid

    def cells(v: float) -> int:
        return int(round(v / RES_M))

    data = np.full((cells(36.0), cells(56.0)), 100, np.int8)
    x0, y0, x1, y1 = OUTER_M
    data[cells(y0):cells(y1), cells(x0):cells(x1)] = 0
    ix0, iy0, ix1, iy1 = x0 + WIDTH_M, y0 + WIDTH_M, x1 - WIDTH_M, y1 - WIDTH_M
    data[cells(iy0):cells(iy1), cells(ix0):cells(ix1)] = 100

    def door(axis_x: bool, along: float, wall: float, outward: float) -> None:
        """A 1 m doorway in the wall at ``wall`` (a y if axis_x else an x), centred ``along``;
        ``outward`` the sign away from the corridor."""
        deep = rng.uniform(3.0, 4.0) if rng.uniform() < 0.5 else 0.2
        a, b = sorted((wall, wall + outward * deep))
        lo, hi = along - 0.5, along + 0.5
        if axis_x:
            data[cells(a):cells(b), cells(lo):cells(hi)] = 0
            if deep > 1.0:  # the room behind the doorway
                data[cells(a):cells(b), cells(lo - 1.5):cells(hi + 1.5)] = 0
                ra, rb = sorted((wall, wall + outward * 0.15))
                data[cells(ra):cells(rb), cells(lo - 1.5):cells(lo)] = 100
                data[cells(ra):cells(rb), cells(hi):cells(hi + 1.5)] = 100
        else:
            data[cells(lo):cells(hi), cells(a):cells(b)] = 0
            if deep > 1.0:
                data[cells(lo - 1.5):cells(hi + 1.5), cells(a):cells(b)] = 0
                ra, rb = sorted((wall, wall + outward * 0.15))
                data[cells(lo - 1.5):cells(lo), cells(ra):cells(rb)] = 100
                data[cells(hi):cells(hi + 1.5), cells(ra):cells(rb)] = 100

    for axis_x, lo, hi, walls in ((True, x0, x1, ((y0, -1.0), (iy0, 1.0), (y1, 1.0), (iy1, -1.0))),
                                  (False, y0, y1, ((x0, -1.0), (ix0, 1.0), (x1, 1.0), (ix1, -1.0)))):
        for wall, outward in walls:
            inner = wall in (iy0, iy1, ix0, ix1)
            start, end = (lo + WIDTH_M + 2.0, hi - WIDTH_M - 2.0) if inner else (lo + 2.0, hi - 2.0)
            along = start + rng.uniform(0.0, 2.0)
            while along < end:
                door(axis_x, along, wall, outward)
                # a cabinet, bench or cart against the wall between this doorway and the next
                s0 = along + rng.uniform(1.0, 1.6)
                s1 = s0 + rng.uniform(0.5, 1.2)
                a, b = sorted((wall, wall - outward * rng.uniform(0.3, 0.5)))
                if s1 < end + 2.0:
                    if axis_x:
                        data[cells(a):cells(b), cells(s0):cells(s1)] = 100
                    else:
                        data[cells(s0):cells(s1), cells(a):cells(b)] = 100
                along += rng.uniform(3.5, 5.0)
    return OccupancyGrid(data, RES_M, (0.0, 0.0, 0.0))


def main() -> None:
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    from amrd.config.sim import SimConfig
    from amrd.geometry import between, compose
    from amrd.sim.raycast import RayCaster
    from amrd.slam.logs import carmen_beam_angles
    from amrd.slam.offline import write_trajectory
    from bench.slam_hospital import drive

    rng = np.random.default_rng(SEED)
    grid = building(rng)
    x0, y0, x1, y1 = OUTER_M
    h = WIDTH_M / 2
    path = np.array([(x0 + h + 1.0, y0 + h), (x1 - h, y0 + h), (x1 - h, y1 - h), (x0 + h, y1 - h), (x0 + h, y0 + h)])
    truth = drive(path, dt=SCAN_PERIOD_S)[:SCANS]
    assert len(truth) == SCANS, f"the drive is {len(truth)} scans long, fewer than {SCANS}"
    caster = RayCaster(grid, occupied_threshold=SimConfig().physics.obstacle_threshold)
    bear = carmen_beam_angles(BEAMS)
    noise = np.random.default_rng(SEED + 1)
    stamps = START_STAMP_S + SCAN_PERIOD_S * np.arange(SCANS)
    odom = (0.0, 0.0, 0.0)
    lines = ["# amrd simulated office building (tests/data/sim_building/make_log.py), SICK-like 180 deg laser\n"]
    for k, pose in enumerate(truth):
        if k:
            dx, dy, dth = between(truth[k - 1], pose)
            step = math.hypot(dx, dy)
            odom = compose(odom, (1.02 * dx, 1.02 * dy,
                                  dth + math.radians(0.5) * step + noise.normal(0.0, 0.002 + 0.01 * abs(dth))))
        r = caster.scan(pose, bear, MAX_RANGE_M)
        r = np.round(r + noise.normal(0.0, RANGE_NOISE_M, r.shape), 2)
        r[~np.isfinite(r) | (noise.uniform(size=r.shape) < DROPOUT)] = NO_RETURN_M
        ranges = " ".join(f"{v:.2f}" for v in r)
        o = "%.6f %.6f %.6f" % odom
        lines.append(f"FLASER {BEAMS} {ranges} {o} {o} {stamps[k]:.6f} sim {stamps[k]:.6f}\n")
    with gzip.GzipFile(HERE / "sim_building.clf.gz", "wb", mtime=0) as fh:
        fh.write("".join(lines).encode())
    rel = []
    for k in range(SCANS):
        for lag, every in ((5, 2), (25, 10)):
            if k % every == 0 and k + lag < SCANS:
                x, y, th = between(truth[k], truth[k + lag])
                rel.append(f"{stamps[k]:.6f} {stamps[k + lag]:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {th:.6f}\n")
    (HERE / "sim_building.relations").write_text("".join(rel))
    write_trajectory(HERE / "sim_building.truth", stamps, np.asarray(truth))
    length = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(truth, truth[1:]))
    print(f"{SCANS} scans, {length:.1f} m driven, {len(rel)} relations")


if __name__ == "__main__":
    main()
