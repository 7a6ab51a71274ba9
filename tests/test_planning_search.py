"""Grid search: JPS and A* are exactly optimal (against an independent brute-force Dijkstra),
paths are valid moves (no corner cutting), the seed's ray neighbours give collision-free paths."""

import heapq
import math

import numpy as np
import pytest

from amrd.maps import OccupancyGrid
from amrd.planning import GridPlanner, search

from conftest import grid_planner

SQ2 = math.sqrt(2.0)


def dijkstra(free: np.ndarray, start, goal) -> float:
    """Brute force: every cell, 8 moves, diagonal only with both orthogonal neighbours free."""
    h, w = free.shape
    dist = {start: 0.0}
    pq = [(0.0, start)]
    done = set()
    while pq:
        d, (r, c) = heapq.heappop(pq)
        if (r, c) in done:
            continue
        done.add((r, c))
        if (r, c) == goal:
            return d
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                nr, nc = r + dr, c + dc
                if not (0 <= nr < h and 0 <= nc < w) or not free[nr, nc]:
                    continue
                if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                nd = d + (SQ2 if dr and dc else 1.0)
                if nd < dist.get((nr, nc), math.inf):
                    dist[(nr, nc)] = nd
                    heapq.heappush(pq, (nd, (nr, nc)))
    return math.inf


def planner_for(free: np.ndarray, **kw) -> GridPlanner:
    """A planner on ``free`` as it is: round inflation of radius 0 inflates no cell, so the
    search's free cells are exactly ``free`` (the reference search's)."""
    data = np.where(free, 0, 100).astype(np.int8)
    return grid_planner(OccupancyGrid(data, 1.0), **{"inflation": "round", "inflation_radius_m": 0.0, "clearance_margin_m": 0.0, **kw})


def path_cost_and_check(free: np.ndarray, cells: np.ndarray) -> float:
    cost = 0.0
    for (r0, c0), (r1, c1) in zip(cells[:-1], cells[1:]):
        dr, dc = r1 - r0, c1 - c0
        assert max(abs(dr), abs(dc)) == 1, f"not a unit move {(r0, c0)} -> {(r1, c1)}"
        assert free[r1, c1], f"path enters blocked cell {(r1, c1)}"
        if dr and dc:
            assert free[r0 + dr, c0] and free[r0, c0 + dc], f"corner cut at {(r0, c0)} -> {(r1, c1)}"
        cost += SQ2 if dr and dc else 1.0
    return cost


def random_grid(rng, h, w, density):
    free = rng.random((h, w)) >= density
    # a few walls with gaps make the forced-neighbour rules matter
    for _ in range(rng.integers(0, 4)):
        if rng.random() < 0.5:
            r = rng.integers(0, h)
            free[r, :] = False
            free[r, rng.integers(0, w, size=2)] = True
        else:
            c = rng.integers(0, w)
            free[:, c] = False
            free[rng.integers(0, h, size=2), c] = True
    return free


@pytest.mark.parametrize("algorithm,heuristic", [("jps", "octile"), ("jps", "euclidean"), ("astar", "octile"), ("astar", "euclidean")])
def test_optimal_against_brute_force_dijkstra(algorithm, heuristic):
    rng = np.random.default_rng(12345 if algorithm == "jps" else 999)
    n_grids = 150 if algorithm == "jps" else 40
    compared = unreachable = 0
    for k in range(n_grids):
        h, w = int(rng.integers(3, 36)), int(rng.integers(3, 36))
        free = random_grid(rng, h, w, float(rng.uniform(0.0, 0.45)))
        p = planner_for(free, algorithm=algorithm, heuristic=heuristic)
        cells_free = np.argwhere(free)
        if len(cells_free) < 2:
            continue
        for _ in range(4):
            a, b = (tuple(int(v) for v in cells_free[i]) for i in rng.integers(len(cells_free), size=2))
            want = dijkstra(free, a, b)
            cells, cost, _exp = p.search_cells(a, b)
            if math.isinf(want):
                assert cells is None, f"grid {k}: found a path where none exists {a}->{b}"
                unreachable += 1
                continue
            assert cells is not None, f"grid {k}: missed the path {a}->{b} (cost {want})"
            assert cost == pytest.approx(want, abs=1e-9), f"grid {k} {a}->{b}: cost {cost} != optimal {want}"
            assert tuple(cells[0]) == a and tuple(cells[-1]) == b
            assert path_cost_and_check(free, cells) == pytest.approx(want, abs=1e-9)
            compared += 1
    assert compared > n_grids  # the comparison really ran
    assert unreachable > 0     # and the no-path answer was exercised too


