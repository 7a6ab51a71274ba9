"""Compile every numba kernel into numba's on-disk cache ahead of time (``amrd warmup``).

Every kernel is ``@njit(cache=True)``: the first process that calls it compiles it (seconds per
kernel, minutes in all on a Jetson) and writes the machine code to the cache
(``NUMBA_CACHE_DIR``, or ``__pycache__`` beside the source); later processes load it in
milliseconds. ``warm_up(groups, progress)`` runs each group's own warm-up function (the one its
service calls in ``start()``) and reports, per group, how many kernel signatures were compiled
and how many came from the cache. ``announce_first_run`` warms up the groups a command needs and says "compiling ... (first run
only)" as soon as numba starts compiling one (a cache load, however slow, says nothing).

A group is a name, the modules that define its kernels and the warm-up to call; the daemon's
services, ``amrd plan`` and ``amrd slam`` warm up the same groups.
"""

from __future__ import annotations

import functools
import importlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from numba.core import event as numba_event


@dataclass(frozen=True)
class KernelGroup:
    name: str
    modules: tuple[str, ...]  # the modules whose @njit functions the warm-up compiles
    warm_up: str              # "module:function" called with no argument

    def run(self) -> None:
        mod, fn = self.warm_up.split(":")
        getattr(importlib.import_module(mod), fn)()


def _warm_up_scan_matcher() -> None:
    from .config.slam import SlamConfig
    from .slam.matcher import ScanMatcher

    ScanMatcher(SlamConfig()).warm_up()


def _warm_up_sim_world() -> None:
    import math

    import numpy as np

    from .config import AmrdConfig
    from .config.sim import SimConfig
    from .maps.grid import OccupancyGrid
    from .sim.lidar_emulator import warm_up as lidar_emulator_warm_up
    from .sim.physics import PhysicsParams, RobotPhysics
    from .sim.raycast import RayCaster

    data = np.zeros((20, 20), dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 100
    grid = OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))
    sim = SimConfig()
    physics = RobotPhysics(grid, PhysicsParams.from_config(AmrdConfig(sim=sim)), (1.0, 1.0, 0.0),
                           obstacle_threshold=sim.physics.obstacle_threshold)
    physics.warm_up()
    RayCaster(grid, occupied_threshold=sim.physics.obstacle_threshold).scan((1.0, 1.0, 0.0), np.linspace(-math.pi, math.pi, 8, endpoint=False), 1.0)
    lidar_emulator_warm_up()
    # scenario obstacles (a disc and a box): their kernels run only when a scenario has shapes
    from .sim.obstacles import BOX, DISC, cast_shapes, footprint_shape_distances

    shapes = np.array([[DISC, 2.0, 1.0, 0.0, 0.2, 0.2], [BOX, 1.0, 2.0, 0.3, 0.2, 0.1]])
    cast_shapes(np.ones(4), np.ones(4), np.linspace(-math.pi, math.pi, 4, endpoint=False), shapes, np.full(4, 5.0))
    footprint_shape_distances((1.0, 1.0, 0.0), 0.2, 0.2, 0.15, shapes)


GROUPS: tuple[KernelGroup, ...] = (
    KernelGroup("distance transform", ("amrd.maps.distance",), "amrd.maps.distance:warm_up"),
    KernelGroup("RPLIDAR decoder", ("amrd.protocol.rplidar.kernels",), "amrd.protocol.rplidar:warm_up"),
    KernelGroup("scan matcher", ("amrd.slam.kernels", "amrd.slam.grid", "amrd.maps.lines"), "amrd.warmup:_warm_up_scan_matcher"),
    KernelGroup("loop closure", ("amrd.slam.loopsearch",), "amrd.slam.loopsearch:warm_up"),
    KernelGroup("AMCL", ("amrd.amcl.kernels", "amrd.amcl.filter", "amrd.maps.distance", "amrd.sim.raycast"), "amrd.amcl.filter:warm_up"),
    KernelGroup("planner", ("amrd.planning.search", "amrd.planning.inflation", "amrd.maps.distance"),
                "amrd.planning.planner:warm_up_kernels"),
    KernelGroup("obstacle layer", ("amrd.costmap.layer", "amrd.maps.lines"), "amrd.costmap.layer:warm_up"),
    KernelGroup("simulated world", ("amrd.sim.physics", "amrd.sim.raycast", "amrd.sim.obstacles", "amrd.sim.lidar_emulator",
                                    "amrd.protocol.rplidar.kernels"),
                "amrd.warmup:_warm_up_sim_world"),
)
GROUPS_BY_NAME = {g.name: g for g in GROUPS}


