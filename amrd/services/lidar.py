"""``lidar``: runs the LiDAR driver that ``config.lidar.driver`` names (``amrd.drivers.lidar``;
the RPLIDAR by default) on ``config.lidar.port`` and publishes ``scan`` (LaserScan, laser frame,
counter-clockwise, valid points only, sorted by angle).

In simulation the sim world fills ``config.lidar.port`` with the emulator's pty path before the
services start (``ctx.extras["lidar_port"]``, when present, takes precedence). A driver instance
can also be handed in as ``ctx.extras["lidar_driver"]`` (tests).

Health counters: revolutions, points, bad_packets, good_packets, discarded_bytes,
short_revolutions, reconnects (sessions resumed after a loss), link_losses, open_failures, resets,
rate_hz, state, device model / firmware / hardware / serial, device health and code, scan mode.
The service is degraded while the device is missing, refuses the configured mode, or stays in
Error after the allowed RESETs (then it waits ``lidar.health_retry_s`` before trying again, so a
repaired sensor comes back without a daemon restart).
"""

from __future__ import annotations

import asyncio
import contextlib

from ..drivers.lidar import LidarDriver, LidarHealthError, LidarModeError, driver_class
from ..service import Service


class LidarService(Service):
    kind = "lidar"
    STOP_TIMEOUT_S = 1.0  # the driver's own shutdown gives the STOP/motor-off write 0.5 s

    async def start(self) -> None:
        cfg = self.config.lidar
        driver_cls = driver_class(cfg.driver)
        # compile (or load from the numba cache) the driver's kernels before READY, off the loop
        await asyncio.to_thread(driver_cls.warm_up)
        port = self.ctx.extras.get("lidar_port") or cfg.port
        if port != cfg.port:
            cfg = cfg.replaced(port=port)
        self.lidar_config = cfg
        self.driver: LidarDriver = self.ctx.extras.get("lidar_driver") or driver_cls(cfg, self.clock, log=self.log)
        self.health.set("port", cfg.port)
        self.health.set("scan_mode_wanted", cfg.scan_mode)
        self._sync()

    def _sync(self) -> None:
        for key, value in self.driver.status.counters().items():
            if key == "last_error":
                continue
            self.health.set(key, round(value, 3) if isinstance(value, float) else value)

    async def _watch(self) -> None:
        """Keep health current between scans: the driver reconnects on its own, silently."""
        while True:
            await self.clock.sleep(0.5)
            self._sync()
            st = self.driver.status
            if st.state in ("disconnected", "connecting") and st.last_error:
                self.health.degrade(f"lidar {st.state}: {st.last_error}")

    def _publish(self, scan) -> None:
        self.bus.publish("scan", scan)
        self._sync()
        if self.health.degraded_reason:
            self.health.recover()
            self.log.info("lidar_scanning", mode=self.driver.status.mode, model=self.driver.status.model)

    async def run(self) -> None:
        cfg = self.lidar_config
        watcher = asyncio.get_running_loop().create_task(self._watch(), name="lidar.health")
        try:
            while True:
                try:
                    # aclosing: a cancelled run() closes the generator now, so the driver's
                    # cleanup (STOP, motor off) runs before stop() returns, not at GC time
                    async with contextlib.aclosing(self.driver.scans()) as scans:
                        async for scan in scans:
                            self._publish(scan)
                    return  # the driver was closed
                except LidarModeError as exc:
                    # a configuration problem: retrying soon cannot help, but the unit may be swapped
                    self._report(f"scan mode unavailable: {exc}")
                    await self.clock.sleep(cfg.health_retry_s)
                except LidarHealthError as exc:
                    self._report(f"device unhealthy: {exc}")
                    await self.clock.sleep(cfg.health_retry_s)
        finally:
            watcher.cancel()

    def _report(self, reason: str) -> None:
        self._sync()
        self.health.error(reason)
        self.health.degrade(reason)
        self.log.error("lidar_unusable", reason=reason)

    async def stop(self) -> None:
        # run() has normally been cancelled already and its generator closed the port (STOP,
        # motor off); this covers a stop() without a run() and a driver given in ctx.extras.
        # asyncio.timeout, not wait_for: on Python 3.11 wait_for can swallow a cancellation
        # (see amrd.drivers.rplidar._within).
        driver = getattr(self, "driver", None)
        if driver is not None:
            try:
                async with asyncio.timeout(self.STOP_TIMEOUT_S):
                    await driver.close()
            except (TimeoutError, OSError) as exc:
                self.log.warning("lidar_close_failed", error=f"{type(exc).__name__}: {exc}")
