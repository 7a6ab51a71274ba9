"""``viewer``: the Foxglove bridge (``amrd.record.viewer.FoxgloveBridge``) inside the daemon, on
its bus, serving ``viewer.host:viewer.port``. The conversions run on the daemon's loop while a
viewer is subscribed (none otherwise); ``amrd view`` runs the same bridge in its own process.

Health: sent (messages to viewers), skipped (no viewer on the channel), errors, port.
"""

from __future__ import annotations

import asyncio
import contextlib

from ..service import Service


class ViewerService(Service):
    kind = "viewer"

    async def start(self) -> None:
        from ..record.viewer import FoxgloveBridge

        cfg = self.config.viewer
        fp, laser = self.config.robot.footprint, self.config.robot.laser
        self.bridge = FoxgloveBridge(self.bus, host=cfg.host, port=cfg.port,
                                     footprint=(fp.front_m, fp.rear_m, fp.half_width_m),
                                     laser_mount=(laser.x_m, laser.y_m, laser.theta_rad),
                                     name=f"amrd {self.config.robot_id}", message_backlog_size=cfg.message_backlog_messages)
        self.health.set("port", self.bridge.port)
        self._stop = asyncio.Event()

    async def run(self) -> None:
        reporter = asyncio.ensure_future(self._report())
        try:
            await self.bridge.run(self._stop)
        finally:
            reporter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reporter

    async def _report(self) -> None:
        while True:
            self.health.set("sent", sum(self.bridge.sent.values()))
            self.health.set("skipped", self.bridge.skipped)
            self.health.set("errors", self.bridge.errors)
            if self.bridge.last_error:
                self.health.error(self.bridge.last_error)
                self.bridge.last_error = ""
            await asyncio.sleep(1.0)

    async def stop(self) -> None:
        self._stop.set()
        bridge = getattr(self, "bridge", None)
        if bridge is not None:
            bridge.close()
