"""The global planner: inflated cost classes + grid search + post-processing (seed §5.1-5.3).

``GridPlanner(grid, config.planner, config.robot)`` builds the traversability of one map once (inflation, padding, the
search's scratch arrays); ``plan(start_xy, goal_xy)`` then answers in milliseconds. Points come
back in the ``map`` frame through the grid's frame alignment (``OccupancyGrid.cell_to_world``,
the seed's eq. 5.3 with the origin yaw; the seed planned in image pixels and converted each point,
we search the grid directly -- grid row r is image row H - 1 - r -- which is the same transform).

Post-processing: the optimal 8-connected cell path is shortened by line-of-sight shortcuts on the
inflated grid (``smooth``), then every segment is split into pieces of at most ``spacing_m``.
The vertices are kept, so every published point lies on a segment that was checked free: the
resampled path is collision-free wherever the polyline is.

Preferred clearance (``clearance_margin_m`` > 0): the search runs first on the inflation grown by
the margin, between the comfortable cells nearest to the start and the goal (joined to them by
straight segments checked on the bare inflation), so the path keeps off the walls where there is
room. The exact shortest path on the bare inflation (the minimum clearance) is searched as well;
it is taken when the roomy path does not exist (a narrow door, a goal in a niche) or is more than
``clearance_max_detour`` (a fraction) longer. ``PlanResult.clearance`` says which one was taken.
Each search is exact on its own grid.

Refusals raise ``PlanningError`` with a machine-readable ``reason`` and a sentence.
Pure numpy/numba: no I/O, no bus.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from ..maps.grid import OccupancyGrid
from . import inflation as infl
from . import search
from .interface import GlobalPlanner
from .searches import GridSearch, Scratch, search_for

if TYPE_CHECKING:
    from ..config.nav import PlannerConfig
    from ..config.robot import RobotConfig


class PlanningError(ValueError):
    """A request the planner refuses; ``reason`` is one of ``REASONS``."""

    REASONS = ("not_a_number", "outside_map", "start_outside_map", "goal_blocked", "start_blocked", "no_path")

    def __init__(self, reason: str, message: str) -> None:
        assert reason in self.REASONS, reason
        self.reason = reason
        super().__init__(message)


@dataclasses.dataclass
class PlanResult:
    points: np.ndarray          # (N, 2) map-frame points, start first, spacing <= spacing_m
    vertices: np.ndarray        # (K, 2) map-frame corners of the smoothed polyline
    cells: np.ndarray           # (M, 2) grid (row, col) of the optimal search path
    cost_cells: float           # optimal 8-connected cost in cells (before smoothing)
    length_m: float             # length of the published polyline (m)
    planning_time_s: float
    expanded: int               # nodes popped (jump points for JPS)
    goal_xy: tuple[float, float]
    goal_snapped: bool
    start_snapped: bool
    explored: np.ndarray | None = None  # bool (H, W) cells touched by the search (debug image)
    clearance: str = "minimum"  # "preferred": found with the clearance margin; "minimum": on the bare inflation


def _finite_xy(name: str, xy) -> tuple[float, float]:
    try:
        x, y = xy
        x, y = float(x), float(y)
    except (TypeError, ValueError):
        raise PlanningError("not_a_number", f"{name} must be two numbers (x, y), got {xy!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise PlanningError("not_a_number", f"{name} must be finite, got ({x}, {y})")
    return x, y


class GridPlanner(GlobalPlanner):
    """Plans on one map. Thread-safe (one query at a time; the scratch arrays are shared)."""

    def __init__(self, grid: OccupancyGrid, config: PlannerConfig, robot: RobotConfig, *,
                 image: np.ndarray | None = None) -> None:
        """``config``: the ``planner`` section (every parameter, its default and its check are
        defined there once; a test or a tool varies one with ``config.replaced(...)``); ``robot``: the
        ``robot`` section, whose footprint gives the round inflation's radius unless
        ``config.inflation_radius_m`` sets one; ``image``: the map's PGM bytes, which the seed's
        square inflation classifies (``seed_square``)."""
        if not isinstance(grid, OccupancyGrid):
            raise TypeError(f"grid must be an OccupancyGrid, got {type(grid).__name__}")
        c = config
        self.grid_search = search_for(c)  # refuses an unknown algorithm, neighbours or heuristic
        self.config = c
        self.max_detour = float(c.clearance_max_detour)
        self.grid = grid
        self.algorithm = "astar" if c.neighbours == "rays" else c.algorithm
        self.neighbours = c.neighbours
        self.smooth = bool(c.smooth)
        self.spacing_m = float(c.path_spacing_m)
        self.goal_snap_cells = c.goal_snap_radius_m / grid.resolution
        self.inflation_radius_m = inflation_radius_m(c, robot)
        radius_cells = self.inflation_radius_m / grid.resolution
        if image is not None:
            if np.asarray(image).shape != grid.shape:
                raise ValueError(f"image shape {np.asarray(image).shape} differs from the grid {grid.shape}")
            raw = infl.classify_image(image, free_threshold_byte=c.free_threshold_byte,
                                      unknown_byte=205, unknown_is_free=c.unknown_is_free)
        else:
            raw = infl.classify_grid(grid.data, free_threshold_byte=c.free_threshold_byte, unknown_is_free=c.unknown_is_free)
        # preferred clearance: the same inflation grown by the margin; a path is searched there
        # first so it keeps off the walls where there is room (the seed controller cuts corners
        # and the footprint's front reaches past the radius), and on the bare inflation otherwise
        self.margin_cells = c.clearance_margin_m / grid.resolution
        self.classes, grown = infl.inflate_with_margin(raw, mode=c.inflation, boundary_cells=c.boundary_cells,
                                                       radius_cells=radius_cells, margin_cells=self.margin_cells)
        # the start may sit in the inflation (the robot brushed a wall): leave it the short way
        self.start_snap_cells = (c.boundary_cells * math.sqrt(2.0) if c.inflation == "seed_square" else radius_cells) + 2.0
        h, w = grid.shape
        if max(h, w) + 2 > np.iinfo(np.int16).max:
            raise ValueError(f"grid {h}x{w} is too large for the jump tables (at most 32765 cells a side)")
        self.base = _Layer(self.classes, self.grid_search)
        self.free = self.base.free
        self.comfort: _Layer | None = None if grown is None else _Layer(grown, self.grid_search)
        self._scratch = Scratch.for_cells((h + 2) * (w + 2))
        self._lock = threading.Lock()

    @classmethod
    def from_config(cls, grid: OccupancyGrid, planner_cfg: PlannerConfig, robot_cfg: RobotConfig) -> GridPlanner:
        return cls(grid, planner_cfg, robot_cfg)

    # --- queries -----------------------------------------------------------------------------
    def cell_of(self, xy) -> tuple[int, int] | None:
        r, c = self.grid.world_to_cell(xy[0], xy[1])
        r, c = int(r), int(c)
        return (r, c) if (0 <= r < self.grid.height and 0 <= c < self.grid.width) else None

    def check_goal(self, goal_xy) -> tuple[tuple[int, int], bool]:
        """The goal cell (snapped when allowed) and whether it was snapped; raises PlanningError."""
        gx, gy = _finite_xy("goal", goal_xy)
        cell = self.cell_of((gx, gy))
        if cell is None:
            xmin, ymin, xmax, ymax = self.grid.bounds()
            raise PlanningError("outside_map", f"goal ({gx:.3f}, {gy:.3f}) is outside the map "
                                f"[{xmin:.2f}, {xmax:.2f}] x [{ymin:.2f}, {ymax:.2f}] m")
        if self.classes[cell] == infl.FREE:
            return cell, False
        what = {infl.OBSTACLE: "an obstacle", infl.INFLATED: "an obstacle's inflation", infl.UNKNOWN: "unknown space"}[int(self.classes[cell])]
        snapped = self._nearest_free(cell, self.goal_snap_cells)
        if snapped is None:
            extra = f" and no free cell within {self.goal_snap_cells * self.grid.resolution:.2f} m" if self.goal_snap_cells > 0 else ""
            raise PlanningError("goal_blocked", f"goal ({gx:.3f}, {gy:.3f}) is inside {what}{extra}")
        return snapped, True

    def _nearest_free(self, cell: tuple[int, int], radius_cells: float) -> tuple[int, int] | None:
        if radius_cells <= 0:
            return None
        r0, c0 = cell
        k = int(math.ceil(radius_cells))
        rlo, rhi = max(0, r0 - k), min(self.grid.height, r0 + k + 1)
        clo, chi = max(0, c0 - k), min(self.grid.width, c0 + k + 1)
        win = self.classes[rlo:rhi, clo:chi] == infl.FREE
        if not win.any():
            return None
        rr, cc = np.nonzero(win)
        d2 = (rr + rlo - r0) ** 2 + (cc + clo - c0) ** 2
        i = int(np.argmin(d2))
        if d2[i] > radius_cells * radius_cells + 1e-9:
            return None
        return int(rr[i] + rlo), int(cc[i] + clo)

    def plan(self, start_xy, goal_xy, *, record: bool = False) -> PlanResult:
        t0 = time.perf_counter()
        sx, sy = _finite_xy("start", start_xy)
        goal_cell, goal_snapped = self.check_goal(goal_xy)
        start_cell = self.cell_of((sx, sy))
        if start_cell is None:
            raise PlanningError("start_outside_map", f"start ({sx:.3f}, {sy:.3f}) is outside the map")
        start_snapped = False
        if self.classes[start_cell] != infl.FREE:
            snapped = self._nearest_free(start_cell, self.start_snap_cells)
            if snapped is None:
                raise PlanningError("start_blocked", f"start ({sx:.3f}, {sy:.3f}) is inside an obstacle with no free cell "
                                    f"within {self.start_snap_cells * self.grid.resolution:.2f} m")
            start_cell, start_snapped = snapped, True
        cells, cost, expanded, explored = self._search(self.base, start_cell, goal_cell, record)
        if cells is None:
            raise PlanningError("no_path", f"no collision-free path from ({sx:.3f}, {sy:.3f}) to the goal cell "
                                f"{goal_cell} ({expanded} nodes expanded)")
        tier = "minimum"
        found = self._plan_with_clearance(start_cell, goal_cell, record) if self.comfort is not None else None
        if found is not None and found[1] <= (1.0 + self.max_detour) * cost + 1e-9:
            tier = "preferred"
            cells, cost, expanded2, explored, vertices_cells = found
            expanded += expanded2
        else:
            vertices_cells = search.shortcut(self.base.free, cells + 1) - 1 if self.smooth else _corners(cells)
        vx, vy = self.grid.cell_to_world(vertices_cells[:, 0], vertices_cells[:, 1])
        vertices = np.column_stack([vx, vy])
        # the robot is somewhere inside its start cell: start the path where it really is
        vertices[0] = (sx, sy)
        if not goal_snapped:
            vertices[-1] = _finite_xy("goal", goal_xy)
        if len(vertices) == 1:
            vertices = np.vstack([vertices, vertices])
        points = densify(vertices, self.spacing_m)
        length = float(np.sum(np.hypot(*np.diff(vertices, axis=0).T)))
        return PlanResult(points=points, vertices=vertices, cells=cells, cost_cells=cost, length_m=length,
                          planning_time_s=time.perf_counter() - t0, expanded=expanded,
                          goal_xy=(float(vertices[-1, 0]), float(vertices[-1, 1])), goal_snapped=goal_snapped,
                          start_snapped=start_snapped, explored=explored, clearance=tier)

    def _plan_with_clearance(self, start_cell, goal_cell, record):
        """Search on the grown inflation between the nearest comfortable cells to the start and the
        goal (joined to them by straight segments checked on the bare inflation); None when there
        is no such path."""
        comfort = self.comfort
        reach = self.margin_cells + 2.0
        cs = self._nearest_joinable(comfort, start_cell, reach)
        cg = self._nearest_joinable(comfort, goal_cell, reach)
        if cs is None or cg is None:
            return None
        cells, cost, expanded, explored = self._search(comfort, cs, cg, record)
        if cells is None:
            return None
        inner = search.shortcut(comfort.free, cells + 1) - 1 if self.smooth else _corners(cells)
        # the joins to the real start and goal cells (straight segments, checked free above)
        head = [np.array([start_cell])] if cs != tuple(start_cell) else []
        tail = [np.array([goal_cell])] if cg != tuple(goal_cell) else []
        full = np.vstack(head + [cells] + tail).astype(np.int64)
        vertices = np.vstack(head + [inner] + tail).astype(np.int64)
        cost += math.hypot(cs[0] - start_cell[0], cs[1] - start_cell[1]) + math.hypot(cg[0] - goal_cell[0], cg[1] - goal_cell[1])
        return full, cost, expanded, explored, vertices

    def _nearest_joinable(self, layer: _Layer, cell, radius_cells: float):
        """``cell`` if it is free in ``layer``, else the nearest free cell of ``layer`` within the
        radius whose straight segment to ``cell`` is free in the bare inflation."""
        if layer.classes[cell] == infl.FREE:
            return tuple(cell)
        r0, c0 = cell
        k = int(math.ceil(radius_cells))
        rlo, rhi = max(0, r0 - k), min(self.grid.height, r0 + k + 1)
        clo, chi = max(0, c0 - k), min(self.grid.width, c0 + k + 1)
        rr, cc = np.nonzero(layer.classes[rlo:rhi, clo:chi] == infl.FREE)
        if len(rr) == 0:
            return None
        rr, cc = rr + rlo, cc + clo
        d2 = (rr - r0) ** 2 + (cc - c0) ** 2
        for i in np.argsort(d2, kind="stable"):
            if d2[i] > radius_cells * radius_cells:
                break
            if search.segment_free(self.base.free, r0 + 1, c0 + 1, int(rr[i]) + 1, int(cc[i]) + 1):
                return int(rr[i]), int(cc[i])
        return None

    def search_cells(self, start_cell: tuple[int, int], goal_cell: tuple[int, int], record: bool = False):
        """Raw grid search on the bare inflation between two traversable cells: (cells or None,
        cost in cells, expanded)."""
        cells, cost, expanded, _ = self._search(self.base, start_cell, goal_cell, record)
        return cells, cost, expanded

    def _search(self, layer: _Layer, start_cell, goal_cell, record):
        w = layer.free.shape[1]
        s = (start_cell[0] + 1) * w + start_cell[1] + 1
        g = (goal_cell[0] + 1) * w + goal_cell[1] + 1
        sc = self._scratch
        with self._lock:
            sc.query += 1
            if 2 * sc.query + 1 >= np.iinfo(np.int32).max:
                sc.stamp[:] = 0
                sc.query = 1
            if record:
                sc.explored[:] = 0
            cost, expanded = self.grid_search.run(layer.free, layer.prepared, s, g, sc, record)
            explored = None
            if record:
                h, ww = self.grid.shape
                explored = sc.explored.reshape(h + 2, ww + 2)[1:-1, 1:-1].astype(bool)
            if cost < 0:
                return None, math.inf, int(expanded), explored
            cells = search.reconstruct(sc.parent, g, w) - 1
        return cells, float(cost), int(expanded), explored

    def warm_up(self) -> None:
        """Compile (or load from the cache) every kernel this planner uses, on a tiny grid."""
        warm_up_kernels()


def inflation_radius_m(planner_cfg: PlannerConfig, robot_cfg: RobotConfig) -> float:
    """The round inflation's radius: ``planner.inflation_radius_m``, or the footprint's."""
    if planner_cfg.inflation_radius_m is not None:
        return float(planner_cfg.inflation_radius_m)
    return float(robot_cfg.footprint.effective_radius_m)


#: The global planners by ``planner.plugin`` name.
PLANNERS: dict[str, type[GlobalPlanner]] = {"grid": GridPlanner}


def make_planner(grid: OccupancyGrid, planner_cfg, robot_cfg) -> GlobalPlanner:
    """The planner ``planner_cfg.plugin`` names, for ``grid``."""
    cls = PLANNERS.get(planner_cfg.plugin)
    if cls is None:
        raise ValueError(f"planner.plugin must be one of {', '.join(sorted(PLANNERS))}, got {planner_cfg.plugin!r}")
    return cls.from_config(grid, planner_cfg, robot_cfg)


class _Layer:
    """One traversability grid for the search: cost classes, the padded free grid, jump tables."""

    def __init__(self, classes: np.ndarray, grid_search: GridSearch) -> None:
        h, w = classes.shape
        self.classes = classes
        self.free = np.zeros((h + 2, w + 2), dtype=np.uint8)
        self.free[1:-1, 1:-1] = classes == infl.FREE
        self.prepared = grid_search.prepare(self.free)


def _corners(cells: np.ndarray) -> np.ndarray:
    """Drop the cells where the direction does not change (the unsmoothed polyline)."""
    if len(cells) <= 2:
        return cells
    d = np.diff(cells, axis=0)
    turn = np.any(d[1:] != d[:-1], axis=1)
    keep = np.concatenate([[True], turn, [True]])
    return cells[keep]


def densify(vertices: np.ndarray, spacing: float) -> np.ndarray:
    """Points along the polyline with every vertex kept and no gap longer than ``spacing``."""
    v = np.asarray(vertices, dtype=np.float64)
    out = [v[:1]]
    for a, b in zip(v[:-1], v[1:]):
        seg = float(np.hypot(*(b - a)))
        n = max(1, int(math.ceil(seg / spacing - 1e-9)))
        t = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        out.append(a + (b - a) * t)
    pts = np.vstack(out)
    # zero-length segments (start == first vertex) would repeat a point
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
    pts = pts[keep]
    if len(pts) == 1:
        pts = np.vstack([pts, pts])
    return pts


def warm_up_kernels() -> None:
    free = np.zeros((6, 6), dtype=np.uint8)
    free[1:-1, 1:-1] = 1
    n = free.size
    stamp = np.zeros(n, dtype=np.int32)
    g = np.zeros(n)
    parent = np.zeros(n, dtype=np.int32)
    explored = np.zeros(n, dtype=np.uint8)
    s, e = 1 * 6 + 1, 4 * 6 + 4
    search.jps(free, search.jump_tables(free), s, e, 1, stamp, g, parent, 1, explored, False)
    cells = search.reconstruct(parent, e, 6)
    search.shortcut(free, cells)
    dirs, rc, rl, rm = search.ray_tables(8, 3)
    search.astar(free, s, e, 0, stamp, g, parent, 2, explored, True, dirs, rc, rl, rm)
    search.astar(free, s, e, 1, stamp, g, parent, 3, explored, False, np.zeros((0, 2), dtype=np.int64),
                 np.zeros((0, 1, 2), dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 1), dtype=np.int64))
    infl.squared_distance_transform(np.eye(4, dtype=bool))
