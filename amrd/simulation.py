"""The daemon in the simulated world, and one drive to a goal: what ``amrd sim``, the experiment,
the mapping phase, the tests and the benches all do.

    async with sim_daemon(config) as run:             # SimWorld + Daemon, started; stopped and closed after
        result = await drive_to_goal(run, (3.8, 2.8), timeout_s=300)
        print(result.outcome, result.reason, result_json(result, run))

``sim_daemon(config)`` builds the world (true map, physics, LiDAR and MCU emulators; ``prepare``
points the config's drivers at them), starts a ``Daemon`` with it, and on exit stops the daemon
and closes the world, whatever happened inside.

``drive_to_goal(run, goal)``:

1. waits until the robot is *localized*: the newest ``pose`` (AMCL's covariance) passes
   ``amrd.amcl.filter.covariance_localized`` (AMCL's own rule: ``amcl.localized_max_std_xy_m``,
   ``amcl.localized_max_std_theta_rad``) -- the one definition every caller uses;
2. sends the goal on the ``goal`` queryable (the navigator);
3. follows ``nav/status`` until the goal ends (``succeeded`` / ``failed`` / ``cancelled``), a
   collision against the robot in the true world, a service the supervisor gave up on, or the
   timeout (then it cancels the goal, so the robot stops). ``collision_monitor/state`` transitions
   into one of its own stops (stop zone, approach, blind: ``MONITOR_STOPS``) are counted as ``stops``.

Only this evaluation code reads the world; the services never do. Every duration is on the
daemon's Clock (sim seconds).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Any

from .amcl.filter import covariance_localized
from .bus import BusError
from .clock import Clock
from .messages.base import Message
from .messages.queries import GoalRequest
from .messages.types import NavFeedback, NavStatus, Pose

#: The result JSON's keys, in order (issue 12): ``result_json`` gives exactly these.
RESULT_FIELDS = ("outcome", "reason", "reached", "drive_time_s", "path_length_m", "collisions", "contacts_total",
                 "min_clearance_static_m", "min_clearance_obstacles_m", "replans", "stops")

OUTCOMES = ("succeeded", "failed", "cancelled", "timeout")

#: ``collision_monitor/state`` (state/zone) that are the monitor stopping the robot itself; a
#: ``stopped/none`` only passes on a stop that came from upstream (no goal, pose untrusted, ...).
MONITOR_STOPS = ("stopped/stop", "stopped/approach", "stopped/blind")


class NotLocalized(RuntimeError):
    """The robot did not localize in time (the message says what AMCL reported)."""


@dataclass
class SimRun:
    """A started daemon in its simulated world."""

    config: Any
    clock: Clock
    world: Any
    daemon: Any

    @property
    def bus(self):
        return self.daemon.bus

    def failed_service(self) -> str | None:
        """'service NAME failed: last error' of the first service the supervisor gave up on."""
        for name, h in self.daemon.health().items():
            if h.get("state") == "failed":
                return f"service {name} failed: {h.get('last_error') or 'no error text'}"
        return None

    def collisions(self) -> int:
        """Contacts counted against the robot so far (``world.summary()['collisions']``)."""
        return int(self.world.summary().get("collisions", 0) or 0)


@contextlib.asynccontextmanager
async def sim_daemon(config, *, clock: Clock | None = None, bus=None) -> AsyncIterator[SimRun]:
    """The world and a started daemon for ``config`` (a sim config); stopped and closed on exit.
    ``bus``: an open ``Bus`` the daemon uses instead of opening its own (for a caller whose
    subscriptions or recorder must be there before the first service starts; the caller closes
    it). ``MapError`` / ``ValueError`` from the world, ``ConfigError`` from the daemon go through."""
    from .daemon import Daemon
    from .sim.world import SimWorld

    if config.sim is None:
        raise ValueError("sim_daemon needs a sim config (a 'sim' section)")
    clock = clock or Clock(config.sim.time_scale)
    world = SimWorld(config, clock)
    try:
        extras = world.prepare(config)
        daemon = Daemon(config, clock=clock, extras=extras, bus=bus)
        try:
            await daemon.start()
            yield SimRun(config, clock, world, daemon)
        finally:
            await daemon.stop()
    finally:
        world.close()


def is_localized(pose: Pose | None, amcl_cfg) -> bool:
    return pose is not None and covariance_localized(pose.covariance, amcl_cfg)


def position_std_m(pose: Pose) -> float:
    import numpy as np

    return math.sqrt(max(0.0, float(np.max(np.linalg.eigvalsh(np.asarray(pose.covariance)[:2, :2])))))


async def wait_localized(run: SimRun, timeout_s: float) -> Pose:
    """The first localized pose: ``pose`` (AMCL's continuous pose in ``map``, at the odometry rate,
    with the covariance of AMCL's newest update; ``amcl/pose`` itself comes only when the filter
    updates, which a robot at rest may not make it do). ``NotLocalized`` after ``timeout_s`` sim
    seconds, or at once on a collision or a failed service."""
    sub = run.bus.subscribe("pose", Pose, maxsize=1)
    try:
        t0 = run.clock.now()
        while True:
            p = sub.latest()
            if p is not None and p.frame_id != "map":
                p = None
            if is_localized(p, run.config.amcl):
                return p
            if run.clock.now() - t0 > timeout_s:
                why = "no pose in map" if p is None else (f"AMCL position std {position_std_m(p):.2f} m, heading std "
                                                        f"{math.sqrt(max(0.0, float(p.covariance[2, 2]))):.2f} rad")
                raise NotLocalized(f"not localized after {timeout_s:.0f} s ({why}; limits "
                                   f"{run.config.amcl.localized_max_std_xy_m} m, {run.config.amcl.localized_max_std_theta_rad} rad)")
            if run.collisions():
                raise NotLocalized("collision before the goal was sent")
            failed = run.failed_service()
            if failed:
                raise NotLocalized(f"not localized: {failed}")
            await run.clock.sleep(0.1)
    finally:
        sub.close()


@dataclass
class DriveResult:
    outcome: str                       # succeeded, failed, cancelled, timeout
    reason: str = ""                   # machine word: the navigator's reason, or collision, refused, not_localized, ...
    detail: str = ""                   # the sentence behind it
    refused: bool = False              # the goal was never accepted (the planner or navigator said no)
    goal_id: int | None = None
    drive_time_s: float = 0.0          # sim seconds from the goal's acceptance to its end
    localize_time_s: float = 0.0
    planned_length_m: float | None = None
    replans: int = 0
    stops: int = 0                     # the collision monitor's own stops (MONITOR_STOPS)
    collision: bool = False
    statuses: list[NavStatus] = field(default_factory=list)
    samples: list[tuple[float, float, float]] = field(default_factory=list)  # (t, loc error, true speed)

    @property
    def succeeded(self) -> bool:
        return self.outcome == "succeeded"


Progress = Callable[[float, NavFeedback | None, DriveResult], None]


def loc_error_m(pose: Pose | None, world) -> float:
    """Distance between the robot's belief (``pose``, frame map) and the truth at its stamp."""
    if pose is None:
        return math.nan
    tx, ty, _ = world.pose_at(pose.stamp)
    return math.hypot(pose.x - tx, pose.y - ty)


