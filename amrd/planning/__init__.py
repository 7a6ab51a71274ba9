"""Global planning (seed §5.1-5.3): obstacle inflation, grid search (JPS / A* / ray neighbours),
path post-processing in the map frame. Pure numerics: no I/O, no bus."""

from .inflation import FREE, INFLATED, OBSTACLE, UNKNOWN, InflationError, classify_grid, classify_image, inflate
from .planner import GridPlanner, PlanningError, PlanResult, densify, warm_up_kernels

__all__ = ["FREE", "INFLATED", "OBSTACLE", "UNKNOWN", "InflationError", "classify_grid", "classify_image", "inflate",
           "GridPlanner", "PlanningError", "PlanResult", "densify", "warm_up_kernels"]
