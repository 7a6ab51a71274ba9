"""``controller``: path tracker + the seed's proportional controller (§5.4-5.6), with the safety stop.

Subscribes ``pose`` (Pose in ``map``, continuous), ``amcl/pose`` (its covariance) and ``path``.
Every ``1 / controller.rate_hz`` s:

1. A new ``path`` (goal_id or stamp differs from the current one) restarts the tracker; an empty
   path ends the goal as ``aborted`` (the planner's cancel, or a failed replan).
2. Trust: the pose must exist, be in ``map``, be younger than ``controller.stale_pose_s``, and the
   localization std devs (of the newest ``amcl/pose``, else of ``pose``) within
   ``controller.max_position_std_m`` / ``max_heading_std_rad``. A lost bus peer shows up here too:
   the pose stops arriving and turns stale within ``stale_pose_s``. Untrusted -> a stop
   at once (``VelocityCommand(enabled=False, reason)``), ``health.degrade(reason)``; driving resumes by
   itself when the pose is trusted again; after ``controller.abort_after_untrusted_s`` the goal fails.
3. Tracker -> ``tracker/target`` (TrackerTarget), and (v, omega) from the control law on
   ``cmd/vel/nav`` (VelocityCommand, ``path_stamp`` the stamp of the path it follows, so that the
   arbiter can refuse it once that path is withdrawn) for the arbiter; the i2c_writer turns it into duty cycles at
   the end of the chain. In "mcu" mode (``mcu.control_mode``) the i2c_writer sends pose, target
   and enable bits and the MCU runs the same ``amrd.control.controller`` code; the command is
   still published, so that the collision monitor can judge it. To stop an MCU-driven robot at once the target
   becomes the robot's own position marked final, which the i2c_writer turns into PRB = 0 (§5.5).
4. At the final point: state ``reached``, a stop (PRB -> 0). When the goal has a heading
   (``Path.goal_theta``) and the controller drives the wheels ("computer" mode), it first turns in
   place, omega = Kw * wrap(theta_goal - theta) within the limits, until the heading is within
   ``tracker.heading_tolerance_rad`` (the seed's MCU controller only drives to points, so in "mcu"
   mode the heading is not controlled).

``controller/status`` (TrackingStatus: the tracking state the navigator builds the goal's lifecycle
on) is published on every state change and at ``controller.status_rate_hz``.
While idle it sends a stop every 0.5 s, except while the navigator runs a recovery (``nav/status``
``recovering``: the navigator commands ``cmd/vel/nav`` itself then).
``stop()`` publishes a stop. Health: cycles, commands, stops, paths, state, trusted.
"""

from __future__ import annotations

import math

import numpy as np

from ..clock import Rate
from ..control import PathTracker, heading_error
from ..control.laws import LawInput, make_law, nearest_obstacle_distance, occupied_cells
from ..control.tracker import TrackerError
from ..control.trust import pose_distrust
from ..messages.types import NavStatus, OccupancyGridMsg, Path, Pose, TrackerTarget, TrackingStatus, VelocityCommand
from ..service import Service


