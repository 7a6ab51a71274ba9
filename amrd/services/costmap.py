"""``costmap``: the obstacle layer (``amrd.costmap.ObstacleLayer``) from the LiDAR scans.

Subscribes ``scan`` (LaserScan, laser frame) and ``pose`` (the continuous base_link pose in
``map``, published by amcl with the stamp of the scan it was computed from). Each scan waits for
the pose of its stamp (interpolated between two poses; at most ``costmap.max_pose_wait_s``, then
it is dropped and counted), then updates the layer: clearing along each beam, marking the
endpoints, clearing the footprint. ``costmap/obstacles`` (OccupancyGridMsg, map frame, name
``obstacles``; -1 unknown, 0 free, 100 occupied; stamp = the last scan used) is published at
``costmap.publish_rate_hz``. The layer holds everything the LiDAR sees, walls included; the
planner keeps only what the static map does not have (``amrd.planning.obstacles``).

Health: scans, updates, update_ms (wall time of the last update), update_ms_max, marked
(endpoints of the last scan), occupied_cells, scans_without_pose, scans_too_old, published.
Degraded while no scan or no pose arrives.
"""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import AsyncIterator
from typing import TYPE_CHECKING, TypeVar

from ..amcl.odom_buffer import TOO_OLD, WAIT, OdomBuffer
from ..clock import Rate
from ..costmap import OCCUPIED, ObstacleLayer
from ..maps.convert import grid_to_msg
from ..messages import Message
from ..messages.types import LaserScan, Pose
from ..service import Service

if TYPE_CHECKING:
    from ..bus import Subscription

M = TypeVar("M", bound=Message)

_NO_INPUT_S = 2.0


class CostmapService(Service):
    kind = "costmap"

    async def start(self) -> None:
        cfg = self.config.costmap
        self.layer = ObstacleLayer(cfg, self.config.robot.footprint)
        await asyncio.to_thread(self.layer.warm_up)
        laser = self.config.robot.laser
        self.mount = (laser.x_m, laser.y_m, laser.theta_rad)
        self.poses = OdomBuffer(maxlen=256)
        self.pending: collections.deque[tuple[float, LaserScan]] = collections.deque()
        self.last_stamp: float | None = None
        self.scan_sub = self.bus.subscribe("scan", LaserScan, maxsize=4)
        self.pose_sub = self.bus.subscribe("pose", Pose, maxsize=8)
        for key in ("scans", "updates", "scans_without_pose", "scans_too_old", "published", "bad_frames"):
            self.health.set(key, 0)

    async def run(self) -> None:
        await asyncio.gather(self._scans(), self._poses(), self._publish())

    async def _received(self, sub: Subscription[M], what: str) -> AsyncIterator[M]:
        """The messages of ``sub``; the health says "no <what> received" while none came for
        ``_NO_INPUT_S``."""
        while True:
            try:
                yield await sub.get(timeout=_NO_INPUT_S)
            except TimeoutError:
                self.health.degrade(f"no {what} received")

    async def _scans(self) -> None:
        async for scan in self._received(self.scan_sub, "scans"):
            self.health.inc("scans")
            if scan.frame_id != "laser":
                self.health.inc("bad_frames")
                self.health.error(f"scan in frame {scan.frame_id!r}, expected 'laser'")
                continue
            self.pending.append((self.clock.now(), scan))
            self._drain()

    async def _poses(self) -> None:
        async for pose in self._received(self.pose_sub, "pose"):
            if pose.frame_id != "map":
                self.health.inc("bad_frames")
                self.health.error(f"pose in frame {pose.frame_id!r}, expected 'map'")
                continue
            self.poses.add(pose.stamp, (pose.x, pose.y, pose.theta))
            self._drain()

    def _drain(self) -> None:
        """Update the layer with every pending scan whose pose is known, oldest first."""
        wait_s = self.config.costmap.max_pose_wait_s
        now = self.clock.now()
        while self.pending:
            arrived, scan = self.pending[0]
            pose = self.poses.lookup(scan.stamp)
            if pose == WAIT:
                if now - arrived <= wait_s:
                    return
                self.pending.popleft()
                self.health.inc("scans_without_pose")
                continue
            self.pending.popleft()
            if pose == TOO_OLD or isinstance(pose, str):
                self.health.inc("scans_too_old")
                continue
            t0 = time.perf_counter()  # wall time: the Clock may be a scaled sim clock
            marked = self.layer.update_scan(pose, self.mount, scan.angle, scan.range)
            ms = (time.perf_counter() - t0) * 1e3
            self.last_stamp = scan.stamp
            self.health.inc("updates")
            self.health.set("update_ms", round(ms, 3))
            self.health.set("update_ms_max", max(self.health.counters.get("update_ms_max", 0.0), round(ms, 3)))
            self.health.set("marked", marked)
            self.health.recover()

    async def _publish(self) -> None:
        rate = Rate(self.clock, self.config.costmap.publish_rate_hz)
        while True:
            await rate.wait()
            if self.last_stamp is None:
                continue
            grid = self.layer.to_grid()
            self.bus.publish("costmap/obstacles", grid_to_msg(grid, self.last_stamp, "obstacles"))
            self.health.inc("published")
            self.health.set("occupied_cells", int((grid.data == OCCUPIED).sum()))
