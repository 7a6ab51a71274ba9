"""Occupancy grids, the image <-> map frame alignment (seed §5.3) and ROS map_server files."""

from .grid import OccupancyGrid, image_to_map, map_to_image
from .io import MapError, MapFile, load_map, resolve_map_path, save_map

__all__ = ["OccupancyGrid", "image_to_map", "map_to_image", "MapError", "MapFile", "load_map", "resolve_map_path", "save_map"]
