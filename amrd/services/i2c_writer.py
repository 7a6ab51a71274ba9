"""``i2c_writer``: everything the computer sends to the MCU over I2C (seed §3.1, §3.3-3.4, §5.5).

* Localization (topic ``pose``) at ``mcu.writer.localization_rate_hz``, after the §3.3 tuning
  ramp that walks the MCU's outlier filter from its held value (zero at power-up) to the pose.
  Lock is verified on the UART echo (the ``loc_*`` frames of ``mcu/feedback``): an echo matching any pose sent in
  the last ``echo_window_s`` (the MCU may lag seconds behind) is "locked"; no match for
  ``lock_timeout_s`` means the filter lost the robot, and the ramp runs again from the echoed
  value. A pose jump too large for the filter (a relocalization) is ramped to directly.
* Path point (``tracker/target``), enable bits and keyboard commands (teleop, above) are
  resent every ``ack_timeout_s`` until the UART feedback echoes the sent value, at most
  ``max_retries`` times (§3.4). Each keyboard send is ``keyboard_repeats`` writes back to back
  (the MCU acts on a keyboard command only when it is repeated, see ``amrd.protocol.mcu_logic``). LRB = the localization ramp has completed and the newest pose is
  younger than ``stale_pose_s`` (the seed's MCU kept steering on a frozen pose); PRB = a target arrived
  within ``target_timeout_s``, its echo matched, and it is not the final point already reached
  (§5.5: PRB drops at the end of the path).
* Input: ``cmd/vel/safe`` (VelocityCommand from the collision monitor, subscribed local-only: no
  other session can drive the wheels). "computer" control mode: (v, omega) -> wheel speeds ->
  duty cycles (``duty_cycles_for``: eq. 5.8, 5.10, the dead band, the controller's speed limit),
  written as they arrive, and published on ``cmd/wheels`` as what was written; a stop (zero duty
  cycles) ``stop_repeats`` times back to back, so the MCU's duty-cycle outlier filter takes it at
  once. No ``cmd/vel/safe`` for ``command_timeout_s`` -> zero duty cycles (again every
  ``command_timeout_s`` while silent). "mcu" mode: PRB is set only while the newest
  ``cmd/vel/safe`` is a fresh enabled nav command (the collision monitor's stop clears it, the way
  clear sets it again); teleop goes out as the MCU's keyboard message (the signs of v and omega).
* ``stop()`` writes zero duty cycles and cleared enable bits, and resends them until echoed or
  ``stop_timeout_s`` passes.

A corrupted write can land on the keyboard data address with legal bytes and start a second of
motion nobody asked for; when the ``drive`` echo shows keyboard motion that no recent
teleop command explains, the writer cancels it with a (0, 0) command.

Health: sent, resent, acked, given_up, rearmed (acknowledged channels), spurious_keyboard,
loc_sent, ramps, ramp_steps, relocks, dc_sent, i2c_errors, locked (bool).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
from typing import Any

from ..control.controller import ControlError, duty_cycles, keyboard_keys, wheel_speeds
from ..drivers.i2c import I2CBus, I2CError, make_i2c_bus
from ..geometry import wrap_angle
from ..messages.types import McuFeedback, Pose, TrackerTarget, VelocityCommand, WheelCommand
from ..protocol.fixedpoint import FixedPointError
from ..protocol.i2c_delivery import AckedValue, LocalizationLock, drive_echo_matches, uart_echo_of
from ..protocol.i2c_messages import I2CCodec
from ..service import Service

FEEDBACK_NAMES = ("loc_x", "loc_y", "loc_theta", "path_x", "path_y", "drive", "enable", "dc_right", "dc_left")


class I2CWriterService(Service):
    kind = "i2c_writer"

    async def start(self) -> None:
        m = self.config.mcu
        self.mode = m.control_mode
        self.w = m.writer
        self.codec = I2CCodec(m.i2c.encoding)
        self.address = m.i2c.address
        self.i2c: I2CBus = make_i2c_bus(self.config, self.ctx.extras)
        self._owns_bus = m.i2c.backend != "sim"
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="i2c") if self.i2c.blocking else None
        for key in ("sent", "resent", "acked", "given_up", "rearmed", "spurious_keyboard", "wrong_frame", "loc_sent", "ramps", "ramp_steps", "relocks", "dc_sent", "i2c_errors", "command_timeouts"):
            self.health.set(key, 0)
        self.health.set("locked", False)
        cnt = self.health.inc
        self.path_ack = AckedValue("path", self.w.ack_timeout_s, self.w.max_retries, cnt)
        self.enable_ack = AckedValue("enable", self.w.ack_timeout_s, self.w.max_retries, cnt)
        # a keyboard motion ends by itself after its second: its echo stops matching, by design
        self.keyboard_ack = AckedValue("keyboard", self.w.ack_timeout_s, self.w.max_retries, cnt, rearm=False)
        self.enable_ack.set((0, 0))  # the MCU powers up with both bits cleared; make sure it agrees
        self.pose_sub = self.bus.subscribe("pose", Pose, maxsize=1)
        self.target_sub = self.bus.subscribe("tracker/target", TrackerTarget, maxsize=1)
        # the end of the command chain: only this process's collision monitor may drive the wheels
        self.safe_sub = self.bus.subscribe("cmd/vel/safe", VelocityCommand, maxsize=2, local_only=True)
        self.fb_sub = self.bus.subscribe("mcu/feedback", McuFeedback, maxsize=8)
        # the newest feedback message that held each frame the writer checks, by frame name
        self.echo: dict[str, McuFeedback] = {}
        o = self.config.mcu.outlier
        self.lock = LocalizationLock(o.linear_threshold_m, o.angular_threshold_rad, self.w.ramp_margin,
                                     self.codec.floats.resolution, self.w.ramp_repeats, self.w.echo_window_s,
                                     self.w.lock_tolerance_m, self.w.lock_tolerance_rad, self.w.lock_timeout_s)
        self._target: TrackerTarget | None = None
        self._target_time = -math.inf
        self._path_ever_acked = False
        self._keyboard_time = -math.inf
        self._safe: VelocityCommand | None = None
        self._safe_at = -math.inf          # arrival of the newest cmd/vel/safe (clock time)
        self._timed_out = False
        self._last_zero_at = -math.inf
        self._teleop_keys = (0, 0)          # mcu mode: the keyboard command teleop holds
        self._teleop_sent_at = -math.inf
        self._bad_target_stamp = math.nan
        self._bad_pose_stamp = math.nan
        self._pose_msg: Pose | None = None

    # --- I2C writes -----------------------------------------------------------------------------
    async def _write(self, data: bytes) -> bool:
        try:
            if self._executor is not None:
                await asyncio.get_running_loop().run_in_executor(self._executor, self.i2c.write, self.address, data)
            else:
                self.i2c.write(self.address, data)
            return True
        except I2CError as exc:
            self.health.inc("i2c_errors")
            self.health.error(str(exc))
            return False

    async def _write_all(self, msgs: list[bytes]) -> bool:
        ok = True
        for d in msgs:
            ok = await self._write(d) and ok
        return ok

    # --- feedback --------------------------------------------------------------------------------
    def _fb_value(self, name: str, key: str = "value") -> Any:
        fb = self.echo.get(name)
        values = None if fb is None else fb.frame(name)
        return None if values is None else values.get(key)

    def _echo_pose(self) -> tuple[float, float, float] | None:
        vals = [self._fb_value(n) for n in ("loc_x", "loc_y", "loc_theta")]
        if any(v is None for v in vals):
            return None
        return (float(vals[0]), float(vals[1]), float(vals[2]))

    def _on_feedback(self, fb: McuFeedback) -> None:
        names = [n for n in FEEDBACK_NAMES if n in fb.frames]
        for n in names:
            self.echo[n] = fb
        now = self.clock.now()
        if ("path_x" in names or "path_y" in names) and self.path_ack.desired is not None:
            px, py = self._fb_value("path_x"), self._fb_value("path_y")
            if px is not None and py is not None:
                ex, ey = self.path_ack.desired
                self.path_ack.echo(abs(px - ex) < 1e-6 and abs(py - ey) < 1e-6, now)
        enable = fb.frame("enable")
        if enable is not None:
            self.enable_ack.echo((int(bool(enable["lrb"])), int(bool(enable["prb"]))) == self.enable_ack.desired, now)
        drive = fb.frame("drive")
        if drive is not None:
            if self.keyboard_ack.desired is not None:
                self.keyboard_ack.echo(drive_echo_matches(drive, self.keyboard_ack.desired), now, need_send=True)
            if drive["keyboard_enable"] and self._keyboard_motion_unexpected(now):
                # A corrupted write that landed on data address 0x0A with legal bytes starts a
                # second of keyboard motion nobody asked for: cancel it at once.
                self.log.warning("mcu_spurious_keyboard_motion", values=drive)
                self.health.inc("spurious_keyboard")
                self.keyboard_ack.set((0, 0), force=True)
                self._keyboard_time = now
        if any(n.startswith("loc_") for n in names):
            echo = self._echo_pose()
            if echo is not None:
                self.lock.on_echo(echo, now)

    def _keyboard_motion_unexpected(self, now: float) -> bool:
        desired = self.keyboard_ack.desired
        if desired is None:
            return True
        if desired == (0, 0):
            return self.keyboard_ack.state == "acked"  # the MCU had stopped, and moves again
        # a real command's echo can come late (MCU lag), but not later than this
        return now - self._keyboard_time > self.config.mcu.firmware.keyboard_duration_s + self.w.echo_window_s

    async def _feedback_loop(self) -> None:
        async for fb in self.fb_sub:
            self._on_feedback(fb)

    # --- inputs ------------------------------------------------------------------------------------
    def duty_cycles_for(self, cmd: VelocityCommand) -> tuple[float, float]:
        """(dc_right, dc_left) for a body velocity: eq. 5.8 and 5.10 with the dead band and the
        controller's speed limit, the one conversion of the command chain."""
        if not cmd.enabled:
            return 0.0, 0.0
        r = self.config.robot
        dc = r.duty_cycle
        wr, wl = wheel_speeds(cmd.v_mps, cmd.omega_radps, r.wheel_radius_m, r.axle_length_m)
        return duty_cycles(wr, wl, r.wheel_radius_m, dc.m, dc.q, dc.dc_min_pct, dc.dc_max_pct,
                           speed_limit_mps=self.config.controller.max_linear_speed_mps)

    async def _write_duty_cycles(self, dcr: float, dcl: float, enabled: bool, reason: str) -> None:
        try:
            msgs = self.codec.duty_cycles(dcr, dcl)
        except FixedPointError as exc:
            self.health.error(f"duty cycles not sendable: {exc}")
            return
        if dcr == 0.0 and dcl == 0.0:
            # a stop is repeated at once, so the MCU's outlier filter (a step larger than
            # mcu.firmware.dc_jump_threshold_pct waits for a confirming write) applies it now
            # rather than one control period later
            msgs = msgs * self.w.stop_repeats
        if await self._write_all(msgs):
            self.health.inc("dc_sent")
            # what was written, for monitoring and recordings (not a command)
            self.bus.publish("cmd/wheels", WheelCommand(stamp=self.clock.now(), dc_right=dcr, dc_left=dcl,
                                                        enabled=enabled, reason=reason))

    async def _safe_loop(self) -> None:
        async for cmd in self.safe_sub:
            now = self.clock.now()
            self._safe, self._safe_at = cmd, now
            if self._timed_out:
                self._timed_out = False
                self.log.info("command_stream_back", source=cmd.source)
            if self.mode == "computer":
                try:
                    dcr, dcl = self.duty_cycles_for(cmd)
                except ControlError as exc:
                    self.health.error(f"cmd/vel/safe not convertible: {exc}")
                    dcr, dcl = 0.0, 0.0
                await self._write_duty_cycles(dcr, dcl, cmd.enabled, cmd.reason)
            else:
                await self._teleop_to_keyboard(cmd, now)
                self._update_targets(now)
                await self._service_acks(now)

    async def _teleop_to_keyboard(self, cmd: VelocityCommand, now: float) -> None:
        """mcu mode: teleop goes out as the MCU's keyboard message (seed §3.1.1): the signs of v
        and omega, sent on a change and again every half keyboard_duration_s while held (one
        keyboard command moves the robot for keyboard_duration_s); leaving teleop, or a stop
        while teleop held it, sends (0, 0)."""
        teleop = cmd.source in ("teleop", "wheels") and cmd.enabled
        keys = keyboard_keys(cmd.v_mps, cmd.omega_radps) if teleop else (0, 0)
        held = self._teleop_keys != (0, 0)
        if keys == self._teleop_keys and not (held and now - self._teleop_sent_at >= 0.5 * self.config.mcu.firmware.keyboard_duration_s):
            return
        self._teleop_keys, self._teleop_sent_at = keys, now
        self.keyboard_ack.set(keys, force=True)
        self._keyboard_time = now

    def _command_timeout(self, now: float) -> bool:
        """No cmd/vel/safe for command_timeout_s: true (logged once per silence)."""
        if now - self._safe_at <= self.w.command_timeout_s:
            return False
        if not self._timed_out:
            self._timed_out = True
            self.health.inc("command_timeouts")
            if math.isfinite(self._safe_at):
                self.log.warning("command_timeout", silent_s=round(now - self._safe_at, 3), limit_s=self.w.command_timeout_s)
        return True

    # --- localization -----------------------------------------------------------------------------
    @property
    def loc_state(self) -> str:
        """waiting_pose, ramping or streaming (``LocalizationLock``)."""
        return self.lock.state

    async def _send_pose(self, pose: tuple[float, float, float], now: float) -> None:
        try:
            msgs = self.codec.localization(*pose)
        except FixedPointError as exc:
            self.health.error(f"pose not sendable: {exc}")
            return
        if await self._write_all(msgs):
            self.health.inc("loc_sent")
        self.lock.sent(pose, now)

    async def _localization_tick(self, now: float) -> None:
        msg = self.pose_sub.latest()
        if msg is None:
            return
        if msg.frame_id != "map":  # the MCU works in the map frame (seed §3.1.1, §5.5)
            if msg.stamp != self._bad_pose_stamp:
                self._bad_pose_stamp = msg.stamp
                self.health.inc("wrong_frame")
                self.health.error(f"pose in frame {msg.frame_id!r} ignored: the MCU needs 'map'")
            return
        self._pose_msg = msg
        pose = (msg.x, msg.y, wrap_angle(msg.theta))
        echo = self._echo_pose()
        to_send, events = self.lock.step(pose, now, echo)
        for event in events:
            if event == "ramp":
                self.health.inc("ramps")
                self.health.set("locked", False)
            elif event == "ramp_step":
                self.health.inc("ramp_steps")
            elif event == "locked":
                self.health.set("locked", True)
            elif event == "lock_lost":
                self.log.warning("mcu_lock_lost", echo=echo, pose=pose)
                self.health.inc("relocks")
        await self._send_pose(to_send, now)

    # --- acknowledged channels -----------------------------------------------------------------------
    def _update_targets(self, now: float) -> None:
        msg = self.target_sub.latest()
        if msg is not None and msg.frame_id != "map":
            if msg.stamp != self._bad_target_stamp:
                self._bad_target_stamp = msg.stamp
                self.health.inc("wrong_frame")
                self.health.error(f"tracker target in frame {msg.frame_id!r} ignored: the MCU needs 'map'")
            msg = None
        if msg is not None and (self._target is None or msg.stamp != self._target.stamp):
            self._target = msg
            self._target_time = now
            q = self.codec.floats.quantize
            try:
                self.path_ack.set((uart_echo_of(q, msg.x), uart_echo_of(q, msg.y)))
                self._target_xy = (msg.x, msg.y)
            except FixedPointError as exc:
                self.health.error(f"tracker target not sendable: {exc}")
        pose = self._pose_msg  # the newest accepted (map-frame) pose
        pose_fresh = pose is not None and now - pose.stamp <= self.w.stale_pose_s
        lrb = 1 if self.loc_state == "streaming" and pose_fresh else 0
        prb = 0
        t = self._target
        fresh = t is not None and now - self._target_time <= self.w.target_timeout_s
        if self.path_ack.state == "acked":
            self._path_ever_acked = True
        elif not fresh:
            self._path_ever_acked = False
        # while the next point is being delivered the MCU keeps driving to the previous one (as
        # on the seed's robot) instead of stopping at every path point
        # mcu mode, the collision monitor's verdict: a stop (or silence) clears PRB, the way clear
        # sets it again (in computer mode the duty cycles themselves carry it)
        safe = self._safe
        go = self.mode != "mcu" or (safe is not None and safe.enabled and safe.source == "nav"
                                    and now - self._safe_at <= self.w.command_timeout_s)
        if t is not None and fresh and self._path_ever_acked and go:
            prb = 1
            if t.final and pose is not None and math.hypot(pose.x - t.x, pose.y - t.y) < self.config.tracker.goal_tolerance_m:
                prb = 0  # §5.5: PRB drops once the last path point is reached
        self.enable_ack.set((lrb, prb))

    async def _service_acks(self, now: float) -> None:
        if self.path_ack.due(now):
            self.path_ack.mark_sent(now)
            await self._write_all(self.codec.path_point(*self._target_xy))
        if self.enable_ack.due(now):
            self.enable_ack.mark_sent(now)
            data = self.codec.encode_enable(*self.enable_ack.desired)
            for _ in range(self.w.enable_repeats):  # the MCU raises a bit only on a repeat (mcu mode)
                await self._write(data)
        if self.keyboard_ack.due(now):
            self.keyboard_ack.mark_sent(now)
            # back to back: the MCU acts on a keyboard command only when the next keyboard write
            # repeats it (mcu.firmware.keyboard_confirm), so that one flipped bit of an enable
            # write, [0x0B, 1, 1] -> [0x0A, 1, 1], cannot start a second of motion
            data = self.codec.encode_keyboard(*self.keyboard_ack.desired)
            for _ in range(self.w.keyboard_repeats):
                await self._write(data)

    # --- lifecycle -----------------------------------------------------------------------------------
    async def run(self) -> None:
        self.spawn(self._feedback_loop())
        self.spawn(self._safe_loop())
        loc_period = 1.0 / self.w.localization_rate_hz
        tick = min(loc_period, self.w.ack_timeout_s / 3.0)
        next_loc = self.clock.now()
        try:
            while True:
                now = self.clock.now()
                self.check_helpers()
                if now >= next_loc:
                    await self._localization_tick(now)
                    next_loc = max(next_loc + loc_period, now)  # no catch-up burst after a stall
                if self._command_timeout(now):
                    if self.mode == "computer" and now - self._last_zero_at >= self.w.command_timeout_s:
                        # silence upstream is a stop (the MCU's own DC watchdog is the last line)
                        self._last_zero_at = now
                        await self._write_duty_cycles(0.0, 0.0, False, "no cmd/vel/safe")
                    elif self.mode == "mcu" and self._teleop_keys != (0, 0):
                        await self._teleop_to_keyboard(VelocityCommand.halt(now, "no cmd/vel/safe"), now)
                self._update_targets(now)
                await self._service_acks(now)
                self._publish_ack_state()
                await self.clock.sleep(tick)
        finally:
            await self.cancel_helpers()

    def _publish_ack_state(self) -> None:
        given_up = []
        for a in (self.path_ack, self.enable_ack, self.keyboard_ack):
            self.health.set(f"{a.name}_state", a.state)
            self.health.set(f"{a.name}_retries", a.retries)
            if a.state == "given_up":
                given_up.append(a.name)
        if given_up:
            self.health.degrade(f"the MCU did not echo the {', '.join(given_up)} after {self.w.max_retries} resends")
        elif self.health.degraded_reason:
            self.health.recover()

    async def stop(self) -> None:
        if not hasattr(self, "i2c"):
            return
        try:
            await self._send_safe_state()
        finally:
            subs: list[Any] = [self.pose_sub, self.target_sub, self.safe_sub, self.fb_sub]
            for sub in subs:
                if sub is not None:
                    sub.close()
            if self._owns_bus:
                self.i2c.close()
            if self._executor is not None:
                self._executor.shutdown(wait=False)

    async def _send_safe_state(self) -> None:
        """Zero duty cycles and cleared enables, resent until echoed or ``stop_timeout_s``."""
        zero = self.codec.duty_cycles(0.0, 0.0) * self.w.stop_repeats + [self.codec.encode_enable(0, 0)]
        t0 = self.clock.now()
        deadline = t0 + self.w.stop_timeout_s
        sends = 0
        while True:
            await self._write_all(zero)
            sends += 1
            await self.clock.sleep(self.w.ack_timeout_s)
            fb = self.fb_sub.latest()
            if fb is not None and fb.stamp >= t0:  # only echoes of what the MCU did after our writes
                for name in FEEDBACK_NAMES:
                    if name in fb.frames:
                        self.echo[name] = fb
            for name in [n for n, e in self.echo.items() if e.stamp < t0]:
                del self.echo[name]
            en, dr, dl = self._fb_value("enable", "lrb"), self._fb_value("dc_right"), self._fb_value("dc_left")
            prb = self._fb_value("enable", "prb")
            have_echo = en is not None
            if en is not None and not en and not prb and (self.mode != "computer" or (dr == 0.0 and dl == 0.0)):
                break
            if self.clock.now() >= deadline or (not have_echo and sends >= 3):
                self.log.warning("mcu_stop_unconfirmed", sends=sends, echo=have_echo)
                break
        self.health.set("stop_sends", sends)
