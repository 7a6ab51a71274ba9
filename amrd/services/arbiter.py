"""``arbiter``: one owner of "who moves the robot" (docs/architecture.md, the command chain).

Inputs, each a ``VelocityCommand`` source (priority order):

* ``stop``: latched through the ``cmd/stop`` queryable (``{"op": "engage", "reason"}``,
  ``{"op": "release"}``, ``{"op": "status"}``) or ``engage_stop(reason)`` (the daemon's safe
  state). While latched every output is a stop; only a release ends it.
* ``teleop``: ``cmd/keyboard`` (the seed's -1/0/1 keys, mapped to ``arbiter.teleop_linear_mps``
  and ``teleop_angular_radps``), ``cmd/vel/teleop`` (a velocity), and, only with
  ``arbiter.accept_wheel_commands``, duty cycles on ``cmd/wheels`` from another session (mapped
  back to (v, omega) with the inverse duty-cycle model). Teleop holds the robot for
  ``teleop_timeout_s`` after its last message (dead man: a client that goes silent stops the
  robot, or hands it back to nav), then yields.
* ``nav``: ``cmd/vel/nav`` from the controller (and the navigator's recovery), subscribed
  local-only (a remote put on it is never delivered); older than ``nav_timeout_s`` it is a stop.
  A nav command belongs to a plan, the ``path`` message it follows (``path_stamp``): one of a path
  older than the newest ``path`` published (a replacement, or the navigator's withdrawal, the empty
  path) is refused (health ``withdrawn``), and a held one of it becomes a stop at once. The
  controller learns of a withdrawal at its next cycle and may send an arc of the withdrawn path
  meanwhile; ordering on the bus cannot prevent that, the plan's stamp can.

Every source gets the same checks: finite numbers (the decoder refuses others), its age
(arrival time on the daemon's clock: a remote client's stamps are on another clock), the
controller's speed limits (both scaled by one factor, so the arc is kept), and an input rate
limit: each topic is taken at most ``max_input_rate_hz`` times a second, the newest message
winning (a key flood cannot become an I2C flood, and a release key is never lost behind it).

Output ``cmd/vel/arbitrated``: on every accepted input of the active source, on every change of
source, and as a keep-alive when nothing was sent for ``1 / rate_hz``. ``arbiter/state``
(ArbiterState) on every change and once a second; health: source, stop_latched, stop_reason,
per-source counters.
"""

from __future__ import annotations

import math

from ..control.controller import body_speeds, wheel_speed_from_duty_cycle
from ..control.laws import limit_arc
from ..messages.queries import StopReply, StopRequest
from ..messages.types import ArbiterState, KeyboardCommand, Path, VelocityCommand, WheelCommand
from ..service import Service