class ControllerService(Service):
    kind = "controller"

    async def start(self) -> None:
        self.mode = self.config.mcu.control_mode
        self.tracker = PathTracker(self.config.tracker)
        self.law = make_law(self.config.controller, self.config.tracker)
        self.health.set("law", self.law.name)
        # the RPP law slows down near obstacles of the obstacle layer
        self.costmap_sub = self.bus.subscribe("costmap/obstacles", OccupancyGridMsg, maxsize=1) if self.law.name == "rpp" else None
        self._costmap_key: tuple | None = None
        self._obstacle_cells: np.ndarray | None = None
        self.pose_sub = self.bus.subscribe("pose", Pose, maxsize=1)
        self.amcl_sub = self.bus.subscribe("amcl/pose", Pose, maxsize=1)
        self.path_sub = self.bus.subscribe("path", Path, maxsize=8)
        # while the navigator runs a recovery it commands cmd/vel/nav itself: no idle stops then
        self.nav_status_sub = self.bus.subscribe("nav/status", NavStatus, maxsize=1, local_only=True)
        self.goal_id = 0
        self.state = "idle"
        self.reason = ""
        self._path_key: tuple[int, float] | None = None
        self._path_stamp = -math.inf
        self._untrusted_since: float | None = None
        self._distance_left = 0.0
        self._speed = 0.0
        self._last_status = -math.inf
        self._last_idle_stop = -math.inf
        self._goal_theta: float | None = None
        for key in ("cycles", "commands", "stops", "paths"):
            self.health.set(key, 0)
        self.health.set("state", self.state)
        self.health.set("mode", self.mode)

    # --- helpers ---------------------------------------------------------------------------------
    @property
    def _plan(self) -> float:
        """The stamp of the path the commands follow (``VelocityCommand.path_stamp``; 0: none yet)."""
        return self._path_stamp if math.isfinite(self._path_stamp) else 0.0

    def _publish_stop(self, reason: str) -> None:
        self.bus.publish("cmd/vel/nav", VelocityCommand.halt(self.clock.now(), reason, source="nav", goal_id=self.goal_id,
                                                             path_stamp=self._plan))
        self.health.inc("stops")
        self._speed = 0.0

    def _navigator_recovering(self) -> bool:
        nav = self.nav_status_sub.latest()
        return nav is not None and nav.state == "recovering"

    def _set_state(self, state: str, reason: str = "") -> None:
        changed = state != self.state or reason != self.reason
        self.state, self.reason = state, reason
        self.health.set("state", state)
        if changed:
            self.log.info("nav_state", goal_id=self.goal_id, state=state, reason=reason)
            self._publish_status()

    def _publish_status(self) -> None:
        self._last_status = self.clock.now()
        self.bus.publish("controller/status", TrackingStatus(stamp=self._last_status, goal_id=self.goal_id, state=self.state,
                                                             distance_left_m=float(self._distance_left), speed_mps=float(self._speed),
                                                             reason=self.reason))

    def trust(self, pose: Pose | None, now: float) -> str:
        """Why the pose cannot be driven on ('' when it can)."""
        c = self.config.controller
        if pose is None:
            return "no pose yet"
        amcl = self.amcl_sub.latest()
        cov = amcl.covariance if amcl is not None else pose.covariance
        return pose_distrust(pose.stamp, pose.frame_id, cov, now, stale_pose_s=c.stale_pose_s,
                             max_position_std_m=c.max_position_std_m, max_heading_std_rad=c.max_heading_std_rad)

    async def _take_paths(self) -> None:
        while self.path_sub.pending():
            msg = await self.path_sub.get(timeout=1.0)
            key = (msg.goal_id, msg.stamp)
            if key == self._path_key:
                continue  # the planner's periodic republication of the path we follow
            self._path_key = key
            self.health.inc("paths")
            if len(msg.points) == 0:
                if msg.goal_id == self.goal_id and msg.stamp >= self._path_stamp:
                    # the path is withdrawn: what the controller sends from now on (its stops)
                    # belongs to the withdrawal, and a path older than it is a withdrawn one
                    self._path_stamp = msg.stamp
                    if self.state == "active":
                        if not self._navigator_recovering():  # (the navigator's turn is on cmd/vel/nav already)
                            self._publish_stop("goal cancelled")
                        self.tracker.clear()
                        self._set_state("aborted", "goal cancelled or its path was dropped")
                continue
            if msg.frame_id != "map":
                self.health.error(f"path for goal {msg.goal_id} is in frame {msg.frame_id!r}, not 'map': ignored")
                continue
            if msg.stamp < self._path_stamp:
                continue  # older than the path we follow: it arrived late
            # (goal ids are not compared: a restarted planner counts from 1 again; a replanned path
            # of a goal already reached just ends again at once)
            try:
                self.tracker.set_path(msg.points)
                assert self.tracker.points is not None  # set_path() raised or set it
                self.law.reset(self.tracker.points)
            except TrackerError as exc:
                self.health.error(f"path for goal {msg.goal_id} unusable: {exc}")
                continue
            self.goal_id = msg.goal_id
            self._path_stamp = msg.stamp
            self._goal_theta = msg.goal_theta
            self._untrusted_since = None
            self._distance_left = float(sum(math.hypot(*(b - a)) for a, b in zip(msg.points[:-1], msg.points[1:])))
            self._set_state("active")

    # --- one control cycle -------------------------------------------------------------------------
    async def step(self) -> None:
        await self._take_paths()
        now = self.clock.now()
        self.health.inc("cycles")
        if self.bus.closed:
            return
        if self.state != "active":
            # keep the motors stopped while idle (the writer may have restarted since)
            if now - self._last_idle_stop >= 0.5 and not self._navigator_recovering():
                self._last_idle_stop = now
                self._publish_stop(f"no active goal ({self.state})")
            self._maybe_status(now)
            return
        pose = self.pose_sub.latest()
        why = self.trust(pose, now)
        if why:
            if self._untrusted_since is None:
                self._untrusted_since = now
                self.log.warning("pose_untrusted", goal_id=self.goal_id, reason=why)
            self.health.degrade(why)
            self.health.set("trusted", False)
            self._publish_stop(why)
            if self.mode == "mcu" and pose is not None:
                self.bus.publish("tracker/target", TrackerTarget(stamp=now, x=pose.x, y=pose.y, index=self.tracker.index,
                                                                 final=True, goal_id=self.goal_id))
            if now - self._untrusted_since > self.config.controller.abort_after_untrusted_s:
                self.tracker.clear()
                self._set_state("failed", f"pose untrusted for {now - self._untrusted_since:.1f} s: {why}")
            else:
                self._set_state("active", f"holding: {why}")
            self._maybe_status(now)
            return
        assert pose is not None  # trust() refuses a missing pose
        if self._untrusted_since is not None:
            self.log.info("pose_trusted_again", goal_id=self.goal_id, after_s=round(now - self._untrusted_since, 3))
            self._untrusted_since = None
        self.health.recover()
        self.health.set("trusted", True)
        out = self.tracker.update(pose.x, pose.y)
        if out is None:  # cleared meanwhile
            return
        self._distance_left = out.distance_left_m
        self.bus.publish("tracker/target", TrackerTarget(stamp=now, x=out.target[0], y=out.target[1], index=out.index,
                                                         final=out.final, goal_id=self.goal_id))
        c = self.config.controller
        if out.reached:
            turn = 0.0
            if self._goal_theta is not None and self.mode == "computer":
                err = heading_error(pose.theta, self._goal_theta)
                if abs(err) > self.config.tracker.heading_tolerance_rad:
                    turn = max(-c.max_angular_speed_radps, min(c.max_angular_speed_radps, c.kw * err))
            if turn == 0.0:
                self._publish_stop("goal reached")
                self._set_state("reached")
                return
            self._drive(now, 0.0, turn)
            self._set_state("active", "turning to the goal heading")
            self._maybe_status(now)
            return
        # in mcu mode the MCU computes the same command from the same code (seed_p); it is published
        # so that the collision monitor can judge it (and clear PRB when it must stop)
        cmd = self.law.command(LawInput(pose.xyt, out.target, out.distance_left_m, self._obstacle_distance(pose, now)))
        self._drive(now, cmd.v_mps, cmd.omega_radps)
        self._set_state("active")
        self._maybe_status(now)

    def _obstacle_distance(self, pose: Pose, now: float) -> float:
        """Distance from the robot to the nearest obstacle of a fresh obstacle layer (inf: none known)."""
        if self.costmap_sub is None:
            return math.inf
        msg = self.costmap_sub.latest()
        r = self.config.controller.rpp
        if msg is None or msg.frame_id != "map" or now - msg.stamp > r.max_costmap_age_s:
            return math.inf
        key = (msg.stamp, msg.origin_x, msg.origin_y)
        if key != self._costmap_key:
            self._costmap_key = key
            self._obstacle_cells = occupied_cells(msg.data, msg.resolution, (msg.origin_x, msg.origin_y, msg.origin_yaw),
                                                  r.obstacle_threshold)
        if self._obstacle_cells is None:
            return math.inf
        return nearest_obstacle_distance(self._obstacle_cells, pose.x, pose.y)

    def _drive(self, now: float, v: float, w: float) -> None:
        self.bus.publish("cmd/vel/nav", VelocityCommand(stamp=now, v_mps=float(v), omega_radps=float(w), source="nav",
                                                        goal_id=self.goal_id, enabled=True, path_stamp=self._plan))
        self.health.inc("commands")
        self._speed = v

    def _maybe_status(self, now: float) -> None:
        if now - self._last_status >= 1.0 / self.config.controller.status_rate_hz:
            self._publish_status()

    async def run(self) -> None:
        self._publish_status()
        rate = Rate(self.clock, self.config.controller.rate_hz)
        while True:
            await self.step()
            await rate.wait()

    async def stop(self) -> None:
        """Stop the wheels and abort an active goal (the bus scope undeclares the subscriptions)."""
        if not hasattr(self, "pose_sub") or self.bus.closed:
            return
        self._publish_stop("controller stopped")
        if self.state == "active":
            self._set_state("aborted", "controller stopped")