def groups(*names: str) -> tuple[KernelGroup, ...]:
    unknown = [n for n in names if n not in GROUPS_BY_NAME]
    if unknown:
        raise ValueError(f"unknown kernel group(s) {unknown}; known: {', '.join(GROUPS_BY_NAME)}")
    return tuple(GROUPS_BY_NAME[n] for n in names)


def _dispatchers(modules: Sequence[str]) -> list:
    """The cached numba dispatchers defined in ``modules`` (imported here)."""
    from numba.core.dispatcher import Dispatcher

    out, seen = [], set()
    for name in modules:
        mod = importlib.import_module(name)
        for obj in vars(mod).values():
            if isinstance(obj, Dispatcher) and getattr(obj, "_cache", None) is not None and id(obj) not in seen:
                if getattr(obj, "__module__", name) == name:
                    seen.add(id(obj))
                    out.append(obj)
    return out


class CompileNotice(numba_event.Listener):
    """A numba event listener that calls ``on_first`` when the first kernel starts compiling."""

    def __init__(self, on_first: Callable[[], None]) -> None:
        self.on_first = on_first
        self.fired = False

    def on_start(self, event: object) -> None:
        if not self.fired:
            self.fired = True
            self.on_first()

    def on_end(self, event: object) -> None:
        pass


@dataclass(frozen=True)
class WarmUpResult:
    name: str
    seconds: float
    compiled: int     # kernel signatures compiled now (and written to the cache)
    from_cache: int   # kernel signatures loaded from the cache


def _counts(dispatchers: Sequence) -> tuple[int, int]:
    compiled = sum(sum(d.stats.cache_misses.values()) for d in dispatchers)
    loaded = sum(sum(d.stats.cache_hits.values()) for d in dispatchers)
    return compiled, loaded


def warm_up(selected: Sequence[KernelGroup] = GROUPS,
            progress: Callable[[int, int, KernelGroup, WarmUpResult | None], None] | None = None) -> list[WarmUpResult]:
    """Run each group's warm-up in order; ``progress(i, n, group, None)`` before and
    ``progress(i, n, group, result)`` after each. Kernels already compiled in this process count
    neither as compiled nor as loaded."""
    results = []
    n = len(selected)
    for i, g in enumerate(selected, 1):
        if progress is not None:
            progress(i, n, g, None)
        disp = _dispatchers(g.modules)
        c0, h0 = _counts(disp)
        t0 = time.perf_counter()
        g.run()
        dt = time.perf_counter() - t0
        disp = _dispatchers(g.modules)
        c1, h1 = _counts(disp)
        r = WarmUpResult(g.name, dt, c1 - c0, h1 - h0)
        results.append(r)
        if progress is not None:
            progress(i, n, g, r)
    return results


def describe(r: WarmUpResult) -> str:
    return f"{r.name}: {r.seconds:.1f} s ({r.compiled} compiled, {r.from_cache} from the cache)"


def announce_first_run(prog: str, selected: Sequence[KernelGroup], write: Callable[[str], None]) -> list[WarmUpResult]:
    """For commands that compile as they start (``amrd sim``, ``plan``, ``slam``): run the
    groups' warm-ups now, and when numba starts compiling one (its "numba:compile" event fires on
    a cache miss only, never on a cache load however slow the machine) say so at once, then give
    the group's time when it is done. With a warm cache nothing is written."""
    results = []
    n = len(selected)
    for i, g in enumerate(selected, 1):
        line = f"{prog}: compiling the {g.name} kernels [{i}/{n}] (first run only; `amrd warmup` does it at install) ..."
        notice = CompileNotice(functools.partial(write, line))
        with numba_event.install_listener("numba:compile", notice):
            r = warm_up((g,))[0]
        results.append(r)
        if notice.fired:
            write(f"{prog}: compiled {describe(r)}")
    return results
