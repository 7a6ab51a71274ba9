"""The grid searches behind ``GridPlanner``: one small interface, one class per search.

A ``GridSearch`` finds the optimal path between two cells of a padded traversability grid
(``free``: uint8, 1 traversable, a border of 0 all round; cells as flat indices). ``prepare``
makes what the search needs per grid once (JPS: its jump tables); ``run`` answers one query on
the planner's shared scratch arrays and returns ``(cost in cells, nodes expanded)``, cost < 0
when there is no path. The planner reconstructs the path from ``scratch.parent``.

Implementations, selected by config (``search_for(planner_cfg)``, the search's ``name``):

* ``jps`` -- jump point search on the 8-connected grid (exact, the default; Harabor & Grastien);
* ``astar`` -- plain A* on the 8-connected grid (the same cost, more expansions);
* ``astar_rays`` -- A* with the seed's radial ray neighbours (§5.2, ``planner.neighbours: rays``).

A new search: subclass ``GridSearch``, give it a ``name``, add it to ``SEARCHES`` and to
``search_for``'s mapping from the config. Pure numpy/numba: no I/O, no bus.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from . import search


@dataclasses.dataclass
class Scratch:
    """The per-query arrays every search shares (one set per planner, reused: ``query`` stamps
    which entries are current, so nothing is cleared between queries)."""

    stamp: np.ndarray
    g: np.ndarray
    parent: np.ndarray
    explored: np.ndarray
    query: int = 0

    @classmethod
    def for_cells(cls, n: int) -> Scratch:
        return cls(np.zeros(n, dtype=np.int32), np.zeros(n, dtype=np.float64), np.zeros(n, dtype=np.int32),
                   np.zeros(n, dtype=np.uint8))


class GridSearch(ABC):
    """One exact search on a padded free grid (see the module docstring)."""

    name: ClassVar[str]

    def __init__(self, heuristic: int) -> None:
        """``heuristic``: ``search.H_EUCLIDEAN`` or ``search.H_OCTILE`` (``planner.heuristic``)."""
        self.heuristic = heuristic

    def prepare(self, free: np.ndarray) -> Any:
        """What ``run`` needs for this grid, computed once per grid (None by default)."""
        return None

    @abstractmethod
    def run(self, free: np.ndarray, prepared: Any, start: int, goal: int, scratch: Scratch, record: bool) -> tuple[float, int]:
        """(cost in cells, expanded) of the optimal path from ``start`` to ``goal``; cost < 0: none."""


class JumpPointSearch(GridSearch):
    name = "jps"

    def prepare(self, free: np.ndarray) -> np.ndarray:
        return search.jump_tables(free)

    def run(self, free, prepared, start, goal, scratch, record):
        return search.jps(free, prepared, start, goal, self.heuristic, scratch.stamp, scratch.g, scratch.parent,
                          scratch.query, scratch.explored, record)


_NO_RAYS = (np.zeros((0, 2), dtype=np.int64), np.zeros((0, 1, 2), dtype=np.int64), np.zeros(0, dtype=np.int64),
            np.zeros((0, 1), dtype=np.int64))


class AStarSearch(GridSearch):
    name = "astar"

    def _rays(self):
        return _NO_RAYS

    def run(self, free, prepared, start, goal, scratch, record):
        dirs, cells, length, mark = self._rays()
        return search.astar(free, start, goal, self.heuristic, scratch.stamp, scratch.g, scratch.parent, scratch.query,
                            scratch.explored, record, dirs, cells, length, mark)


class RayAStarSearch(AStarSearch):
    """A* whose neighbours are the cells at the ends of ``ray_count`` radial rays of up to
    ``ray_length_cells`` (the seed's planner, §5.2)."""

    name = "astar_rays"

    def __init__(self, heuristic: int, *, ray_count: int, ray_length_cells: int) -> None:
        super().__init__(heuristic)
        self._tables = search.ray_tables(ray_count, ray_length_cells)

    def _rays(self):
        return self._tables


SEARCHES: dict[str, type[GridSearch]] = {cls.name: cls for cls in (JumpPointSearch, AStarSearch, RayAStarSearch)}


def make_search(algorithm: str, neighbours: str, heuristic: str, *, ray_count: int, ray_length_cells: int) -> GridSearch:
    """The search the planner options name: ``neighbours: rays`` is the seed's ray A* (whatever
    ``algorithm`` says: jump points need the 8-connected grid), else ``algorithm``."""
    if neighbours not in ("8", "rays"):
        raise ValueError(f"neighbours must be '8' or 'rays', got {neighbours!r}")
    if heuristic not in ("euclidean", "octile"):
        raise ValueError(f"heuristic must be euclidean or octile, got {heuristic!r}")
    h = search.H_OCTILE if heuristic == "octile" else search.H_EUCLIDEAN
    if neighbours == "rays":
        return RayAStarSearch(h, ray_count=ray_count, ray_length_cells=ray_length_cells)
    cls = SEARCHES.get(algorithm)
    if cls is None or cls is RayAStarSearch:
        raise ValueError(f"algorithm must be one of jps, astar, got {algorithm!r}")
    return cls(h)


def search_for(planner_cfg) -> GridSearch:
    """The search of a ``planner`` config section."""
    return make_search(planner_cfg.algorithm, planner_cfg.neighbours, planner_cfg.heuristic,
                       ray_count=planner_cfg.ray_count, ray_length_cells=planner_cfg.ray_length_cells)
