"""Maps without a size limit: the matcher works in a window of size_cells that follows the
robot; what the window leaves is kept, and the saved map is the whole building."""

import math

import numpy as np

from amrd.config.slam import SlamConfig
from amrd.maps import load_map, save_map
from amrd.maps.grid import OccupancyGrid
from amrd.sim.raycast import RayCaster
from amrd.slam import LOST, ScanMatcher

from conftest import SIM_OBSTACLE_THRESHOLD

RES = 0.05


def corridor_world(length_m=120.0, width_m=3.0):
    """A long corridor with a door niche every 4 m on alternating sides (features along it)."""
    w, h = int(length_m / RES), int((width_m + 2.0) / RES)
    data = np.zeros((h, w), dtype=np.int8)
    lo, hi = int(1.0 / RES), int((1.0 + width_m) / RES)
    data[lo - 2:lo, :] = 100
    data[hi:hi + 2, :] = 100
    data[:, :2] = data[:, -2:] = 100
    for k, x in enumerate(np.arange(2.0, length_m - 2.0, 4.0)):
        c = int(x / RES)
        if k % 2:
            data[lo - 2:lo, c:c + 20] = 0
            data[lo - 12:lo - 10, c - 2:c + 22] = 100
            data[lo - 12:lo, c - 2:c] = 100
            data[lo - 12:lo, c + 20:c + 22] = 100
        else:
            data[hi:hi + 2, c:c + 20] = 0
            data[hi + 10:hi + 12, c - 2:c + 22] = 100
            data[hi:hi + 12, c - 2:c] = 100
            data[hi:hi + 12, c + 20:c + 22] = 100
    return OccupancyGrid(data, RES, (0.0, 0.0, 0.0))


def test_a_drive_longer_than_the_window_maps_the_whole_corridor(tmp_path):
    world = corridor_world()
    caster = RayCaster(world, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    rng = np.random.default_rng(2)
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    # a 25.6 m window for a 120 m corridor
    m = ScanMatcher(SlamConfig().replaced(size_cells=512, map_recentre_margin_m=6.0), initial_pose=(3.0, 2.5, 0.0))
    x = 3.0
    lost = 0
    for k in range(int(110.0 / 0.05)):
        truth = (x, 2.5, 0.0)
        r = caster.scan(truth, bear, 25.0) + rng.normal(0.0, 0.005, bear.size)
        ok = np.isfinite(r)
        res = m.process(0.1 * k, r[ok], bear[ok], odom=truth)
        lost += res.status == LOST
        x += 0.05
    assert lost == 0 and m.recentres >= 4
    assert abs(res.pose[0] - (x - 0.05)) < 0.3 and abs(res.pose[1] - 2.5) < 0.1
    grid = m.map.to_occupancy_grid()
    assert grid.width * RES > 105.0  # the whole drive, four times the window
    # memory: the window plus the pieces it left, each cropped to what it knows
    pieces = sum(pc.nbytes for pc in m.map.pieces)
    assert pieces < 6 * grid.width * grid.height  # not a dense float grid of the bounding box
    path = save_map(grid, str(tmp_path / "corridor"))
    back = load_map(path).grid  # read back as map_server would
    assert back.width == grid.width and back.height == grid.height
    # every built occupied cell lies on (within a cell of) a true wall
    occ = np.argwhere(back.data == 100)
    ox, oy = back.origin[0], back.origin[1]
    wx = ox + (occ[:, 1] + 0.5) * RES
    wy = oy + (occ[:, 0] + 0.5) * RES
    tc = np.clip(((wx - world.origin[0]) / RES).astype(int), 0, world.width - 1)
    tr = np.clip(((wy - world.origin[1]) / RES).astype(int), 0, world.height - 1)
    near = np.zeros(len(occ), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= world.data[np.clip(tr + dr, 0, world.height - 1), np.clip(tc + dc, 0, world.width - 1)] == 100
    print(f"corridor: {m.recentres} window moves, map {grid.width} x {grid.height} cells, "
          f"{len(occ)} occupied cells, {near.mean() * 100:.1f} % on a true wall; pieces {pieces / 1e6:.1f} MB")
    assert near.mean() > 0.95


def test_recentre_keeps_the_local_map_exactly():
    m = ScanMatcher(SlamConfig().replaced(size_cells=256, map_recentre_margin_m=2.0))
    bear = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    r = 3.0 + 0.5 * np.cos(3 * bear)
    m.process(0.0, r, bear)
    mp = m.map
    before = {k: np.array(v) for k, v in (("lo", mp.finest.logodds), ("v1", mp.levels[1].value), ("m2", mp.levels[2].marks))}
    known = int(mp.finest.known_mask().sum())
    occupied = int(((mp.finest.logodds > 0) & mp.finest.known_mask()).sum())
    o0 = mp.origin
    mp.recentre((mp.center[0] + 5.0, mp.center[1] - 0.5))  # part of the scan leaves the 12.8 m window
    top = mp.levels[-1].resolution
    assert mp.origin == (o0[0] + 25 * top, o0[1] - 2 * top)  # whole coarsest cells (0.2 m)
    # the same world cell holds the same numbers on every level
    for key, lvl in (("lo", 0), ("v1", 1), ("m2", 2)):
        g = mp.levels[lvl]
        arr = {"lo": g.logodds, "v1": g.value, "m2": g.marks}[key]
        dc, dr = 25 * 4 >> lvl, -2 * 4 >> lvl
        old = before[key]
        n = old.shape[0]
        np.testing.assert_array_equal(arr[max(-dr, 0):n - max(dr, 0), 0:n - dc], old[max(dr, 0):n + min(dr, 0), dc:n])
    # nothing was lost: the window and the piece it left hold every known cell of the scan
    assert len(mp.pieces) == 1
    whole = mp.to_occupancy_grid().data
    assert int((whole >= 0).sum()) == known and int((whole == 100).sum()) == occupied
