"""``OccupancyGrid`` <-> the ``OccupancyGridMsg`` bus message (same layout: row 0 at the origin)."""

from __future__ import annotations

from ..messages.types import OccupancyGridMsg
from .grid import OccupancyGrid


def grid_to_msg(grid: OccupancyGrid, stamp: float, name: str = "") -> OccupancyGridMsg:
    x, y, yaw = grid.origin
    return OccupancyGridMsg(stamp=float(stamp), frame_id="map", resolution=float(grid.resolution), origin_x=x,
                            origin_y=y, origin_yaw=yaw, data=grid.data, name=name)


def msg_to_grid(msg: OccupancyGridMsg) -> OccupancyGrid:
    """Raises ValueError naming the problem (empty data, bad resolution)."""
    return OccupancyGrid(msg.data, msg.resolution, (msg.origin_x, msg.origin_y, msg.origin_yaw))


def grid_msg_key(msg: OccupancyGridMsg) -> tuple:
    """What identifies a map's content (shape, resolution, origin, cells): equal keys, same map."""
    import zlib

    import numpy as np

    return (tuple(msg.data.shape), msg.resolution, msg.origin_x, msg.origin_y, msg.origin_yaw,
            zlib.crc32(np.ascontiguousarray(msg.data).tobytes()))
