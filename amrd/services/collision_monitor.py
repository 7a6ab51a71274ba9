"""``collision_monitor``: the last stage before the wheels (Nav2's collision monitor).

Judges the newest ``cmd/vel/arbitrated`` (local-only) against the newest raw ``scan`` (laser
points in ``base_link`` through ``robot.laser``) with the robot's footprint (``robot.footprint``)
and the zones of ``amrd.safety.zones`` (stop, slow-down, approach); the command, scaled or
zeroed, goes out on ``cmd/vel/safe`` for the i2c_writer. It re-judges on every new command AND
on every new scan (a scan showing an obstacle in the stop zone zeroes the held command at once,
without waiting for the next command), and at ``check_rate_hz`` for the blind check: a scan that
ended more than ``max_scan_age_s`` ago, or none yet, is "blind" -> stop. The monitor trusts
nothing upstream (not the costmap, not the planner): only the raw scan.

A held command is re-sent only while it is younger than ``mcu.writer.command_timeout_s`` (after
that a silent arbiter becomes a stop here, as at the i2c_writer).

In ``mcu`` mode teleop reaches the MCU as keyboard keys (the signs of v and omega) and the MCU
drives its own keyboard duty cycles (``mcu.firmware.keyboard_*_dc_pct``, about 0.41 m/s forward on
the seed platform, not the arbiter's ``teleop_linear_mps``): such a command is judged at the
speed the MCU will drive (``amrd.control.controller.keyboard_velocity``), and since that speed
cannot be scaled, a slow-down or approach scale is a stop.

People walking at the robot (``collision_monitor.closing``, ``amrd.safety.closing``): each scan is
compared with one ``closing_baseline_s`` older in the wheel odometry's frame
(the ``omega_wheels`` frame of ``mcu/feedback``, integrated by ``amrd.slam.odometry.WheelOdometry``; without it the
commands sent are integrated instead), and the points closing in are judged also where they will
be after ``reaction_time_s`` plus the scan's age. The stop zone's reach follows the command's speed, floored at the
duty-cycle dead band's (``amrd.safety.zones.stop_reach_m``): the speed the wheels really run.
A slow-down or approach scale never puts the faster wheel under the dead band either: it is
floored there (``judge``'s ``floor_speed_mps``), since the duty-cycle conversion would speed a
slower command up to it anyway (the stop zone, whose reach counts with the dead band's speed,
stops what the slowest motion would reach).

State ``collision_monitor/state`` (CollisionState: clear / slowing / stopped, the zone, the
closest point) on every change and at ``state_rate_hz``; the same in health; a log line per
transition. A stop is ``enabled=False`` with the reason (in mcu mode the i2c_writer clears PRB).
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numpy as np

from ..control.controller import dead_band_speed_mps, keyboard_keys, keyboard_velocity
from ..messages.types import CollisionState, LaserScan, McuFeedback, VelocityCommand
from ..safety.closing import ClosingPoints
from ..safety.zones import Judgement, arc_poses, footprint_rect, judge, scan_to_base
from ..service import Service
from ..slam.odometry import OdometryError, WheelOdometry


class CollisionMonitorService(Service):
    kind = "collision_monitor"

    async def start(self) -> None:
        self.c = self.config.collision_monitor
        fp = self.config.robot.footprint
        self.footprint = footprint_rect(fp.front_m, fp.rear_m, fp.half_width_m)
        self.zones = self.c
        self.mount = self.config.robot.laser
        self.cmd_sub = self.bus.subscribe("cmd/vel/arbitrated", VelocityCommand, maxsize=4, local_only=True)
        self.scan_sub = self.bus.subscribe("scan", LaserScan, maxsize=1)
        self._points = np.zeros((0, 2))
        self._closing_pts = np.zeros((0, 2))   # predicted points of those closing in (base_link)
        self.floor_speed = dead_band_speed_mps(self.config.robot)
        self.closing = ClosingPoints(self.footprint, self.c) if self.c.closing else None
        robot = self.config.robot
        slam = self.config.slam  # the wheel odometry's gap and extrapolation limits are declared there
        self.odometry = WheelOdometry(robot.wheel_radius_m, robot.axle_length_m, max_gap_s=slam.odometry_max_gap_s,
                                      max_extrapolation_s=slam.odometry_max_extrapolation_s)
        self.odom_sub = self.bus.subscribe("mcu/feedback", McuFeedback, maxsize=256) if self.closing else None
        self._odom_segment: int | None = None
        # the commands sent, integrated: the robot's own motion when there is no wheel odometry
        self._dr_pose = (0.0, 0.0, 0.0)
        self._dr_at: float | None = None
        self._sent = (0.0, 0.0)
        self._scan_end = -math.inf      # clock time the newest scan's revolution ended
        self._lateness: collections.deque[tuple[float, float]] = collections.deque()  # (arrival, lateness) in the window
        self._late_s = 0.0              # the chain's lateness beyond reaction_latency_s, judged with
        self._cmd: VelocityCommand | None = None
        self._cmd_at = -math.inf
        self._last_out: tuple | None = None
        self._state = ""
        self._zone = ""
        self._last_state_at = -math.inf
        for key in ("judged", "published", "scans", "stops", "slowdowns", "blind", "closing_scans", "odom_errors"):
            self.health.set(key, 0)
        self.health.set("state", "stopped")
        self.health.set("zone", "blind")

    # --- inputs -------------------------------------------------------------------------------------
    def _on_scan(self, scan: LaserScan) -> None:
        self.health.inc("scans")
        if scan.frame_id != "laser":
            self.health.error(f"scan in frame {scan.frame_id!r} ignored: the monitor needs 'laser' (robot.laser mount)")
            return
        m = self.mount
        now = self.clock.now()
        self._points = scan_to_base(scan.angle, scan.range, m.x_m, m.y_m, m.theta_rad, scan.range_min, scan.range_max)
        end = scan.stamp + scan.scan_time
        self._scan_end = end
        self._note_lateness(now, now - end)
        if self.closing is not None:
            mid = scan.stamp + 0.5 * scan.scan_time
            pose, frame = self._own_pose(mid)
            if frame != self._odom_segment:
                self.closing.reset()  # another frame (wheel odometry came or went, a gap): start over
                self._odom_segment = frame
            self._closing_pts = self.closing.update(mid, self._points, pose, age_s=now - mid + self._late_s)
            if len(self._closing_pts):
                self.health.inc("closing_scans")
            self.health.set("closing_points", self.closing.closing)
        self._judge(self.clock.now(), new_input=False)

    def _note_lateness(self, now: float, lateness: float) -> None:
        """Keep the scans' lateness at arrival over ``latency_window_s``; ``_late_s`` is the worst
        of it beyond ``reaction_latency_s``, at most ``max_scan_age_s`` (a scan later than that is
        blind: the monitor stops the wheels itself)."""
        c = self.c
        q = self._lateness
        while q and q[-1][1] <= lateness:
            q.pop()  # a later one that is worse outlives it: keep the window's maxima only
        q.append((now, lateness))
        while q[0][0] < now - c.latency_window_s:
            q.popleft()
        self._late_s = min(c.max_scan_age_s, max(0.0, q[0][1] - c.reaction_latency_s))
        self.health.set("late_s", round(self._late_s, 3))

    def _own_pose(self, stamp: float) -> tuple[tuple[float, float, float], int]:
        """The robot's pose at ``stamp`` in a frame fixed to the ground, and that frame's number:
        the wheel odometry (frames 0, 1, ...), else the sent commands integrated (frame -1)."""
        got = self.odometry.pose_at(stamp)
        if got is not None:
            return got[1], got[0]
        self._advance_dead_reckoning(stamp)
        return self._dr_pose, -1

    def _advance_dead_reckoning(self, now: float) -> None:
        if self._dr_at is not None and now > self._dr_at:
            x, y, th = self._dr_pose
            (dx, dy, dth), = arc_poses(self._sent[0], self._sent[1], np.array([now - self._dr_at]))
            c, s = math.cos(th), math.sin(th)
            self._dr_pose = (x + c * dx - s * dy, y + s * dx + c * dy, th + dth)
        if self._dr_at is None or now > self._dr_at:
            self._dr_at = now

    def _on_cmd(self, cmd: VelocityCommand) -> None:
        self._cmd, self._cmd_at = cmd, self.clock.now()
        self._judge(self._cmd_at, new_input=True)

    # --- the judgement ------------------------------------------------------------------------------
    def _judge(self, now: float, new_input: bool) -> None:
        if self.bus.closed:
            return
        self.health.inc("judged")
        cmd = self._cmd
        if cmd is None:
            # nothing to pass on yet; the state still says what the monitor sees (or that it is blind)
            age = now - self._scan_end
            if age > self.c.max_scan_age_s:
                why = "no scan yet" if not math.isfinite(age) else f"scan is {age:.2f} s old (limit {self.c.max_scan_age_s} s)"
                self._report(now, Judgement("stopped", "blind", 0.0, (math.nan, math.nan), math.inf, math.inf, f"blind: {why}"))
            else:
                self._report(now, judge(self._points, self.footprint, 0.0, 0.0, self.zones))
            return
        if now - self._cmd_at > self.config.mcu.writer.command_timeout_s:
            out = VelocityCommand.halt(now, "no command from the arbiter", source=cmd.source, goal_id=cmd.goal_id)
            j = Judgement("stopped", "none", 0.0, (math.nan, math.nan), math.inf, math.inf, out.reason)
        else:
            age = now - self._scan_end
            if age > self.c.max_scan_age_s:
                why = "no scan yet" if not math.isfinite(age) else f"scan is {age:.2f} s old (limit {self.c.max_scan_age_s} s)"
                j = Judgement("stopped", "blind", 0.0, (math.nan, math.nan), math.inf, math.inf, f"blind: {why}")
            elif not cmd.enabled:
                j = judge(self._points, self.footprint, 0.0, 0.0, self.zones)
            elif self._keyboard_driven(cmd):
                # the MCU drives its own keyboard duty cycles for the signs of the command: judge
                # that motion; it cannot be slowed, so a slow-down is a stop
                v, w = keyboard_velocity(*keyboard_keys(cmd.v_mps, cmd.omega_radps), self.config.robot, self.config.mcu.firmware)
                j = judge(self._points, self.footprint, v, w, self.zones, closing=self._closing_pts,
                          floor_speed_mps=self.floor_speed, late_s=self._late_s)
                if 0.0 < j.scale < 1.0:
                    j = dataclasses.replace(j, state="stopped", scale=0.0,
                                            reason=f"{j.reason} (the MCU's keyboard speed {abs(v):.2f} m/s, {abs(w):.2f} rad/s cannot be slowed)")
            else:
                j = judge(self._points, self.footprint, cmd.v_mps, cmd.omega_radps, self.zones, closing=self._closing_pts,
                          floor_speed_mps=self.floor_speed, half_axle_m=0.5 * self.config.robot.axle_length_m,
                          late_s=self._late_s)
            if not cmd.enabled:
                out = VelocityCommand.halt(now, cmd.reason, source=cmd.source, goal_id=cmd.goal_id)
            elif j.scale <= 0.0:
                out = VelocityCommand.halt(now, f"collision monitor: {j.reason}", source=cmd.source, goal_id=cmd.goal_id)
            else:
                out = VelocityCommand(stamp=now, v_mps=cmd.v_mps * j.scale, omega_radps=cmd.omega_radps * j.scale,
                                      source=cmd.source, goal_id=cmd.goal_id, enabled=True, reason=j.reason or cmd.reason)
        key = (out.source, out.v_mps, out.omega_radps, out.enabled, out.reason)
        # every command goes on (the i2c_writer's timeout counts on it); a new scan or the timer
        # only when it changes what is sent
        if new_input or key != self._last_out:
            self._advance_dead_reckoning(now)
            self._sent = (out.v_mps, out.omega_radps) if out.enabled else (0.0, 0.0)
            self.bus.publish("cmd/vel/safe", out)
            self.health.inc("published")
            self._last_out = key
        self._report(now, j)

    def _keyboard_driven(self, cmd: VelocityCommand) -> bool:
        """mcu mode: teleop goes to the MCU as keyboard keys (the i2c_writer), not as a speed."""
        return self.config.mcu.control_mode == "mcu" and cmd.source in ("teleop", "wheels")

    def _report(self, now: float, j: Judgement) -> None:
        cmd = self._cmd
        changed = j.state != self._state or j.zone != self._zone
        if changed:
            if j.state == "stopped":
                self.health.inc("blind" if j.zone == "blind" else "stops")
            elif j.state == "slowing":
                self.health.inc("slowdowns")
            self.log.info("collision_monitor_state", state=j.state, zone=j.zone, was=self._state or "none",
                          reason=j.reason, closest_m=round(j.closest_distance_m, 3) if math.isfinite(j.closest_distance_m) else None)
            self._state, self._zone = j.state, j.zone
            self.health.set("state", j.state)
            self.health.set("zone", j.zone)
            if j.zone == "blind":
                self.health.degrade(j.reason)
            elif self.health.degraded_reason:
                self.health.recover()
        if changed or now - self._last_state_at >= 1.0 / self.c.state_rate_hz:
            self._last_state_at = now
            self.health.set("closest_distance_m", round(j.closest_distance_m, 3) if math.isfinite(j.closest_distance_m) else None)
            self.bus.publish("collision_monitor/state", CollisionState(
                stamp=now, state=j.state, zone=j.zone, closest_x_m=j.closest_xy[0], closest_y_m=j.closest_xy[1],
                closest_distance_m=j.closest_distance_m, scale=float(j.scale), time_to_collision_s=j.time_to_collision_s,
                reason=j.reason, source=cmd.source if cmd is not None else "", goal_id=int(cmd.goal_id or 0) if cmd is not None else 0))

    # --- lifecycle ----------------------------------------------------------------------------------
    async def _cmd_loop(self) -> None:
        async for cmd in self.cmd_sub:
            self._on_cmd(cmd)

    async def _odom_loop(self) -> None:
        assert self.odom_sub is not None
        async for fb in self.odom_sub:
            wheels = fb.frame("omega_wheels")
            if wheels is None:
                continue
            try:
                self.odometry.add(fb.stamp, wheels["omega_right"], wheels["omega_left"])
            except OdometryError as exc:
                self.health.inc("odom_errors")
                self.health.error(f"mcu/feedback omega_wheels: {exc}")

    async def _scan_loop(self) -> None:
        async for scan in self.scan_sub:
            self._on_scan(scan)

    async def run(self) -> None:
        self.spawn(self._cmd_loop())
        self.spawn(self._scan_loop())
        if self.odom_sub is not None:
            self.spawn(self._odom_loop())
        period = 1.0 / self.c.check_rate_hz
        await self.run_ticks(lambda now: self._judge(now, new_input=False), period)

    async def stop(self) -> None:
        if not hasattr(self, "cmd_sub") or self.bus.closed:
            return
        self.bus.publish("cmd/vel/safe", VelocityCommand.halt(self.clock.now(), "collision monitor stopped"))
