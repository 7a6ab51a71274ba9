"""Motor-path safety geometry: footprint, zones, time to collision, points closing in (pure numerics)."""

from .closing import ClosingPoints
from .zones import (
           Judgement,
           Rect,
           ZoneError,
           arc_poses,
           fastest_point_speed,
           footprint_rect,
           in_swept_zone,
           judge,
           scan_to_base,
           stop_reach_m,
           time_to_collision,
           zone_rect,
)

__all__ = ["ClosingPoints", "Judgement", "Rect", "ZoneError", "arc_poses", "fastest_point_speed", "footprint_rect", "in_swept_zone", "judge", "scan_to_base",
           "stop_reach_m", "time_to_collision", "zone_rect"]