DEFAULT_TIMEOUT_S = 300.0
SLOWEST_EXPECTED_MPS = 0.05  # under half the seed law's pace on the final test (about 0.12 m/s)


def drive_timeout_s(planned_length_m: float | None) -> float:
    """The default give-up time of a drive: 300 s, or the planned path at 0.05 m/s when longer. It
    is a backstop: the navigator's progress check already fails a robot that stops getting nearer."""
    if planned_length_m is None or not math.isfinite(planned_length_m):
        return DEFAULT_TIMEOUT_S
    return max(DEFAULT_TIMEOUT_S, float(planned_length_m) / SLOWEST_EXPECTED_MPS)


async def drive_to_goal(run: SimRun, goal, *, timeout_s: float | None = None, localize_timeout_s: float = 60.0,
                        progress: Progress | None = None, on_localized: Callable[[Pose, float], None] | None = None,
                        on_accepted: Callable[[dict[str, Any]], None] | None = None, poll_s: float = 0.05) -> DriveResult:
    """Localize, send ``goal`` ((x, y) or (x, y, theta)), follow it to its end. Never raises for a
    failed drive: the result says why."""
    goal = [float(v) for v in goal]
    if len(goal) not in (2, 3) or not all(math.isfinite(v) for v in goal):
        raise ValueError(f"goal must be 2 or 3 finite numbers (x, y[, theta]), got {goal!r}")
    bus, clock = run.bus, run.clock
    t0 = clock.now()
    try:
        amcl = await wait_localized(run, localize_timeout_s)
    except NotLocalized as exc:
        collision = "collision" in str(exc)
        return DriveResult("failed", "collision" if collision else "not_localized", str(exc), refused=True, collision=collision)
    if on_localized is not None:
        on_localized(amcl, clock.now() - t0)
    localize_time = clock.now() - t0
    status_sub = bus.subscribe("nav/status", NavStatus, maxsize=256)
    feedback_sub = bus.subscribe("nav/feedback", NavFeedback, maxsize=1)
    monitor_sub = bus.subscribe("collision_monitor/state", Message, maxsize=64)
    pose_sub = bus.subscribe("pose", Pose, maxsize=1)
    subs = [status_sub, feedback_sub, monitor_sub, pose_sub]
    try:
        request = GoalRequest(op="set", x=goal[0], y=goal[1], theta=goal[2] if len(goal) == 3 else None)
        try:
            reply = await bus.query("goal", request, timeout=max(10.0, run.config.navigator.plan_timeout_s + 5.0))
        except (BusError, TimeoutError) as exc:  # the bus names the timeout / missing queryable
            return DriveResult("failed", "goal_query_failed", f"goal query failed: {exc}", refused=True, localize_time_s=localize_time)
        if not reply.get("ok"):
            return DriveResult("failed", str(reply.get("reason") or "refused"), f"goal refused: {reply.get('error', 'no reason given')}",
                               refused=True, localize_time_s=localize_time)
        if on_accepted is not None:
            on_accepted(reply)
        goal_id = reply.get("goal_id")
        res = DriveResult("timeout", goal_id=goal_id, planned_length_m=reply.get("path_length_m"), localize_time_s=localize_time)
        if timeout_s is None:
            timeout_s = drive_timeout_s(res.planned_length_m)
        t_goal = clock.now()
        collisions0 = run.collisions()
        monitor_state = ""
        while True:
            now = clock.now()
            res.drive_time_s = now - t_goal
            final = None
            while status_sub.pending():
                st = await status_sub.get(timeout=1.0)
                if st.goal_id != goal_id:
                    continue
                res.statuses.append(st)
                res.replans = max(res.replans, st.replans)
                if st.final:
                    final = st
                    break
            while monitor_sub.pending():
                m = await monitor_sub.get(timeout=1.0)
                # the monitor's own stops (a zone, approach, blind), not its passing on a stop command
                state = f"{getattr(m, 'state', '')}/{getattr(m, 'zone', '')}"
                if state in MONITOR_STOPS and state != monitor_state:
                    res.stops += 1
                monitor_state = state
            if final is not None:
                res.drive_time_s = final.elapsed_s if final.elapsed_s > 0 else res.drive_time_s
                res.outcome, res.reason, res.detail = final.state, final.reason, final.detail
                return res
            if run.collisions() > collisions0:
                ev = getattr(run.world.physics, "last_collision", None)
                where = f" at ({ev.x:.2f}, {ev.y:.2f})" if ev is not None else ""
                res.outcome, res.reason, res.collision = "failed", "collision", True
                res.detail = f"collision{where}: the true footprint touched an obstacle"
                await _cancel_quietly(bus)
                return res
            failed = run.failed_service()
            if failed:
                res.outcome, res.reason, res.detail = "failed", "service_failed", failed
                await _cancel_quietly(bus)
                return res
            if res.drive_time_s > timeout_s:
                fb = feedback_sub.latest()
                left = f" ({fb.distance_left_m:.2f} m left)" if fb is not None and fb.goal_id == goal_id else ""
                res.outcome, res.reason, res.detail = "timeout", "timeout", f"not reached after {timeout_s:.0f} s{left}"
                await _cancel_quietly(bus)
                return res
            pose = pose_sub.latest()
            res.samples.append((res.drive_time_s, loc_error_m(pose, run.world), abs(run.world.state.v)))
            if progress is not None:
                fb = feedback_sub.latest()
                progress(res.drive_time_s, fb if fb is not None and fb.goal_id == goal_id else None, res)
            await clock.sleep(poll_s)
    finally:
        for s in subs:
            with contextlib.suppress(Exception):
                s.close()


