"""``amcl``: localization on the known map, correcting the scan-matcher odometry (seed §4.3).

Subscribes ``map`` (OccupancyGridMsg, rebuilds the likelihood field when the map changes),
``odom`` (Pose of base_link in ``odom``, from the scan matcher used as virtual odometry) and
``scan`` (LaserScan in the laser frame). Each scan is paired with the odometry pose of its stamp
(interpolated; a scan newer than the newest odometry waits for the next one). A filter update
publishes ``amcl/pose`` (frame map, 3x3 covariance) and ``tf/map_odom`` (map -> odom, so that
compose(map_odom, odom) is the AMCL pose); every odometry message publishes the continuous
``pose`` = compose(latest map_odom, odom); every ``particles_publish_every`` updates a decimated
``amcl/particles``. The filter step runs in a worker thread (numba kernels release the GIL), so
a seconds-long dense global update never stalls the daemon's event loop.

Queryables: ``amcl/initial_pose`` ``{"x", "y", "theta", "cov"?}`` (cov 3x3 nested or 9 flat;
default from ``amcl.initial_pose``) and ``amcl/global_localization`` ``{}``; both reply
``{"ok": true}`` or ``{"ok": false, "error": ...}``.

Health: updates, particles, n_eff, beams_skipped (beam skipping), readings_short, odom_jumps (odometry
increments faster than the robot can move, taken as jumps of the virtual odometry), jumps_held /
jumps_taken / jumps_dismissed (the heaviest cluster away from the tracked pose: kept to the tracked
one, moved, or dismissed against a tracked pose that still fits the scan;
each logged as ``amcl_jump`` with what the filter saw), relocalizations (a tracked pose that itself
failed the scans, a kidnapped robot, relocalized globally; logged as ``amcl_jump`` ``relocalized``), w_slow, w_fast, p_random, update_ms,
localized, scans,
odom, odom_before_estimate (no ``pose`` published before the first estimate), scans_too_old,
scans_replaced, maps, field_build_ms. Degraded while not localized.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np

from ..amcl import TOO_OLD, WAIT, Amcl, AmclError, OdomBuffer, UpdateResult, warm_up
from ..maps.convert import msg_to_grid
from ..maps.grid import OccupancyGrid
from ..messages.base import DecodeError
from ..messages.queries import Done, GlobalLocalizationRequest, InitialPoseRequest, MapReply, MapRequest, Refusal
from ..messages.types import LaserScan, OccupancyGridMsg, ParticleCloud, Pose, Transform
from ..service import Service

_MAP_QUERY_PERIOD_S = 1.0


def _same_map(a: OccupancyGrid | None, b: OccupancyGrid) -> bool:
    return (a is not None and a.shape == b.shape and a.resolution == b.resolution
            and a.origin == b.origin and np.array_equal(a.data, b.data))


class AmclService(Service):
    kind = "amcl"

    async def start(self) -> None:
        cfg = self.config.amcl
        mount = self.config.robot.laser
        t0 = time.perf_counter()
        await asyncio.to_thread(warm_up)
        self.health.set("warm_up_ms", round(1e3 * (time.perf_counter() - t0), 1))
        robot = self.config.robot
        self.amcl = Amcl(cfg, (mount.x_m, mount.y_m, mount.theta_rad), seed=cfg.seed,
                         max_speed=(robot.max_linear_speed_mps, robot.max_angular_speed_radps))
        ip = cfg.initial_pose
        self.default_cov = np.diag([ip.sigma_xy_m ** 2, ip.sigma_xy_m ** 2, ip.sigma_theta_rad ** 2])
        self.odom = OdomBuffer()
        self.grid: OccupancyGrid | None = None
        self.pending_scan: LaserScan | None = None
        self.last_cov = np.zeros((3, 3))
        self._map_event = asyncio.Event()
        # the map arrives by two paths (subscription and query) at about the same moment: one
        # build at a time, and a map already built (or being built) is not built again
        self._map_lock = asyncio.Lock()
        # the filter runs in a worker thread (its kernels release the GIL: a dense global update
        # of a large floor takes seconds and must not stall the daemon's loop); the lock keeps
        # the queryables and map changes from touching the particles meanwhile
        self._filter_lock = asyncio.Lock()
        self._wake = asyncio.Event()
        self.map_sub = self.bus.subscribe("map", OccupancyGridMsg, maxsize=1)
        self.odom_sub = self.bus.subscribe("odom", Pose, maxsize=64)
        self.scan_sub = self.bus.subscribe("scan", LaserScan, maxsize=2)
        # the daemon's bus scope undeclares these (and the subscriptions) when the service stops
        self.bus.declare_queryable("amcl/initial_pose", self._on_initial_pose, request=InitialPoseRequest)
        self.bus.declare_queryable("amcl/global_localization", self._on_global_localization, request=GlobalLocalizationRequest)
        for key in ("updates", "scans", "odom", "scans_too_old", "scans_replaced", "maps", "particles"):
            self.health.set(key, 0)
        self.health.set("localized", False)
        self.health.degrade("no map yet")

    async def run(self) -> None:
        await asyncio.gather(self._map_loop(), self._map_query_loop(), self._odom_loop(), self._scan_loop(),
                             self._filter_loop())

    # --- map ----------------------------------------------------------------------------------
    async def _map_loop(self) -> None:
        async for msg in self.map_sub:
            await self._use_map(msg)

    async def _map_query_loop(self) -> None:
        """The map server published before we subscribed: ask its ``map`` queryable until a map
        arrives by either path (the reply carries the encoded message under ``map``)."""
        while not self._map_event.is_set():
            try:
                reply = await self.bus.query("map", MapRequest(), timeout=_MAP_QUERY_PERIOD_S)
                if reply.get("ok"):
                    await self._use_map(OccupancyGridMsg.decode(MapReply.from_wire(reply).map))
            except (TimeoutError, DecodeError) as exc:
                self.health.error(f"map query: {exc}")
            except Exception as exc:  # nobody serves "map" yet, a BusError: keep listening
                self.health.set("map_query", str(exc)[:120])
            if not self._map_event.is_set():
                try:
                    async with asyncio.timeout(_MAP_QUERY_PERIOD_S):  # not wait_for (gh-86296)
                        await self._map_event.wait()
                except TimeoutError:
                    pass

    async def _use_map(self, msg: OccupancyGridMsg) -> None:
        try:
            grid = msg_to_grid(msg)
        except ValueError as exc:
            self.health.error(f"map: {exc}")
            return
        async with self._map_lock:
            if _same_map(self.grid, grid):
                self.health.inc("maps_unchanged")
                return
            t0 = time.perf_counter()
            field = await asyncio.to_thread(self.amcl.build_field, grid)  # nogil kernel, loop stays live
            async with self._filter_lock:
                self.amcl.field_build_s = time.perf_counter() - t0
                self.amcl.set_map(grid, field)
            self.grid = grid
        self._map_event.set()
        self.health.inc("maps")
        self.health.set("map", msg.name or f"{grid.width}x{grid.height}@{grid.resolution}")
        self.health.set("field_build_ms", round(1e3 * self.amcl.field_build_s, 1))
        self.health.set("particles", self.amcl.pf.n if self.amcl.pf else 0)
        self.log.info("amcl_map", cells=grid.width * grid.height, field_build_ms=round(1e3 * self.amcl.field_build_s, 1))
        self.health.degrade("not localized yet")
        self._try_pending_scan()

    # --- odometry and scans ---------------------------------------------------------------------
    async def _odom_loop(self) -> None:
        async for msg in self.odom_sub:
            self.health.inc("odom")
            if msg.frame_id != "odom":
                self.health.error(f"odom: frame_id {msg.frame_id!r}, expected 'odom'")
                continue
            try:
                added = self.odom.add(msg.stamp, msg.xyt, msg.covariance)
            except ValueError as exc:
                self.health.error(f"odom: {exc}")
                continue
            if not added:
                self.health.inc("odom_out_of_order")
                continue
            if not self.amcl.has_estimate:
                # no estimate yet (no map, or no scan weighed on it): the correction is still the
                # identity, and the odometry pose published as a pose in map would put the robot
                # at the odometry origin with a zero covariance, which a planner would trust
                self.health.inc("odom_before_estimate")
                self._try_pending_scan()
                continue
            x, y, th = self.amcl.pose_in_map(msg.xyt)
            self.bus.publish("pose", Pose(stamp=msg.stamp, frame_id="map", child_frame_id="base_link",
                                          x=x, y=y, theta=th, covariance=self.last_cov))
            self._try_pending_scan()

    async def _scan_loop(self) -> None:
        async for msg in self.scan_sub:
            self.health.inc("scans")
            if msg.frame_id != "laser":
                self.health.error(f"scan: frame_id {msg.frame_id!r}, expected 'laser'")
                continue
            if self.pending_scan is not None:
                self.health.inc("scans_replaced")  # a newer scan arrived before odometry for the old one
            self.pending_scan = msg
            self._try_pending_scan()

    def _try_pending_scan(self) -> None:
        self._wake.set()

    def _take_pending(self) -> tuple[tuple[float, float, float], np.ndarray | None, LaserScan] | None:
        """The pending scan with the odometry pose of its stamp and its accumulated covariance,
        or None (none yet / must wait)."""
        scan = self.pending_scan
        if scan is None or self.amcl.pf is None:
            return None
        odom = self.odom.lookup(scan.stamp)
        if odom == WAIT:
            return None
        self.pending_scan = None
        if odom == TOO_OLD:
            self.health.inc("scans_too_old")
            return None
        return odom, self.odom.covariance_at(scan.stamp), scan  # type: ignore[return-value]

    async def _filter_loop(self) -> None:
        while True:
            await self._wake.wait()
            self._wake.clear()
            while (job := self._take_pending()) is not None:
                odom, odom_cov, scan = job
                point_poses = None
                if self.config.amcl.laser_deskew and scan.time_offset.size and np.any(scan.time_offset != 0.0):
                    point_poses = self.odom.relative_poses(scan.stamp, scan.stamp + scan.time_offset.astype(np.float64))
                    self.health.inc("scans_deskewed" if point_poses is not None else "scans_not_deskewed")
                async with self._filter_lock:
                    try:
                        result = await asyncio.to_thread(self.amcl.update, odom, scan.range, scan.angle, point_poses,
                                                         scan.stamp, odom_cov)
                    except AmclError as exc:
                        self.health.error(f"scan: {exc}")
                        continue
                    if result is not None:
                        self._publish(scan.stamp, result)

    def _publish(self, stamp: float, r: UpdateResult) -> None:
        self.last_cov = np.ascontiguousarray(r.covariance, dtype=np.float64)
        x, y, th = r.pose
        self.bus.publish("amcl/pose", Pose(stamp=stamp, frame_id="map", child_frame_id="base_link",
                                           x=x, y=y, theta=th, covariance=self.last_cov))
        mx, my, mth = r.map_odom
        self.bus.publish("tf/map_odom", Transform(stamp=stamp, parent="map", child="odom", x=mx, y=my, theta=mth))
        cfg = self.config.amcl
        if self.amcl.updates % cfg.particles_publish_every == 0:
            poses, weights = self.amcl.pf.particles()  # type: ignore[union-attr]
            idx = np.linspace(0, poses.shape[0] - 1, min(poses.shape[0], cfg.particles_publish_max)).astype(np.int64)
            self.bus.publish("amcl/particles", ParticleCloud(
                stamp=stamp, frame_id="map", poses=poses[idx].astype(np.float32),
                weights=weights[idx].astype(np.float32)))
        h = self.health
        h.inc("updates")
        h.set("particles", r.particles)
        h.set("n_eff", round(r.n_eff, 1))
        h.set("beams_skipped", r.beams_skipped)
        h.set("w_slow", r.w_slow)
        h.set("w_fast", r.w_fast)
        h.set("p_random", round(r.p_random, 4))
        h.set("update_ms", round(1e3 * r.duration_s, 3))
        h.set("clusters", r.clusters)
        h.set("beams", r.beams)
        h.set("readings_short", r.readings_short)
        h.set("odom_jumps", self.amcl.odom_jumps)
        h.set("jumps_held", self.amcl.jumps_held)
        h.set("jumps_taken", self.amcl.jumps_taken)
        h.set("jumps_dismissed", self.amcl.jumps_dismissed)
        h.set("relocalizations", self.amcl.relocalizations)
        if r.jump:
            # what the filter saw when its heaviest cluster left the tracked pose: the evidence
            # to judge a relocation by (or a look-alike place it refused to move to)
            self.log.warning("amcl_jump", outcome=r.jump, distance_m=round(r.jump_m, 2),
                             cluster_weight=round(r.jump_weight, 3), x=round(x, 3), y=round(y, 3),
                             theta=round(th, 3), std_xy_m=round(float(np.sqrt(max(r.covariance[0, 0], r.covariance[1, 1], 0.0))), 3),
                             n_eff=round(r.n_eff, 1), particles=r.particles,
                             clusters=r.clusters, p_random=round(r.p_random, 4), beams=r.beams,
                             readings_short=r.readings_short, w_slow=r.w_slow, w_fast=r.w_fast,
                             tracked_loss_per_beam=round(r.tracked_loss, 3))
        h.set("localized", r.localized)
        if r.localized:
            h.recover()
        else:
            h.degrade("not localized (covariance above the threshold)")

    # --- queryables -----------------------------------------------------------------------------
    async def _on_initial_pose(self, request: InitialPoseRequest) -> Done | Refusal:
        pose = (request.x, request.y, request.theta)
        cov = self.default_cov if request.cov is None else np.array(request.cov, dtype=np.float64).reshape(3, 3)
        try:
            async with self._filter_lock:
                self.amcl.set_initial_pose(pose, cov)
        except AmclError as exc:
            return Refusal(error=str(exc), reason="amcl_error")
        self.health.inc("initial_poses")
        self.log.info("amcl_initial_pose", x=pose[0], y=pose[1], theta=pose[2])
        return Done()

    async def _on_global_localization(self, request: GlobalLocalizationRequest) -> Done | Refusal:
        try:
            async with self._filter_lock:
                self.amcl.global_localization()
        except AmclError as exc:
            return Refusal(error=str(exc), reason="amcl_error")
        self.health.inc("global_localizations")
        self.log.info("amcl_global_localization", particles=self.amcl.pf.n if self.amcl.pf else 0)
        return Done()
