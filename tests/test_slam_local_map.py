"""The local front end (slam.local_map_length_m): scans are matched against the active local
maps, the space of the latest travel only, while the whole map keeps everything for saving."""

import math

import numpy as np
import pytest

from amrd.config.slam import SlamConfig
from amrd.sim.raycast import RayCaster
from amrd.slam import LOST, ScanMatcher
from amrd.slam.grid import ActiveSubmaps, MultiResolutionMap

from conftest import SIM_OBSTACLE_THRESHOLD
from test_slam_big_map import RES, corridor_world


def _square_scan(n=180, half=2.0):
    """Endpoints (base_link) of a square room of side 2 half seen from its centre."""
    a = np.linspace(-math.pi, math.pi, n, endpoint=False)
    r = half / np.maximum(np.abs(np.cos(a)), np.abs(np.sin(a)))
    return np.ascontiguousarray(np.column_stack([r * np.cos(a), r * np.sin(a)]))


def test_the_matched_local_map_holds_between_half_and_all_of_its_length():
    sub = ActiveSubmaps(256, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, length_m=2.0)
    pts = _square_scan()
    assert sub.matched is None
    held = []  # the travel in the matched map after each insertion
    buffers = set()
    for k in range(60):
        pose = np.array([0.1 * k, 0.0, 0.0])
        begun = sub.begun
        sub.insert(pose, (0.0, 0.0), pts, pts.shape[0], 0.0 if k == 0 else 0.1, 2.0)
        assert len(sub.maps) <= 2
        held.append(sub.travel_m[0])
        buffers.update(id(m) for m in sub.maps)
        if sub.begun > begun and k:  # a new local map, on a dropped one's arrays once emptied: empty
            new = sub.maps[-1]
            assert new.updates == 0 and not any(g.marks.any() or g.logodds.any() or g.hit_mean.any() for g in new.levels)
    assert len(buffers) == 3  # two active and one being emptied, reused ever after
    # 6 m of travel: a local map every 1 m (half the length); from then on the matched one holds
    # 1-2 m (and the step of the insertion that reached it: the switch follows that insertion)
    assert sub.begun == 6
    assert all(1.0 - 1e-9 <= h <= 2.0 + 0.1 + 1e-9 for h in held[10:]), held
    # the start (x = 0) has left the matched map: its cells there are unknown
    m = sub.matched
    assert m is not None
    g = m.finest
    c = int((-2.0 - g.origin[0]) / g.resolution)  # the wall at x = -2 m, seen only from the first scans
    r = int((0.0 - g.origin[1]) / g.resolution)
    assert 0 <= c < g.size and not g.marks[r, c - 1:c + 2].any()
    assert not m.pieces  # a local map forgets what its window leaves


def test_a_restarted_map_is_empty_and_centred_where_asked():
    m = MultiResolutionMap(256, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0)
    pts = _square_scan()
    for x in (0.0, 1.5, 3.0):  # the last scan half outside the window: rays clipped at its edge
        m.update(np.array([x, 0.3, 0.2]), (0.0, 0.0), pts, pts.shape[0])
    assert all(g.marks.any() for g in m.levels)
    m.restart((20.0, -4.0))
    for g in m.levels:
        for arr in (g.logodds, g.value, g.marks, g.hit_mean):
            assert not arr.any()
        assert g.origin == m.origin
    assert m.center == pytest.approx((20.0, -4.0)) and m.updates == 0
    m.update(np.array([20.0, -4.0, 0.0]), (0.0, 0.0), pts, pts.shape[0])  # maps again as a new one
    fresh = MultiResolutionMap(256, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, center=(20.0, -4.0))
    fresh.update(np.array([20.0, -4.0, 0.0]), (0.0, 0.0), pts, pts.shape[0])
    for a, b in zip(m.levels, fresh.levels):
        assert np.array_equal(a.logodds, b.logodds) and np.array_equal(a.hit_mean, b.hit_mean)


def test_a_local_map_length_must_be_positive():
    with pytest.raises(ValueError, match="local map's length"):
        ActiveSubmaps(64, 0.05, 1, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, length_m=0.0)
    with pytest.raises(ValueError, match="local_map_length_m"):
        SlamConfig().replaced(local_map_length_m=-1.0)


