"""The planning interfaces: the searches behind GridPlanner selected by config, and a global
planner plugged in by name through make_planner."""

import numpy as np
import pytest

from amrd.config import AmrdConfig
from amrd.maps import OccupancyGrid
from amrd.planning import PLANNERS, GlobalPlanner, GridPlanner, PlanningError, make_planner, search_for
from amrd.planning.searches import AStarSearch, JumpPointSearch, RayAStarSearch, make_search

from conftest import grid_planner


def wall_grid():
    data = np.zeros((40, 60), dtype=np.int8)
    data[5:35, 30] = 100  # a wall with a gap at the top and the bottom
    return OccupancyGrid(data, 0.1, (0.0, 0.0, 0.0))


def test_the_config_selects_the_search():
    cfg = AmrdConfig().planner
    assert type(search_for(cfg)) is JumpPointSearch
    assert type(search_for(cfg.replaced(algorithm="astar"))) is AStarSearch
    assert type(search_for(cfg.replaced(neighbours="rays"))) is RayAStarSearch
    with pytest.raises(ValueError, match="heuristic"):
        make_search("jps", "8", "manhattan", ray_count=16, ray_length_cells=10)
    with pytest.raises(ValueError, match="algorithm must be one of"):
        make_search("astar_rays", "8", "euclidean", ray_count=16, ray_length_cells=10)


def test_jps_and_astar_find_the_same_cost_through_the_interface():
    g = wall_grid()
    res = {alg: grid_planner(g, algorithm=alg, inflation_radius_m=0.2, clearance_margin_m=0.0).plan((1.0, 2.0), (5.0, 2.0))
           for alg in ("jps", "astar")}
    assert res["jps"].cost_cells == pytest.approx(res["astar"].cost_cells)
    assert res["jps"].expanded < res["astar"].expanded  # the jump points earn their place
    rays = grid_planner(g, neighbours="rays", inflation_radius_m=0.2, clearance_margin_m=0.0).plan((1.0, 2.0), (5.0, 2.0))
    # the seed's rays are not bound to the 8 directions: a path, not necessarily the 8-connected cost
    assert np.isfinite(rays.cost_cells) and tuple(rays.points[-1]) == pytest.approx((5.0, 2.0))


def test_a_global_planner_is_plugged_in_by_name(monkeypatch):
    class Straight(GlobalPlanner):
        """A planner that refuses everything but the straight line (a plugin for the test)."""

        def __init__(self, grid):
            self.grid = grid

        @classmethod
        def from_config(cls, grid, planner_cfg, robot_cfg):
            return cls(grid)

        def plan(self, start_xy, goal_xy):
            raise PlanningError("no_path", "straight lines only")

    cfg = AmrdConfig()
    assert isinstance(make_planner(wall_grid(), cfg.planner, cfg.robot), GridPlanner)
    monkeypatch.setitem(PLANNERS, "grid", Straight)
    p = make_planner(wall_grid(), cfg.planner, cfg.robot)
    with pytest.raises(PlanningError, match="straight lines only"):
        p.plan((0, 0), (1, 1))
    with pytest.raises(ValueError, match="plugin"):
        make_planner(wall_grid(), cfg.planner.model_construct(**{**cfg.planner.model_dump(), "plugin": "rrt"}), cfg.robot)