async def _cancel_quietly(bus) -> None:
    with contextlib.suppress(Exception):
        await bus.query("goal", GoalRequest(op="cancel"), timeout=2.0)


#: How far the true final position may lie from the goal, beyond the goal tolerance, for the
#: result's ``reached``: the localization error the robot stops with (AMCL's localized limit).
def reached_goal(world, goal, config) -> bool:
    st = world.state
    slack = config.amcl.localized_max_std_xy_m
    return math.hypot(st.x - goal[0], st.y - goal[1]) <= config.tracker.goal_tolerance_m + slack


def result_json(result: DriveResult, run: SimRun, goal) -> dict[str, Any]:
    """The issue's result object, exactly ``RESULT_FIELDS``: the drive's outcome and the true
    world's figures (``world.summary()``)."""
    s = run.world.summary()

    def num(v):
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    collisions = int(s.get("collisions", 0) or 0)
    return {
        "outcome": result.outcome,
        "reason": result.reason or (result.outcome if result.outcome != "succeeded" else ""),
        "reached": bool(reached_goal(run.world, goal, run.config)),
        "drive_time_s": round(float(result.drive_time_s), 3),
        "path_length_m": round(float(s.get("distance_m", 0.0)), 3),
        "collisions": collisions,
        "contacts_total": int(s.get("contacts_total", collisions) or 0),
        "min_clearance_static_m": num(s.get("min_clearance_static_m", s.get("min_clearance_m"))),
        "min_clearance_obstacles_m": num(s.get("min_clearance_obstacles_m")),
        "replans": int(result.replans),
        "stops": int(result.stops),
    }
