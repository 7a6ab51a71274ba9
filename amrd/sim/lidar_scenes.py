"""Scenes for an emulated LiDAR running without a world (``amrd emulate lidar``, tests): the true
ranges ``source(bearings_rad, t)`` of ``amrd.sim.lidar_emulator.ScanSource`` from a fixed laser
pose, laser frame, counter-clockwise, ``np.inf`` where nothing is hit."""

from __future__ import annotations

import math

import numpy as np

from ..maps.io import load_map
from .lidar_emulator import ScanSource
from .raycast import RayCaster


def circular_room_source(radius_m: float = 4.0, offset: tuple[float, float] = (0.0, 0.0)) -> ScanSource:
    """Ranges from a point ``offset`` inside a circular wall of ``radius_m`` (analytic truth)."""
    ox, oy = offset
    if math.hypot(ox, oy) >= radius_m:
        raise ValueError("the laser must be inside the room")

    def source(bearings: np.ndarray, t: float) -> np.ndarray:
        c, s = np.cos(bearings), np.sin(bearings)
        b = ox * c + oy * s
        return -b + np.sqrt(b * b - (ox * ox + oy * oy - radius_m * radius_m))

    return source


def map_scene_source(map_yaml: str, pose: tuple[float, float, float], *, occupied_threshold: int,
                     max_range_m: float = 25.0) -> ScanSource:
    """Ray casting against a map (ROS map_server YAML) from a fixed laser pose in its frame, cells
    at or above ``occupied_threshold`` blocking; raises ``amrd.maps.io.MapError`` for a map that
    cannot be read."""
    caster = RayCaster(load_map(map_yaml).grid, occupied_threshold=occupied_threshold)

    def source(bearings: np.ndarray, t: float) -> np.ndarray:
        return caster.scan(pose, bearings, max_range_m)

    return source
