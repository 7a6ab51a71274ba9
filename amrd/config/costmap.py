"""The obstacle layer (``amrd.costmap``, service ``costmap``): Nav2's rolling-window obstacle
layer from the LiDAR scans."""

from __future__ import annotations

from pydantic import model_validator

from .base import Field, Section


class CostmapConfig(Section):
    size_m: float = Field(8.0, ge=1.0, le=50.0, description="side of the square rolling window centred on the robot (m)")
    resolution_m: float = Field(0.05, gt=0, le=1.0, description="cell size (m); the seed's maps are 0.05 m")
    obstacle_max_range_m: float = Field(4.0, gt=0, description="a reading at most this long marks its endpoint (Nav2 obstacle_max_range, m); longer ones only clear")
    raytrace_max_range_m: float = Field(5.0, gt=0, description="beams clear the cells they cross up to this range (Nav2 raytrace_max_range, m)")
    footprint_clearing: bool = Field(True, description="clear the cells under the robot's footprint after each scan (Nav2 footprint_clearing_enabled)")
    publish_rate_hz: float = Field(5.0, gt=0, le=50, description="rate of costmap/obstacles (Hz); each scan updates the layer as it arrives")
    max_pose_wait_s: float = Field(0.5, gt=0, description="a scan waits at most this long for the pose at its stamp (the localization runs on the same scan), then is dropped (counted)")

    @model_validator(mode="after")
    def _grid_fits(self):
        cells = round(self.size_m / self.resolution_m)  # the layer's cells a side
        if not 4 <= cells <= 2000:
            raise ValueError(f"size_m / resolution_m is {cells} cells a side; 4 to 2000")
        return self
