"""Global planning (seed §5.1-5.3): obstacle inflation, grid search (JPS / A* / ray neighbours),
path post-processing in the map frame. Pure numerics: no I/O, no bus.

Interfaces where planning grows: ``GlobalPlanner`` (``interface.py``; ``GridPlanner`` is the one
implementation, selected by ``planner.plugin`` through ``make_planner``) and ``GridSearch``
(``searches.py``; JPS, A*, the seed's ray A*, selected by ``planner.algorithm`` /
``planner.neighbours`` through ``search_for``)."""

from .inflation import FREE, INFLATED, OBSTACLE, UNKNOWN, InflationError, classify_grid, classify_image, inflate
from .interface import GlobalPlanner
from .planner import (
                      PLANNERS,
                      GridPlanner,
                      PlanningError,
                      PlanResult,
                      densify,
                      inflation_radius_m,
                      make_planner,
                      warm_up_kernels,
)
from .searches import SEARCHES, GridSearch, search_for

__all__ = ["FREE", "INFLATED", "OBSTACLE", "UNKNOWN", "InflationError", "classify_grid", "classify_image", "inflate",
           "GlobalPlanner", "GridPlanner", "PLANNERS", "inflation_radius_m", "make_planner", "PlanningError", "PlanResult", "densify",
           "warm_up_kernels", "GridSearch", "SEARCHES", "search_for"]
