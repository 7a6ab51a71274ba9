"""``recorder``: the daemon's flight recorder (config ``recorder``): every message of
``recorder.topics`` into rotating MCAP files in ``recorder.folder`` (``amrd.record``: raw bus
payloads plus the ROS 2 views), a new file past ``rotate_size_mb`` or ``rotate_period_s``, the
oldest beyond ``max_files`` deleted. Below ``min_free_mb`` of free disk space, or after a write
error (a full disk), it stops writing, closes its file (readable) and is degraded with the reason;
it starts a new file when there is room again.

The event loop only moves payloads into a queue; decoding, the ROS 2 conversions and compression
run on the recording's own writer thread (``amrd.record.live``).

Health: state recording/paused, file, file_bytes, files_opened, files_deleted, messages,
skipped (while paused), write_errors, free_mb, drops (subscription overflows).
"""

from __future__ import annotations

import asyncio
import contextlib

from ..record.live import LiveStats, record_bus
from ..record.rotating import RotatingRecorder
from ..service import Service

_HEALTH_PERIOD_S = 1.0


class RecorderService(Service):
    kind = "recorder"

    async def start(self) -> None:
        cfg = self.config.recorder
        mount = self.config.robot.laser
        import amrd

        kwargs = {"compression": cfg.compression, "chunk_size_bytes": cfg.chunk_size_kib * 1024,
                  "chunk_period_s": cfg.chunk_period_s, "ros_views": cfg.ros_views,
                  "laser_mount": (mount.x_m, mount.y_m, mount.theta_rad),
                  "metadata": {"robot_id": self.config.robot_id, "key_prefix": self.config.bus.key_prefix,
                               "topics": " ".join(cfg.topics), "amrd_version": amrd.__version__}}
        self.sink = await asyncio.to_thread(
            RotatingRecorder, cfg.folder, prefix=cfg.file_prefix, rotate_size_bytes=int(cfg.rotate_size_mb * 1e6),
            rotate_period_s=cfg.rotate_period_s, max_files=cfg.max_files, min_free_bytes=int(cfg.min_free_mb * 1e6),
            disk_check_period_s=cfg.disk_check_period_s, recorder_kwargs=kwargs)
        if cfg.ros_views:
            from ..record import ros2

            await asyncio.to_thread(ros2.warm_up)  # seconds of imports, not on the loop
        self.stats = LiveStats()
        self._stop = asyncio.Event()

    async def run(self) -> None:
        cfg = self.config.recorder
        reporter = asyncio.ensure_future(self._report())
        try:
            await record_bus(self.bus, cfg.topics, self.sink, self._stop, stats=self.stats,
                             flush_period_s=cfg.chunk_period_s)
        finally:
            reporter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reporter
            await asyncio.to_thread(self.sink.close)
            self._publish_status()

    async def _report(self) -> None:
        while True:
            self._publish_status()
            await asyncio.sleep(_HEALTH_PERIOD_S)

    def _publish_status(self) -> None:
        st = self.sink.status()
        for key, value in st.items():
            if key != "reason":
                self.health.set(key, value)
        self.health.set("drops", self.stats.drops)
        if st["reason"]:
            if self.health.degraded_reason != st["reason"]:
                self.log.warning("recording stopped", reason=st["reason"])
            self.health.degrade(st["reason"])
        else:
            self.health.recover()

    async def stop(self) -> None:
        self._stop.set()
