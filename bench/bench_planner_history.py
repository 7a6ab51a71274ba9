"""The planner's search kernels of an older commit beside this tree's, in one locked run.

Before: ``amrd/planning/search.py`` of ``BEFORE_SHARED_PUSH`` (``bench/history.py``: JPS and A*
each with the open-list push written out; after, both call ``_push_open``), imported from git
under its own module name; after: this tree's ``amrd.planning.search``. Both run on the same
padded grids of the shipped 2048 x 2048 hospital floor (the bare inflation of ``GridPlanner`` with
the shipped config, and its jump tables) and the queries of ``bench_planner`` (corner to corner
and random pairs, fixed seed). Every query's cost, expanded count and reconstructed cell path must
be identical between the two (the bench fails otherwise). ``python -m bench planner_history``.

Each query runs in both trees once untimed (the identity check), then eight times in the order
before after after before before after after before. Printed per search (JPS, plain A* with 8
neighbours): the sum over the queries of each query's median time per tree and its ratio after /
before, and the per-query ratios' median, quartiles and range (the noise the ratio is read
against).

One locked run (03:50 UTC, load 10-14 on the 2-core machine shared with five other sessions),
before 4b69854, after the tree that shares ``_push_open``; every result identical:

    search   sum of medians before / after (ms)   after/before   per query: median (quartiles)
    A*       5572.1 / 5207.7 (8 queries)           0.935          0.940 (0.917-0.955)
    JPS       122.8 /   94.2 (21 queries)          0.767          0.891 (0.354-1.059)

No slowdown of the plain A*, which pops 35,000-1,750,000 nodes a query here. JPS queries
take 0.04-30 ms, so at this load single runs are the scheduler's (ratios 0.12-10); its median
ratio is within that noise. A first version inlined one helper for improvement and push together
(``_relax``, the heap's arrays through the inlined call): A* x1.22 in a same-run A/B at load 4-5
(x1.37 in a locked run with rounds of all queries at load 10-13), so it was not kept.
"""

from __future__ import annotations

import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # pragma: no cover - run as a script
    sys.path.insert(0, str(REPO))

from amrd.config import AmrdConfig  # noqa: E402
from amrd.maps import load_map  # noqa: E402
from amrd.planning import FREE, GridPlanner  # noqa: E402
from amrd.planning import search as search_after  # noqa: E402
from amrd.planning.searches import Scratch  # noqa: E402
from bench.bench_planner import pick_queries, reachable_component  # noqa: E402
from bench.history import BEFORE_SHARED_PUSH, rev_label  # noqa: E402

ROUNDS = ("before", "after", "after", "before", "before", "after", "after", "before")
ASTAR_QUERIES = 8  # the plain A* closes most of the floor on a long query: fewer of them