def test_scratch_arrays_reused_between_queries_do_not_leak_state():
    rng = np.random.default_rng(7)
    free = random_grid(rng, 30, 30, 0.25)
    p = planner_for(free)
    cells_free = np.argwhere(free)
    pairs = [tuple(map(tuple, cells_free[rng.integers(len(cells_free), size=2)])) for _ in range(30)]
    first = [p.search_cells(a, b)[1] for a, b in pairs]
    second = [p.search_cells(a, b)[1] for a, b in reversed(pairs)]
    assert first == list(reversed(second))
    for (a, b), c in zip(pairs, first):
        assert c == pytest.approx(dijkstra(free, a, b)) or (math.isinf(c) and math.isinf(dijkstra(free, a, b)))


def test_no_corner_cutting_between_diagonal_obstacles():
    free = np.ones((3, 3), dtype=bool)
    free[0, 1] = free[1, 0] = False  # (0,0) is only diagonally connected to (1,1)
    p = planner_for(free)
    cells, cost, _ = p.search_cells((1, 1), (0, 0))
    assert cells is None and math.isinf(cost)
    free[1, 0] = True
    cells, cost, _ = planner_for(free).search_cells((1, 1), (0, 0))
    assert cost == pytest.approx(2.0)  # around the corner, not through it


def test_jump_tables_match_their_definition():
    rng = np.random.default_rng(3)
    free = np.zeros((22, 27), dtype=np.uint8)
    free[1:-1, 1:-1] = random_grid(rng, 20, 25, 0.3)
    jt = search.jump_tables(free)
    h, w = free.shape
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            for k, (dr, dc) in enumerate([(0, 1), (0, -1), (1, 0), (-1, 0)]):
                rr, cc, n = r, c, 0
                want = None
                while True:
                    rr, cc = rr + dr, cc + dc
                    if not free[rr, cc]:
                        want = -n
                        break
                    n += 1
                    # forced neighbour: beside (rr, cc) free, beside the previous cell blocked
                    forced = False
                    for sr, sc in ([(1, 0), (-1, 0)] if dr == 0 else [(0, 1), (0, -1)]):
                        if free[rr + sr, cc + sc] and not free[rr + sr - dr, cc + sc - dc]:
                            forced = True
                    if forced:
                        want = n
                        break
                assert jt[k, r * w + c] == want, (r, c, dr, dc)


def test_structured_map_long_queries_match_plain_astar_and_dijkstra():
    """Long queries through walls with doors: JPS, plain A* (another kernel) and Dijkstra agree."""
    free = np.ones((120, 160), dtype=bool)
    free[30, 0:150] = False
    free[60, 10:160] = False
    free[90, 0:150] = False
    free[:, 80] = False
    free[[10, 45, 75, 105], 80] = True
    jp = planner_for(free, algorithm="jps")
    ap = planner_for(free, algorithm="astar", heuristic="euclidean")
    for a, b in [((0, 0), (119, 159)), ((5, 150), (110, 3)), ((59, 79), (61, 81))]:
        c1 = jp.search_cells(a, b)[1]
        c2 = ap.search_cells(a, b)[1]
        assert c1 == pytest.approx(c2)
        assert c1 == pytest.approx(dijkstra(free, a, b))


def test_ray_neighbours_give_collision_free_paths_no_shorter_than_optimal():
    rng = np.random.default_rng(21)
    found = 0
    for _ in range(25):
        free = random_grid(rng, 30, 30, 0.15)
        p = planner_for(free, neighbours="rays", ray_count=16, ray_length_cells=8, heuristic="euclidean")
        pad = np.zeros((32, 32), dtype=np.uint8)
        pad[1:-1, 1:-1] = free
        cells_free = np.argwhere(free)
        a, b = (tuple(int(v) for v in cells_free[i]) for i in rng.integers(len(cells_free), size=2))
        cells, cost, _ = p.search_cells(a, b)
        opt = dijkstra(free, a, b)
        if math.isinf(opt):
            assert cells is None
            continue
        assert cells is not None
        found += 1
        assert tuple(cells[0]) == a and tuple(cells[-1]) == b
        length = 0.0
        for (r0, c0), (r1, c1) in zip(cells[:-1], cells[1:]):
            assert search.segment_free(pad, r0 + 1, c0 + 1, r1 + 1, c1 + 1), f"ray segment {(r0, c0)}->{(r1, c1)} hits an obstacle"
            length += math.hypot(r1 - r0, c1 - c0)
        assert length == pytest.approx(cost)
        # any-angle segments may beat the 8-connected optimum, never the straight line
        assert cost >= math.hypot(a[0] - b[0], a[1] - b[1]) - 1e-9
    assert found > 10


