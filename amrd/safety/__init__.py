"""Motor-path safety geometry: footprint, zones, time to collision (pure numerics)."""

from .zones import (
           Judgement,
           Rect,
           ZoneError,
           arc_poses,
           footprint_rect,
           in_swept_zone,
           judge,
           scan_to_base,
           time_to_collision,
           zone_rect,
)

__all__ = ["Judgement", "Rect", "ZoneError", "arc_poses", "footprint_rect", "in_swept_zone", "judge", "scan_to_base",
           "time_to_collision", "zone_rect"]