class ArbiterService(Service):
    kind = "arbiter"

    async def start(self) -> None:
        a = self.config.arbiter
        self.a = a
        # maxsize 1: the newest message wins; the rate limit below drains at most one per period
        self.nav_sub = self.bus.subscribe("cmd/vel/nav", VelocityCommand, maxsize=1, local_only=True)
        # the plans the nav commands follow: the paths the controller takes (from any session, as it does)
        self.path_sub = self.bus.subscribe("path", Path, maxsize=8)
        self._plan = 0.0  # the newest path's stamp seen
        self.teleop_sub = self.bus.subscribe("cmd/vel/teleop", VelocityCommand, maxsize=1)
        self.keyboard_sub = self.bus.subscribe("cmd/keyboard", KeyboardCommand, maxsize=1)
        # the daemon itself publishes cmd/wheels (what the i2c_writer wrote): take only other sessions'
        self.wheels_sub = (self.bus.subscribe("cmd/wheels", WheelCommand, maxsize=1, remote_only=True)
                           if a.accept_wheel_commands else None)
        self.stop_q = self.bus.declare_queryable("cmd/stop", self._on_stop_query, request=StopRequest)
        self.stop_latched = False
        self.stop_reason = ""
        # newest accepted command per source, with its arrival time on the daemon's clock
        self._nav: VelocityCommand | None = None
        self._nav_at = -math.inf
        self._teleop: VelocityCommand | None = None
        self._teleop_at = -math.inf
        self._last_out: tuple | None = None
        self._last_out_at = -math.inf
        self._source = "none"
        self._last_state_at = -math.inf
        for key in ("published", "nav_in", "teleop_in", "keyboard_in", "wheels_in", "refused", "withdrawn", "stops_engaged"):
            self.health.set(key, 0)
        self.health.set("source", self._source)
        self.health.set("stop_latched", False)
        self.health.set("stop_reason", "")

    # --- the latched stop -----------------------------------------------------------------------
    def engage_stop(self, reason: str) -> None:
        """Latch the stop (the safe state calls this when a critical service fails)."""
        reason = str(reason or "stop engaged")[:200]
        if not self.stop_latched or reason != self.stop_reason:
            self.log.warning("stop_engaged", reason=reason)
            self.health.inc("stops_engaged")
        self.stop_latched, self.stop_reason = True, reason
        self._decide(self.clock.now(), force=True)

    def release_stop(self) -> None:
        if self.stop_latched:
            self.log.info("stop_released", was=self.stop_reason)
        self.stop_latched, self.stop_reason = False, ""
        self._decide(self.clock.now(), force=True)

    async def _on_stop_query(self, req: StopRequest) -> StopReply:
        if req.op == "engage":
            self.engage_stop(req.reason or "stop requested on cmd/stop")
        elif req.op == "release":
            self.release_stop()
        return StopReply(stop_latched=self.stop_latched, reason=self.stop_reason, source=self._source)

    # --- inputs -----------------------------------------------------------------------------------
    def _accept_teleop(self, v: float, w: float, source: str, reason: str = "") -> None:
        if not (math.isfinite(v) and math.isfinite(w)):
            self.health.inc("refused")
            self.health.error(f"{source} command not finite: v={v}, omega={w}")
            return
        now = self.clock.now()
        self._teleop = VelocityCommand(stamp=now, v_mps=float(v), omega_radps=float(w), source=source, reason=reason)
        self._teleop_at = now
        self._decide(now, fresh="teleop")

    def _on_keyboard(self, msg: KeyboardCommand) -> None:
        self.health.inc("keyboard_in")
        self._accept_teleop(msg.linear * self.a.teleop_linear_mps, msg.angular * self.a.teleop_angular_radps,
                            "teleop", "keyboard")

    def _on_teleop(self, msg: VelocityCommand) -> None:
        self.health.inc("teleop_in")
        if not msg.enabled:
            self._accept_teleop(0.0, 0.0, "teleop", msg.reason or "teleop stop")
        else:
            self._accept_teleop(msg.v_mps, msg.omega_radps, "teleop", msg.reason)

    def _on_wheels(self, msg: WheelCommand) -> None:
        self.health.inc("wheels_in")
        r = self.config.robot
        dc = r.duty_cycle
        if not msg.enabled:
            self._accept_teleop(0.0, 0.0, "wheels", msg.reason or "wheels stop")
            return
        try:
            wr = wheel_speed_from_duty_cycle(msg.dc_right, r.wheel_radius_m, dc.m, dc.q, dc.dc_min_pct)
            wl = wheel_speed_from_duty_cycle(msg.dc_left, r.wheel_radius_m, dc.m, dc.q, dc.dc_min_pct)
        except ValueError as exc:
            self.health.inc("refused")
            self.health.error(f"cmd/wheels refused: {exc}")
            return
        v, w = body_speeds(wr, wl, r.wheel_radius_m, r.axle_length_m)
        self._accept_teleop(v, w, "wheels", "cmd/wheels")

    def _current_plan(self) -> float:
        """The newest path's stamp (the subscription's newest is read at once: a withdrawal
        published before a command is known when that command is judged)."""
        p = self.path_sub.latest()
        if p is not None and p.stamp > self._plan:
            self._plan = p.stamp
        return self._plan

    def _on_nav(self, msg: VelocityCommand) -> None:
        self.health.inc("nav_in")
        now = self.clock.now()
        # the controller shares the daemon's clock: its stamp says how old the command is
        if now - msg.stamp > self.a.nav_timeout_s:
            self.health.inc("refused")
            self.health.error(f"cmd/vel/nav is {now - msg.stamp:.2f} s old (limit {self.a.nav_timeout_s} s)")
            return
        if msg.path_stamp < self._current_plan():
            self.health.inc("withdrawn")  # (a controller's command in flight when its path went: not an error)
            return
        self._nav, self._nav_at = msg, now
        self._decide(now, fresh="nav")

    async def _follow_plans(self) -> None:
        """A new path (or its withdrawal): judge the held nav command against it at once."""
        async for _ in self.path_sub:
            self._decide(self.clock.now())

    async def _input_loop(self, sub, handler) -> None:
        period = 1.0 / self.a.max_input_rate_hz
        async for msg in sub:
            handler(msg)
            # rate limit: the next message is taken no sooner than one period later; meanwhile
            # the subscription keeps only the newest (its drops count what was coalesced)
            await self.clock.sleep(period)

    # --- the decision -----------------------------------------------------------------------------
    def _choose(self, now: float) -> tuple[str, VelocityCommand]:
        """(active source, the command it gets): stop > teleop > nav > none."""
        c = self.config.controller
        if self.stop_latched:
            return "stop", VelocityCommand.halt(now, f"stop latched: {self.stop_reason}")
        if self._teleop is not None and now - self._teleop_at <= self.a.teleop_timeout_s:
            t = self._teleop
            v, w = limit_arc(t.v_mps, t.omega_radps, c.max_linear_speed_mps, c.max_angular_speed_radps)
            return "teleop", VelocityCommand(stamp=now, v_mps=v, omega_radps=w, source=t.source, enabled=True, reason=t.reason)
        if self._nav is not None and now - self._nav_at <= self.a.nav_timeout_s:
            n = self._nav
            if n.path_stamp < self._current_plan():
                return "nav", VelocityCommand.halt(now, "path withdrawn or replaced", source="nav", goal_id=n.goal_id, path_stamp=self._plan)
            if not n.enabled:
                return "nav", VelocityCommand.halt(now, n.reason, source="nav", goal_id=n.goal_id, path_stamp=n.path_stamp)
            v, w = limit_arc(n.v_mps, n.omega_radps, c.max_linear_speed_mps, c.max_angular_speed_radps)
            return "nav", VelocityCommand(stamp=now, v_mps=v, omega_radps=w, source="nav", goal_id=n.goal_id, enabled=True,
                                          reason=n.reason, path_stamp=n.path_stamp)
        return "none", VelocityCommand.halt(now, "no command: nav and teleop silent", source="nav")

    def _decide(self, now: float, fresh: str = "", force: bool = False) -> None:
        if self.bus.closed:
            return
        source, out = self._choose(now)
        key = (out.source, out.v_mps, out.omega_radps, out.enabled, out.reason)
        keep_alive = now - self._last_out_at >= 1.0 / self.a.rate_hz
        if force or key != self._last_out or fresh == source or keep_alive:
            self.bus.publish("cmd/vel/arbitrated", out)
            self.health.inc("published")
            self._last_out, self._last_out_at = key, now
        if source != self._source:
            self.log.info("arbiter_source", source=source, was=self._source, reason=out.reason)
            self._source = source
            self._publish_state(now, out)
        elif now - self._last_state_at >= 1.0:
            self._publish_state(now, out)

    def _publish_state(self, now: float, out: VelocityCommand) -> None:
        self._last_state_at = now
        self.health.set("source", self._source)
        self.health.set("stop_latched", self.stop_latched)
        self.health.set("stop_reason", self.stop_reason)
        if self.stop_latched:
            self.health.degrade(f"stop latched: {self.stop_reason}")
        elif self.health.degraded_reason:
            self.health.recover()
        self.bus.publish("arbiter/state", ArbiterState(stamp=now, source=self._source, stop_latched=self.stop_latched,
                                                       stop_reason=self.stop_reason, v_mps=out.v_mps,
                                                       omega_radps=out.omega_radps))

    # --- lifecycle ----------------------------------------------------------------------------------
    async def run(self) -> None:
        inputs = [(self.nav_sub, self._on_nav), (self.teleop_sub, self._on_teleop), (self.keyboard_sub, self._on_keyboard)]
        if self.wheels_sub is not None:
            inputs.append((self.wheels_sub, self._on_wheels))
        for s, h in inputs:
            self.spawn(self._input_loop(s, h))
        self.spawn(self._follow_plans())
        # timeouts (dead man, a silent controller) are noticed within one tick
        tick = min(1.0 / self.a.rate_hz, 0.05)
        await self.run_ticks(self._decide, tick)

    async def stop(self) -> None:
        if not hasattr(self, "nav_sub") or self.bus.closed:
            return
        self.bus.publish("cmd/vel/arbitrated", VelocityCommand.halt(self.clock.now(), "arbiter stopped"))