def test_ray_tables_lattice_directions_and_marks():
    dirs, cells, lens, marks = search.ray_tables(16, 10)
    assert len(dirs) == 16
    angles = sorted(math.atan2(d[0], d[1]) % (2 * math.pi) for d in dirs)
    gaps = np.diff(angles + [angles[0] + 2 * math.pi])
    assert gaps.max() < math.radians(35)  # roughly evenly spread
    for k, (dr, dc) in enumerate(dirs):
        ends = [tuple(cells[k, i]) for i in range(lens[k]) if marks[k, i]]
        assert ends[0] == (dr, dc)
        assert all(e == (dr * (m + 1), dc * (m + 1)) for m, e in enumerate(ends))
        assert math.hypot(*ends[-1]) <= 10 + 1e-9


def test_ray_cells_are_exactly_the_cells_segment_free_checks():
    """The ray tables (built once, in Python) and ``segment_free`` (the compiled check with an early
    exit) walk the same supercover: blocking any one cell stops the ray's segment exactly when the
    cell is among the ray's cells."""
    dirs, cells, lens, marks = search.ray_tables(24, 9)
    half = 11
    for k in range(len(dirs)):
        on_ray = {tuple(int(v) for v in cells[k, i]) for i in range(lens[k])}
        assert marks[k, lens[k] - 1]  # the walk ends on the ray's farthest lattice point
        er, ec = (int(v) for v in cells[k, lens[k] - 1])
        for r in range(-half + 1, half):
            for c in range(-half + 1, half):
                if (r, c) == (0, 0):
                    continue
                free = np.ones((2 * half + 1, 2 * half + 1), dtype=np.uint8)
                free[r + half, c + half] = 0
                blocked = not search.segment_free(free, half, half, er + half, ec + half)
                assert blocked == ((r, c) in on_ray), (tuple(dirs[k]), (r, c))


def test_segment_free_supercover_and_corners():
    free = np.ones((7, 7), dtype=np.uint8)
    assert search.segment_free(free, 1, 1, 5, 5)
    free[3, 4] = 0  # beside the exact diagonal corner crossing between (3,3) and (4,4)
    assert not search.segment_free(free, 1, 1, 5, 5)
    assert search.segment_free(free, 1, 1, 1, 5)
    free[1, 3] = 0
    assert not search.segment_free(free, 1, 1, 1, 5)
    assert not search.segment_free(free, 1, 3, 1, 3)


def test_shortcut_never_longer_and_stays_free():
    rng = np.random.default_rng(5)
    for _ in range(20):
        free = random_grid(rng, 40, 40, 0.1)
        p = planner_for(free)
        cf = np.argwhere(free)
        a, b = (tuple(int(v) for v in cf[i]) for i in rng.integers(len(cf), size=2))
        cells, cost, _ = p.search_cells(a, b)
        if cells is None:
            continue
        short = search.shortcut(p.free, cells + 1) - 1
        assert tuple(short[0]) == a and tuple(short[-1]) == b
        length = sum(math.hypot(*(q - s)) for s, q in zip(short[:-1], short[1:]))
        assert length <= cost + 1e-9
        for s, q in zip(short[:-1], short[1:]):
            assert search.segment_free(p.free, s[0] + 1, s[1] + 1, q[0] + 1, q[1] + 1)


def test_hospital_floor_jps_equals_plain_astar():
    """The shipped 2048 x 2048 floor: exact costs on the real map (plain A* is the slow reference)."""
    import os

    from amrd.maps import load_map

    mf = load_map(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "etc", "maps", "hospital_floor.yaml"))
    jp = grid_planner(mf.grid, inflation_radius_m=0.3, clearance_margin_m=0.0)
    ap = grid_planner(mf.grid, inflation_radius_m=0.3, algorithm="astar", heuristic="octile", clearance_margin_m=0.0)
    rng = np.random.default_rng(11)
    cf = np.argwhere(jp.classes == 0)
    checked = 0
    while checked < 3:
        a = tuple(int(v) for v in cf[rng.integers(len(cf))])
        b = (min(a[0] + int(rng.integers(-150, 150)), 2047), min(a[1] + int(rng.integers(-150, 150)), 2047))
        b = (max(b[0], 0), max(b[1], 0))
        if jp.classes[b] != 0:
            continue
        c1 = jp.search_cells(a, b)[1]
        c2 = ap.search_cells(a, b)[1]
        assert c1 == pytest.approx(c2) or (math.isinf(c1) and math.isinf(c2)), (a, b)
        checked += 1


def test_start_equals_goal():
    free = np.ones((5, 5), dtype=bool)
    p = planner_for(free)
    cells, cost, _ = p.search_cells((2, 2), (2, 2))
    assert cost == 0.0 and cells.tolist() == [[2, 2]]
    res = p.plan((2.5, 2.5), (2.5, 2.5))
    assert res.length_m == 0.0 and res.points.shape == (2, 2)
