"""The global-planner interface (Nav2's ``GlobalPlanner`` plugin, in the style of python-can's
``BusABC``): a path between two map-frame points on one map, or ``PlanningError`` with a reason.

The ``planner`` service builds one per map with ``make_planner(grid, config.planner,
config.robot)``, which picks the class named by ``planner.plugin`` from ``PLANNERS``
(``amrd.planning.planner``; ``grid``: ``GridPlanner``, inflation + a ``GridSearch`` +
post-processing). A new planner: subclass ``GlobalPlanner``, implement ``from_config`` and
``plan``, add it to ``PLANNERS`` and to the ``planner.plugin`` choices in ``amrd/config/nav.py``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..maps.grid import OccupancyGrid
    from .planner import PlanResult


class GlobalPlanner(ABC):
    """Plans on one map (``grid``); built once per map, queried many times."""

    grid: OccupancyGrid

    @classmethod
    @abstractmethod
    def from_config(cls, grid: OccupancyGrid, planner_cfg, robot_cfg) -> GlobalPlanner:
        """The planner of ``grid`` with the ``planner`` and ``robot`` config sections."""

    @abstractmethod
    def plan(self, start_xy, goal_xy) -> PlanResult:
        """The path from ``start_xy`` to ``goal_xy`` (map frame, m); ``PlanningError`` (with a
        ``reason`` from ``PlanningError.REASONS``) when there is none."""
