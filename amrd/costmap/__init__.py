"""Costmap layers built from the sensors (pure numerics): ``ObstacleLayer``, the rolling obstacle
grid of the scans. The planner combines it with the static map (``amrd.planning.obstacles``)."""

from .layer import FREE, OCCUPIED, UNKNOWN, ObstacleLayer

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "ObstacleLayer"]