def test_a_corridor_drive_matches_against_recent_space_and_saves_all_of_it():
    # 60 m of a corridor with niches, no odometry: the front end matches the latest 4-8 m only
    world = corridor_world(length_m=60.0)
    caster = RayCaster(world, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    rng = np.random.default_rng(4)
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    m = ScanMatcher(SlamConfig().replaced(size_cells=512, map_recentre_margin_m=6.0, local_map_length_m=8.0),
                    initial_pose=(3.0, 2.5, 0.0))
    x, lost, worst = 3.0, 0, 0.0
    for k in range(int(52.0 / 0.05)):
        truth = (x, 2.5, 0.0)
        r = caster.scan(truth, bear, 25.0) + rng.normal(0.0, 0.005, bear.size)
        ok = np.isfinite(r)
        res = m.process(0.1 * k, r[ok], bear[ok])
        lost += res.status == LOST
        worst = max(worst, abs(res.pose[1] - 2.5))
        x += 0.05
    lm = m.local_maps
    assert lm is not None
    print(f"local corridor: {lm.begun} local maps, matched holds {lm.travel_m[0]:.2f} m, lost {lost}, "
          f"end x error {res.pose[0] - (x - 0.05):+.3f} m, worst lateral {worst:.3f} m")
    assert lost == 0 and worst < 0.1
    assert abs(res.pose[0] - (x - 0.05)) < 1.0  # along a corridor without odometry: the niches hold it
    assert lm.begun >= 12 and 4.0 - 1e-9 <= lm.travel_m[0] <= 8.0 + 0.2
    # the matched map knows nothing of the corridor's start, the whole map does
    assert m.matched_map is not m.map and m.matched_map.levels[0].origin[0] > 3.0 + 10.0
    grid = m.map.to_occupancy_grid()
    assert grid.origin[0] < 1.0 and grid.width * RES > 50.0


def test_the_local_maps_are_allocated_before_the_first_scan_and_reused():
    # the scan path never allocates a local map (nor maps its pages: made resident up front)
    sub = ActiveSubmaps(256, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, length_m=2.0)
    made = {id(m) for m in sub._buffers}
    assert len(made) == ActiveSubmaps.BUFFERS
    pts = _square_scan()
    for k in range(80):
        sub.insert(np.array([0.1 * k, 0.0, 0.0]), (0.0, 0.0), pts, pts.shape[0], 0.0 if k == 0 else 0.1, 2.0)
        assert {id(m) for m in sub.maps} <= made
    sub.reset()
    assert sub.maps == [] and sub.matched is None
    sub.insert(np.array([50.0, 0.0, 0.0]), (0.0, 0.0), pts, pts.shape[0], 0.0, 2.0)
    assert id(sub.matched) in made and sub.matched.updates == 1 and sub.matched.center == pytest.approx((50.0, 0.0))


def test_a_local_window_holds_every_endpoint_of_its_travel_at_the_lasers_range():
    from amrd.slam.grid import local_window_cells

    length, rng_max = 8.0, 25.0
    cells = local_window_cells(length, rng_max, 10.0, 0.05, 3, 2048)
    assert cells % 4 == 0 and cells < 2048  # 8 m + 25 m each way: 1360 cells, not the whole map's 2048
    assert local_window_cells(100.0, 25.0, 10.0, 0.05, 3, 2048) == 2048  # at most the whole map's window
    sub = ActiveSubmaps(cells, 0.05, 3, p_free=0.4, p_occupied=0.9, logodds_limit=10.0, length_m=length)
    # beams of the full range ahead, behind and to both sides from every pose of the first local
    # map's travel, up to its longest: every endpoint is inserted (each a quarter cell off the grid lines: the cell an endpoint falls in is not a rounding)
    far, q = rng_max - 0.0125, 0.0125
    pts = np.array([[far, q], [q, far], [-far, q], [q, -far]])
    step = 0.1
    x = 0.0
    sub.insert(np.array([x, 0.0, 0.0]), (0.0, 0.0), pts, 4, 0.0, 10.0)
    first = sub.matched
    held = 0.0  # the travel inserted into the first local map
    while True:
        x += step
        sub.insert(np.array([x, 0.0, 0.0]), (0.0, 0.0), pts, 4, step, 10.0)
        held += step
        # inserted by this scan: its endpoint cells carry the scan's occupied mark (a dropped
        # map is emptied from the next insertion on, so the last one is checked too)
        g = first.finest
        for ex, ey in pts + (x, 0.0):
            c, r = int((ex - g.origin[0]) / g.resolution), int((ey - g.origin[1]) / g.resolution)
            assert 0 <= c < g.size and 0 <= r < g.size and g.marks[r, c] == first._scan_mark, (x, ex, ey)
        if sub.matched is not first:
            break
    assert held >= length - 1e-9  # the matched map was checked up to its full length of travel
    assert not first.pieces and first.center == pytest.approx((0.0, 0.0))  # never moved
