"""``scan_matcher``: the hector-style matcher on the live ``scan`` topic (seed §4.1, §4.2).

Modes (``slam.mode``):

* ``odometry`` -- the seed's virtual odometry: every scan publishes ``odom`` (``Pose`` of
  base_link in frame ``odom``, with the pose's covariance accumulated over the matcher's
  increments, ``ScanMatcher.odom_covariance``: it grows along a direction the scan did not
  constrain); AMCL uses it as its motion input.
* ``mapping`` -- builds the map in frame ``map``: every scan publishes ``slam/pose``; the map is
  published on ``slam/map`` (``OccupancyGridMsg``, cropped to the known area) every
  ``slam.map_publish_period_s``; queryable ``map/save`` ``{"name": NAME}`` (mapping mode; refused with the reason in odometry mode) writes NAME.pgm +
  NAME.yaml under ``slam.map_dir`` (ROS map_server format) and replies ``{"ok": true, "yaml":
  path}`` or ``{"ok": false, "error": ...}``.

The numerics run in a worker thread (the kernels release the GIL), one scan at a time; when the
matcher falls behind, the bounded subscription drops the oldest scans and the drop is counted.
With wheel odometry (``slam.use_wheel_odometry``; by default on in mapping mode, off in odometry
mode) the matcher predicts each pose from the MCU's wheel speeds
(the ``omega_wheels`` frame of ``mcu/feedback``, integrated by ``amrd.slam.odometry.WheelOdometry`` with
``robot.wheel_radius_m`` / ``robot.axle_length_m``) instead of its constant-velocity model, and
de-skews the scan with them; a scan with no wheel speeds around its stamp (none yet, a gap in
the feedback, a stale feed) falls back on the motion model for that scan and is counted
(``odom_missing``); a feedback sample that cannot be used is counted (``odom_errors``). In mapping
mode the odometry's prediction weighs ``slam.mapping_odometry_prior_weight_translation`` in the
match (along a corridor the wheels are surer than a match against a map that moves with it).

With ``slam.loop_closure.enabled`` in mapping mode, every result also goes to a
``BackgroundLoopCloser`` (``amrd/slam/loopclosure.py``): key poses, submaps, loop search and
the pose graph on a thread of their own, so the scan path only queues; ``slam/pose`` is then
the matcher's pose moved by the newest correction of the graph, and ``slam/map`` and
``map/save`` use the map drawn from the optimised key poses once a loop has been closed.

Health: scans, match_ms (last), match_ms_max, lost_scans, lost_events, recoveries, map_updates,
state (tracking / lost), scan_errors, dropped, odom_samples, odom_missing, odom_errors,
odom_baselines, odom_error_pct, odom_hold_condition, odom_held_m (the last seven with wheel
odometry: how the matcher judges it, ``OdometryTrust``); degraded while lost or without scans.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import time

from ..maps import save_map
from ..maps.convert import grid_to_msg
from ..messages.queries import MapSaveReply, MapSaveRequest, Refusal
from ..messages.types import LaserScan, McuFeedback, Pose
from ..service import Service
from ..slam.loopclosure import BackgroundLoopCloser
from ..slam.matcher import LOST, ScanMatcher
from ..slam.odometry import OdometryError, WheelOdometry

_NO_SCAN_TIMEOUT_S = 2.0


class ScanMatcherService(Service):
    kind = "scan_matcher"

    async def start(self) -> None:
        cfg = self.config.slam
        self.mode = cfg.mode
        self.frame = "odom" if self.mode == "odometry" else "map"
        laser = self.config.robot.laser
        # the wheel odometry: on in mapping mode unless the config says otherwise, off in odometry mode
        self.use_wheel_odometry = cfg.use_wheel_odometry if cfg.use_wheel_odometry is not None else self.mode == "mapping"
        matcher_cfg = cfg
        if self.mode == "mapping" and self.use_wheel_odometry:
            matcher_cfg = cfg.replaced(odometry_prior_weight_translation=cfg.mapping_odometry_prior_weight_translation)
        self.matcher = ScanMatcher(matcher_cfg, laser_pose=(laser.x_m, laser.y_m, laser.theta_rad))
        # compile (or load from the cache) every kernel before READY, off the event loop
        await asyncio.to_thread(self.matcher.warm_up)
        self.loops: BackgroundLoopCloser | None = None
        if self.mode == "mapping" and cfg.loop_closure.enabled:
            self.loops = BackgroundLoopCloser(cfg, laser_pose=(laser.x_m, laser.y_m, laser.theta_rad))
            await asyncio.to_thread(self.loops.warm_up)
        self._lock = asyncio.Lock()  # one user of the matcher at a time: scans, map export, save
        for key in ("scans", "lost_scans", "lost_events", "recoveries", "map_updates", "scan_errors", "maps_published", "maps_saved"):
            self.health.set(key, 0)
        self.health.set("state", "tracking")
        self.health.set("mode", self.mode)
        self.health.set("match_ms", 0.0)
        self.health.set("match_ms_max", 0.0)
        self.sub = self.bus.subscribe("scan", LaserScan, maxsize=2)
        # map/save is served in both modes, so that in odometry mode the operator hears why
        # there is nothing to save instead of "nobody serves map/save"
        self._queryables = [self.bus.declare_queryable("map/save", self._on_save, request=MapSaveRequest)]
        self._next_map_publish = self.clock.now() + cfg.map_publish_period_s
        self.odometry: WheelOdometry | None = None
        self.odom_sub = None
        self._odom_segment: int | None = None
        if self.use_wheel_odometry:
            robot = self.config.robot
            self.odometry = WheelOdometry(robot.wheel_radius_m, robot.axle_length_m, max_gap_s=cfg.odometry_max_gap_s,
                                          max_extrapolation_s=cfg.odometry_max_extrapolation_s)
            # drained before each scan: 50 Hz feedback, so this holds seconds of it
            self.odom_sub = self.bus.subscribe("mcu/feedback", McuFeedback, maxsize=256)
            for key in ("odom_samples", "odom_missing", "odom_errors"):
                self.health.set(key, 0)

    async def run(self) -> None:
        while True:
            try:
                msg = await self.sub.get(timeout=_NO_SCAN_TIMEOUT_S)
            except TimeoutError:
                self.health.degrade("no scans received")
                await self._maybe_publish_map()
                continue
            await self._handle(msg)
            await self._maybe_publish_map()

    async def _handle(self, msg: LaserScan) -> None:
        if msg.frame_id != "laser":
            self.health.inc("scan_errors")
            self.health.error(f"scan in frame {msg.frame_id!r}, expected 'laser'")
            return
        odom = await self._odom_at(msg.stamp)
        async with self._lock:
            t0 = time.perf_counter()  # wall time: the bus clock may be a scaled sim clock
            try:
                res = await asyncio.to_thread(self.matcher.process, msg.stamp, msg.range, msg.angle, msg.time_offset,
                                              odom)
            except ValueError as exc:  # e.g. a stamp older than the previous scan
                self.health.inc("scan_errors")
                self.health.error(f"scan at {msg.stamp}: {exc}")
                return
            ms = (time.perf_counter() - t0) * 1e3
        m = self.matcher
        self.health.inc("scans")
        self.health.set("match_ms", round(ms, 3))
        self.health.set("match_ms_max", max(self.health.counters.get("match_ms_max", 0.0), round(ms, 3)))
        self.health.set("lost_scans", m.lost_scans)
        self.health.set("lost_events", m.lost_events)
        self.health.set("recoveries", m.recoveries)
        self.health.set("map_updates", m.map_updates)
        self.health.set("dropped", self.sub.drops)
        trust = m.odometry_trust
        if self.odometry is not None and trust is not None:
            # how the wheel odometry is judged: baselines learned, its error per metre, the
            # condition below which it holds a weak direction, and the stretch it holds now
            self.health.set("odom_baselines", trust.samples)
            self.health.set("odom_error_pct", round(100.0 * math.sqrt(2.0 * trust.var_per_m2), 2))
            self.health.set("odom_hold_condition", round(m.degenerate_condition_used, 3))
            self.health.set("odom_held_m", round(m.held_m, 2))
        lost = res.status == LOST
        self.health.set("state", "lost" if lost else "tracking")
        if lost:
            self.health.degrade("scan matcher lost track: pose is the motion prediction")
        else:
            self.health.recover()
        x, y, th = res.pose
        if self.loops is not None:
            self.loops.submit(msg.stamp, res.pose, res.covariance, m.points, res.status)  # copies; never waits
            x, y, th = self.loops.correct(res.pose)
            for key, value in self.loops.figures().items():
                self.health.set(key, value)
            if self.loops.errors:
                self.health.error(f"loop closure: {self.loops.last_error}")
        # odometry: the pose's covariance accumulated over the increments (REP 105's odom; AMCL's
        # motion model reads a step's from two of them); mapping: the match's own, in map
        cov = m.odom_covariance if self.mode == "odometry" else res.covariance
        pose = Pose(stamp=float(msg.stamp), frame_id=self.frame, child_frame_id="base_link", x=float(x), y=float(y),
                    theta=float(th), covariance=cov)
        self.bus.publish("odom" if self.mode == "odometry" else "slam/pose", pose)

    async def _odom_at(self, stamp: float) -> tuple[float, float, float] | None:
        """The wheel-odometry pose at a scan's stamp (after taking in every wheel-speed sample
        received so far), or None: no wheel odometry configured, none around this stamp, or a
        new segment (a gap in the feedback: the increment from the previous scan is unknown, and
        None makes the matcher forget its previous odometry pose)."""
        odo, sub = self.odometry, self.odom_sub
        if odo is None or sub is None:
            return None
        while sub.pending():
            fb = await sub.get(timeout=0.0)
            wheels = fb.frame("omega_wheels")
            if wheels is None:
                continue
            try:
                odo.add(fb.stamp, wheels["omega_right"], wheels["omega_left"])
            except OdometryError as exc:
                self.health.inc("odom_errors")
                self.health.error(f"mcu/feedback omega_wheels: {exc}")
                continue
            self.health.inc("odom_samples")
        got = odo.pose_at(float(stamp))
        if got is None:
            self.health.inc("odom_missing")
            self._odom_segment = None
            return None
        segment, pose = got
        if segment != self._odom_segment:
            self._odom_segment = segment
            if self.matcher.last_odom is not None:
                self.health.inc("odom_missing")
                return None
        return pose

    async def _maybe_publish_map(self) -> None:
        if self.mode != "mapping" or self.clock.now() < self._next_map_publish:
            return
        self._next_map_publish = self.clock.now() + self.config.slam.map_publish_period_s
        if self.matcher.map.updates == 0:
            return
        grid = await self._current_map()
        self.bus.publish("slam/map", grid_to_msg(grid, self.clock.now(), "slam"))
        self.health.inc("maps_published")

    async def _current_map(self):
        """The map drawn from the loop closure's optimised key poses when there is one, else
        the matcher's own."""
        if self.loops is not None:
            grid = self.loops.grid()  # the newest snapshot: never waits for the loop closure's thread
            if grid is not None:
                return grid
        async with self._lock:
            return await asyncio.to_thread(self.matcher.map.to_occupancy_grid)

    async def _on_save(self, request: MapSaveRequest) -> MapSaveReply | Refusal:
        if self.mode != "mapping":
            return Refusal(error=f"the scan matcher is not in mapping mode (slam.mode: {self.mode}): "
                                 "it keeps no map to save; run with slam.mode: mapping to build one", reason="not_mapping")
        name = request.name
        if self.matcher.map.updates == 0:
            return Refusal(error="no map yet: no scan has been inserted", reason="no_map")
        path = os.path.join(self.config.slam.map_dir, name)
        if self.loops is not None:
            # the loops found since the last optimisation go into the saved map (a tour that
            # ends where it began closes its last loop in its last metres)
            if not await asyncio.to_thread(self.loops.flush):
                self.health.error("map/save: the loop closure did not finish in time; saving its last map")
        grid = await self._current_map()
        try:
            yaml_path = await asyncio.to_thread(save_map, grid, path)
        except (OSError, ValueError) as exc:
            self.health.error(f"map/save {name}: {exc}")
            return Refusal(error=f"cannot write {path}: {exc}", reason="write_failed")
        self.health.inc("maps_saved")
        self.log.info("map_saved", yaml=yaml_path, width=grid.width, height=grid.height)
        ox, oy, oyaw = (float(v) if math.isfinite(v) else 0.0 for v in grid.origin)
        return MapSaveReply(yaml=os.path.abspath(yaml_path), width=grid.width, height=grid.height,
                            resolution=float(grid.resolution), origin=(ox, oy, oyaw))

    async def stop(self) -> None:
        loops = getattr(self, "loops", None)
        if loops is not None:
            await asyncio.to_thread(loops.close)
        for handle in (*getattr(self, "_queryables", []), getattr(self, "sub", None)):
            if handle is not None:
                with contextlib.suppress(Exception):  # the bus may already be closed
                    handle.close()
