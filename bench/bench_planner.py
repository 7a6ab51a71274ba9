"""Planner benchmark on the shipped 2048 x 2048 hospital floor: amrd's jump point search against
libtcod's A* (``tcod.path.AStar``, C, exact) and pyastar2d (C++, diagonals charged like straight
steps), side by side in the same run, on one corner-to-corner query and 20 random queries
(fixed seed). ``python -m bench planner`` or ``python bench/bench_planner.py``.

Printed per query: each planner's time (median of ``--repeat`` runs) and path length in cells
(octile: straight 1, diagonal sqrt 2), and the ratios to amrd (time: theirs / ours, so > 1 means
amrd is faster; length: theirs / ours). Both baselines let a diagonal step pass between two
blocked orthogonal neighbours (corner cutting), which amrd refuses for a round robot, so their
graph has more edges and their paths may be slightly shorter; the counts of such steps are shown.
The plain-A* kernel of amrd (same cost, binary heap) is shown too, to make the point of JPS.
"amrd ms" is the exact search on the bare inflation (the grid all three planners get); "+post" is
what ``plan()`` adds: the search on the preferred-clearance layer, smoothing, resampling, frames.
Timings are noisy on a shared machine: read the ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # pragma: no cover - run as a script
    sys.path.insert(0, str(REPO))

from amrd.config import AmrdConfig  # noqa: E402
from amrd.maps import load_map  # noqa: E402
from amrd.planning import FREE, GridPlanner  # noqa: E402

SQ2 = math.sqrt(2.0)


def octile_length(cells: np.ndarray) -> float:
    d = np.abs(np.diff(np.asarray(cells, dtype=np.int64), axis=0))
    diag = (d[:, 0] == 1) & (d[:, 1] == 1)
    return float(diag.sum() * SQ2 + (~diag).sum())


def corner_cuts(free: np.ndarray, cells: np.ndarray) -> int:
    c = np.asarray(cells, dtype=np.int64)
    a, b = c[:-1], c[1:]
    diag = (np.abs(b - a) == 1).all(axis=1)
    a, b = a[diag], b[diag]
    return int((~free[b[:, 0], a[:, 1]] | ~free[a[:, 0], b[:, 1]]).sum())


def timed(fn, repeat: int):
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def reachable_component(free: np.ndarray, seed_cell: tuple[int, int], cfg: AmrdConfig, grid) -> np.ndarray:
    """Every free cell reachable from ``seed_cell``: a plain A* (which marks every node it closes)
    towards a goal outside the component exhausts it."""
    flood = GridPlanner(grid, cfg.planner.replaced(algorithm="astar", clearance_margin_m=0.0), cfg.robot)
    rr, cc = np.nonzero(free)
    for k in np.argsort(rr + cc):  # some corner room is closed off for the inflated robot
        target = (int(rr[k]), int(cc[k]))
        res = flood._search(flood.base, seed_cell, target, True)
        if res[0] is None:
            return res[3]
    return free  # everything is connected


def pick_queries(component: np.ndarray, n: int, seed: int):
    """The reachable free cells nearest the bottom-left and top-right corners, and ``n`` random
    reachable pairs."""
    rr, cc = np.nonzero(component)
    h, w = component.shape
    i, j = np.argmin(rr + cc), np.argmin((h - rr) + (w - cc))
    c2c = ((int(rr[i]), int(cc[i])), (int(rr[j]), int(cc[j])))
    rng = np.random.default_rng(seed)
    pairs = []
    while len(pairs) < n:
        i, j = rng.integers(len(rr), size=2)
        if i != j:
            pairs.append(((int(rr[i]), int(cc[i])), (int(rr[j]), int(cc[j]))))
    return c2c, pairs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_planner")
    p.add_argument("--map", default=str(REPO / "etc" / "maps" / "hospital_floor.yaml"))
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--no-plain-astar", action="store_true", help="skip amrd's plain A* column (slow)")
    args = p.parse_args(argv if argv is not None else [])

    try:
        import tcod.path
    except ImportError:  # pragma: no cover - bench-only dependency
        tcod = None
        print("bench_planner: tcod is not installed (pip install 'amrd[bench]'): libtcod column skipped")
    try:
        import pyastar2d
    except ImportError:  # pragma: no cover
        pyastar2d = None
        print("bench_planner: pyastar2d is not installed (pip install 'amrd[bench]'): pyastar2d column skipped")

    cfg = AmrdConfig()
    mf = load_map(args.map)
    t0 = time.perf_counter()
    jps = GridPlanner.from_config(mf.grid, cfg.planner, cfg.robot)
    build_s = time.perf_counter() - t0
    jps.warm_up()
    radius_m = jps.inflation_radius_m
    astar = None if args.no_plain_astar else GridPlanner(mf.grid, cfg.planner.replaced(algorithm="astar", clearance_margin_m=0.0), cfg.robot)
    free = jps.classes == FREE
    print(f"== planner: {Path(args.map).name} {mf.grid.width}x{mf.grid.height}, round inflation "
          f"{radius_m:.2f} m, {int(free.sum()):,} free cells; map preparation "
          f"(inflation, jump tables; the bare and the preferred-clearance layer) {build_s * 1e3:.0f} ms")
    h, w = free.shape
    rr, cc = np.nonzero(free)
    k = int(np.argmin((rr - h // 2) ** 2 + (cc - w // 2) ** 2))
    component = reachable_component(free, (int(rr[k]), int(cc[k])), cfg, mf.grid)
    print(f"  {int(component.sum()):,} free cells reachable from the centre (the queries' ends are among them)")
    c2c, pairs = pick_queries(component, args.queries, args.seed)
    queries = [("corner-to-corner", *c2c)] + [(f"random {k + 1:2d}", a, b) for k, (a, b) in enumerate(pairs)]

    tc = tcod.path.AStar(free.astype(np.int8), diagonal=SQ2) if tcod else None
    weights = np.where(free, 1.0, np.inf).astype(np.float32) if pyastar2d else None

    head = f"  {'query':<17}{'cells':>8}{'amrd ms':>9}{'+post ms':>9}"
    if astar is not None:
        head += f"{'A* ms':>9}"
    if tc is not None:
        head += f"{'tcod ms':>9}{'t/amrd':>8}{'len':>7}{'cuts':>6}"
    if weights is not None:
        head += f"{'pya ms':>9}{'p/amrd':>8}{'len':>7}{'cuts':>6}"
    print(head)
    rows = []
    for name, a, b in queries:
        t_ours, (cells, cost, _exp) = timed(lambda: jps.search_cells(a, b), args.repeat)
        wa, wb = mf.grid.cell_to_world(*a), mf.grid.cell_to_world(*b)
        t_full, _res = timed(lambda: jps.plan((float(wa[0]), float(wa[1])), (float(wb[0]), float(wb[1]))), args.repeat)
        row = {"name": name, "ours": t_ours, "full": t_full, "cost": cost}
        line = f"  {name:<17}{cost:8.1f}{t_ours * 1e3:9.2f}{(t_full - t_ours) * 1e3:9.2f}"
        if astar is not None:
            t_a, (_c, cost_a, _e) = timed(lambda: astar.search_cells(a, b), 1)
            assert abs(cost_a - cost) < 1e-6, f"{name}: plain A* cost {cost_a} != JPS {cost}"
            row["astar"] = t_a
            line += f"{t_a * 1e3:9.1f}"
        if tc is not None:
            t_t, path_t = timed(lambda: tc.get_path(a[0], a[1], b[0], b[1]), args.repeat)
            cells_t = np.array([a] + list(path_t))
            assert tuple(cells_t[-1]) == b, f"{name}: libtcod did not reach the goal"
            lt = octile_length(cells_t)
            row.update(tcod=t_t, tcod_len=lt / cost)
            line += f"{t_t * 1e3:9.1f}{t_t / t_ours:8.1f}{lt / cost:7.3f}{corner_cuts(free, cells_t):6d}"
        if weights is not None:
            t_p, path_p = timed(lambda: pyastar2d.astar_path(weights, a, b, allow_diagonal=True), args.repeat)
            assert path_p is not None and tuple(path_p[-1]) == b, f"{name}: pyastar2d did not reach the goal"
            lp = octile_length(path_p)
            row.update(pya=t_p, pya_len=lp / cost)
            line += f"{t_p * 1e3:9.1f}{t_p / t_ours:8.1f}{lp / cost:7.3f}{corner_cuts(free, path_p):6d}"
        print(line, flush=True)
        rows.append(row)

    rnd = rows[1:]
    med = statistics.median
    print(f"  corner-to-corner: amrd {rows[0]['ours'] * 1e3:.1f} ms search, {rows[0]['full'] * 1e3:.1f} ms for the whole "
          f"plan() (preferred-clearance search, smoothing, resampling) (target <= 100 ms)")
    print(f"  random queries: median amrd {med(r['ours'] for r in rnd) * 1e3:.2f} ms search, "
          f"{med(r['full'] for r in rnd) * 1e3:.2f} ms full (target <= 10 ms); max {max(r['ours'] for r in rnd) * 1e3:.1f} ms")
    if astar is not None:
        print(f"  amrd plain A* (same exact costs): median random {med(r['astar'] for r in rnd) * 1e3:.1f} ms = "
              f"{med(r['astar'] / r['ours'] for r in rnd):.0f} x JPS")
    if tc is not None:
        print(f"  libtcod: median time ratio (tcod / amrd) random {med(r['tcod'] / r['ours'] for r in rnd):.1f}, "
              f"corner-to-corner {rows[0]['tcod'] / rows[0]['ours']:.1f}; median length ratio {med(r['tcod_len'] for r in rows):.3f}")
    if weights is not None:
        print(f"  pyastar2d: median time ratio (pyastar2d / amrd) random {med(r['pya'] / r['ours'] for r in rnd):.1f}, "
              f"corner-to-corner {rows[0]['pya'] / rows[0]['ours']:.1f}; median length ratio {med(r['pya_len'] for r in rows):.3f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