def load_search(rev: str, folder: Path):
    """``amrd/planning/search.py`` of ``rev`` as its own module (it imports only numpy/numba)."""
    src = subprocess.run(["git", "show", f"{rev}:amrd/planning/search.py"], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout
    path = folder / f"search_{rev}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"search_{rev}", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # numba's cache finds a kernel's module by name
    spec.loader.exec_module(module)
    return module


class Kernel:
    """One tree's JPS and A* on one padded grid, with its own scratch arrays."""

    def __init__(self, module, free: np.ndarray, jt: np.ndarray) -> None:
        self.m = module
        self.free = free
        self.jt = jt
        self.w = free.shape[1]
        self.scratch = Scratch.for_cells(free.size)
        self.no_rays = (np.zeros((0, 2), dtype=np.int64), np.zeros((0, 1, 2), dtype=np.int64),
                        np.zeros(0, dtype=np.int64), np.zeros((0, 1), dtype=np.int64))

    def run(self, algorithm: str, a: tuple[int, int], b: tuple[int, int]):
        s = (a[0] + 1) * self.w + a[1] + 1
        g = (b[0] + 1) * self.w + b[1] + 1
        sc = self.scratch
        sc.query += 1
        if algorithm == "jps":
            cost, expanded = self.m.jps(self.free, self.jt, s, g, 0, sc.stamp, sc.g, sc.parent, sc.query, sc.explored,
                                        False)
        else:
            cost, expanded = self.m.astar(self.free, s, g, 0, sc.stamp, sc.g, sc.parent, sc.query, sc.explored, False,
                                          *self.no_rays)
        cells = self.m.reconstruct(sc.parent, g, self.w) if cost >= 0 else None
        return float(cost), int(expanded), cells


def main() -> int:
    cfg = AmrdConfig()
    mf = load_map(REPO / "etc" / "maps" / "hospital_floor.yaml")
    planner = GridPlanner.from_config(mf.grid, cfg.planner, cfg.robot)
    free = planner.classes == FREE
    h, w = free.shape
    rr, cc = np.nonzero(free)
    k = int(np.argmin((rr - h // 2) ** 2 + (cc - w // 2) ** 2))
    component = reachable_component(free, (int(rr[k]), int(cc[k])), cfg, mf.grid)
    c2c, pairs = pick_queries(component, 20, 2024)
    queries = {"jps": [c2c, *pairs], "astar": [c2c, *pairs][:ASTAR_QUERIES]}
    with tempfile.TemporaryDirectory(prefix="amrd-search-") as tmp:
        before = load_search(BEFORE_SHARED_PUSH, Path(tmp))
        kernels = {"before": Kernel(before, planner.base.free, planner.base.prepared),
                   "after": Kernel(search_after, planner.base.free, planner.base.prepared)}
        for kern in kernels.values():  # compile (or load) both trees' kernels before any timing
            kern.run("jps", *c2c)
            kern.run("astar", *pairs[0])
        print(f"== planner_history: before {rev_label(BEFORE_SHARED_PUSH)} / after this tree, hospital floor "
              f"{w}x{h}, per query {' '.join(ROUNDS)}; JPS {len(queries['jps'])} queries, A* {len(queries['astar'])}",
              flush=True)
        # per query: both trees once untimed (identical results?), then timed in the order of ROUNDS,
        # so drift over the run (other sessions' load) hits both trees within seconds of each other
        ratios: dict[str, list[float]] = {alg: [] for alg in queries}
        totals: dict[str, dict[str, float]] = {alg: {"before": 0.0, "after": 0.0} for alg in queries}
        for alg, qs in queries.items():
            for qi, (a, b) in enumerate(qs):
                out_b, out_a = kernels["before"].run(alg, a, b), kernels["after"].run(alg, a, b)
                if not (out_b[0] == out_a[0] and out_b[1] == out_a[1] and np.array_equal(out_b[2], out_a[2])):
                    print(f"planner_history: {alg} query {qi} differs between the trees: cost {out_b[0]} / {out_a[0]}, "
                          f"expanded {out_b[1]} / {out_a[1]}")
                    return 1
                t = {"before": [], "after": []}
                for tree in ROUNDS:
                    t0 = time.perf_counter()
                    kernels[tree].run(alg, a, b)
                    t[tree].append(time.perf_counter() - t0)
                tb, ta = statistics.median(t["before"]), statistics.median(t["after"])
                totals[alg]["before"] += tb
                totals[alg]["after"] += ta
                ratios[alg].append(ta / tb)
                print(f"  {alg:<5} query {qi:2d}: cost {out_a[0]:8.1f}, expanded {out_a[1]:7d}; before {tb * 1e3:8.2f} ms, "
                      f"after {ta * 1e3:8.2f} ms, x{ta / tb:.3f}", flush=True)
        print("  identical: every query's cost, expanded count and cell path, before = after")
        for alg in queries:
            tb, ta = totals[alg]["before"], totals[alg]["after"]
            q = np.quantile(ratios[alg], [0.25, 0.5, 0.75])
            print(f"  {alg:<5} sum of the queries' medians: before {tb * 1e3:8.1f} ms, after {ta * 1e3:8.1f} ms, "
                  f"after/before {ta / tb:.3f}; per query after/before median {q[1]:.3f} (quartiles {q[0]:.3f}-{q[2]:.3f}, "
                  f"range {min(ratios[alg]):.3f}-{max(ratios[alg]):.3f})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
