"""``navigator``: the one owner of a goal -- its lifecycle, blocked paths and replanning.

Lifecycle of a goal (``nav/status``, a ``NavStatus`` at every transition)::

    accepted -> planning -> driving <-> blocked / replanning / recovering -> succeeded | failed(reason) | cancelled

Queryable ``goal`` (the request shapes the planner served before):

* ``{"op": "set", "x", "y", "theta"?}``: checks the request and the pose (``pose``, frame ``map``,
  younger than ``navigator.max_pose_age_s``), then ``accepted -> planning``, asks the planner's
  ``plan`` queryable from the current pose, and replies once the first plan is known: ``{"ok":
  true, "goal_id", "path_length_m", "planning_time_s", "points", "goal", "goal_snapped",
  "start_snapped", "clearance", "state"}`` (state ``driving``), or ``{"ok": false, "reason",
  "error"}`` (``bad_request``, ``not_a_number``, ``no_pose``, ``stale_pose``, ``no_planner``, or
  the planner's reason: ``no_map``, ``outside_map``, ``goal_blocked``, ``no_path``, ...). A goal
  refused after ``accepted`` ends ``failed`` with that reason; the goal that was active before
  stays active. A goal with a way on the static map but none round what the obstacle layer
  holds now is taken and starts ``blocked`` (it waits for the way to open like a goal blocked on
  the way; reply state ``blocked``). A new accepted goal ends the previous one ``cancelled`` (reason ``preempted``).
* ``{"op": "cancel"}``: the active goal ends ``cancelled``; the robot stops.
* ``{"op": "status"}``: the active (or last) goal's state, reason, distance left, time elapsed,
  replans, blocked time.

While driving the navigator publishes ``path`` for the controller (republished every
``navigator.path_republish_s``, so a restarted controller picks it up; an empty path stops the
controller), follows the controller's ``controller/status`` (``reached`` -> ``succeeded`` when
the pose is trusted: fresh, in ``map``, position std within AMCL's ``localized_max_std_xy_m``;
on an untrusted one the robot waits at the goal ``goal_check_wait_s`` for it, then ``failed``
with reason ``not_localized`` (``pose_stale`` when the poses stopped coming fresh), or a replan
when the pose trusted again is off the goal (the estimate is judged, as Nav2's goal checker
does: a short approach from where the trusted pose says the robot is);
``failed`` -> ``failed``, reason ``pose_lost`` when the poses stopped coming, ``pose_stale`` /
``not_localized`` when they still come but too old / too uncertain, else ``controller``), and checks the next ``navigator.blocked_lookahead_m`` of the path against the
obstacle layer (``costmap/obstacles``; only obstacles the static map does not hold, see
``amrd.planning.obstacles``):

* something where the robot's footprint (grown by ``blocked_margin_m``) would be on the path
  ahead -> ``blocked``: the path is
  withdrawn (the controller stops the wheels) -- the robot never pushes on into an obstacle;
* the path ahead clear again for ``resume_after_clear_s`` -> ``driving`` on the same path from
  where the robot is (a person who stepped aside is waited for, not planned around);
* still blocked by the same obstacle after ``replan_after_s`` -> ``replanning`` on the static map
  plus the obstacle layer -> ``driving`` on the new path; no path round it -> ``blocked`` again,
  planning again every ``retry_period_s``; no path for ``blocked_timeout_s`` -> ``failed`` (reason
  ``blocked``). That time counts from the first failed plan until the robot has got
  ``blocked_lookahead_m`` away from where it was then, so a way that opens and closes again on
  the same obstacle (the flickering edge of a box, someone standing in the way) does not restart
  it; a stale obstacle layer is not a clear way (the robot stays blocked). "The same obstacle"
  (``amrd.navigation.blockers``): the layer points that block the path ahead now keep one within
  ``blocker_moved_m`` of those that blocked it when the wait began; none -> another obstacle (a
  person walked on, the next one crosses, or steps off the goal): the no-way wait restarts, so
  people passing one after another do not fail the goal and a goal a person stands on is waited
  for as long as a blocked way (the way blocked by one after another for ``replan_after_s`` is
  planned round). Blocked at one place (not ``blocked_lookahead_m`` away from where the
  first wait there began) for ``blocked_max_wait_s`` in all, whatever blocked it -> ``failed``
  (reason ``blocked``): a crowd that never thins does not hold a goal for ever.

The collision monitor (``collision_monitor/state``) stopping this goal's commands (its stop zone
or approach: what the robot would sweep is taken, e.g. a wall the path leads too close to, or
something the obstacle layer does not hold) for ``held_stop_blocked_s`` -> ``blocked`` (reason
``held``): the path is withdrawn, after ``replan_after_s`` it replans from where the robot is
(static map plus the obstacle layer) and drives on; held again and again without leaving the
place (``blocked_lookahead_m`` from where the first hold began) for ``blocked_timeout_s`` ->
``failed`` (reason ``blocked``).

Before a hold makes the goal ``blocked``: a recovery (``amrd.navigation.recovery``), state
``recovering`` (reason ``spin`` or ``backup``): the path is withdrawn and the navigator publishes
``cmd/vel/nav`` itself (source ``nav``, this goal's id, reason ``recovery: ...``): a turn in place
toward the path's heading, else backing up ``recovery_backup_distance_m``, each only when the
collision monitor's zones on the newest ``scan`` would pass it (re-judged at every command; a scan
older than ``collision_monitor.max_scan_age_s`` pauses it; a spin stopped short by the zones goes on
to backing up when the rear is clear), ended by the monitor stopping it for
half of ``held_stop_blocked_s`` or after ``recovery_timeout_s``; then ``replanning`` from where the
robot is. The turn in place starts already after ``recovery_spin_after_held_s`` of a hold when the
robot faces away from the path (by more than ``recovery_heading_tolerance_rad``; e.g. a leg that
starts facing the wall it arrived at), and only when the whole turn keeps
``recovery_spin_clearance_m`` from the scan; backing up waits for ``held_stop_blocked_s`` (someone
crossing in front passes first). At most ``recovery_max_attempts`` per place (the count restarts once the robot got
``blocked_lookahead_m`` away); none in ``mcu`` mode (the MCU drives to points only). No recovery
the monitor would pass, or none left -> the held ``blocked`` above.

Driving without the distance left shrinking by ``progress_min_m`` for ``progress_timeout_s``
(the robot held by something the navigator does not see) -> ``failed`` (reason
``no_progress``), so a goal never hangs. Time the robot is held for its own safety does not
count there: the pose failing the controller's rule (stale: a starved machine's poses arriving
late; too uncertain) or the collision monitor blind (``collision_monitor/state`` zone ``blind``
for this goal) -- the wheels are stopped by the controller or the monitor meanwhile. Held so for
``safety_hold_timeout_s`` in all without progress -> ``failed`` with the hold's reason
(``pose_stale``, ``not_localized`` or ``monitor_blind``, the one that held it longest). Log
``safety_hold`` at its first change, then at most one line a ``safety_hold_log_period_s``: a
change, or ``safety_hold_summary`` with the changes counted meanwhile (a starved machine's poses
make the hold flicker); health ``safety_hold`` (now), ``safety_hold_changes``.

A new map (``map`` with other content) while a goal is active -> ``replanning`` from the current
pose (on the new map: the planner's reply names the map it planned on); no path on it -> ``failed``
with the planner's reason. No fresh pose -> no replan starts (the controller holds the wheels and
fails the goal when the pose stays untrusted).

``nav/feedback`` (NavFeedback: state, distance left, time elapsed, speed, replans, blocked time)
at ``navigator.feedback_rate_hz`` while a goal is active. Health: goals, refused, succeeded,
failed, cancelled, replans, blocked_events, held_events (blocked by the monitor's hold), recoveries,
recoveries_refused, blocked_s, state.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..clock import Rate
from ..control.trust import NOT_LOCALIZED, POSE_STALE, distrust_kind, pose_distrust
from ..log import ChangeSummary
from ..maps.convert import grid_msg_key, msg_to_grid
from ..messages.base import DecodeError
from ..messages.queries import GoalReply, GoalRequest, PlanReply, PlanRequest, Refusal
from ..messages.types import (
    NAV_FINAL_STATES,
    CollisionState,
    LaserScan,
    NavFeedback,
    NavStatus,
    OccupancyGridMsg,
    Path,
    Pose,
    TrackingStatus,
    VelocityCommand,
)
from ..navigation.blockers import BlockerClock, RecedingEdge, near_edge
from ..navigation.recovery import BackUp, RecoveryBehaviour, Spin, choose_recovery, path_heading
from ..planning.obstacles import MappedObstacles, mapped_obstacles, obstacle_points, path_blockers
from ..safety.zones import footprint_rect, scan_to_base
from ..service import Service

#: Planner refusals that mean "not now" while blocked (the obstacle may still leave).
_WAITABLE = ("no_path", "goal_blocked", "start_blocked")


@dataclass
class Goal:
    goal_id: int
    x: float
    y: float
    theta: float | None
    accepted_at: float
    state: str = "idle"
    reason: str = ""
    detail: str = ""
    path: np.ndarray | None = None          # (N, 2) the path being driven (or held)
    path_msg: Path | None = None
    path_length_m: float = 0.0
    progress: int = 0                       # index of the path point nearest the robot, monotone
    replans: int = 0
    blocked_since: float | None = None      # start of the current blocked episode
    # since the first failed replan, while the same obstacle blocks the path: kept while the way
    # opens and closes again, until the robot gets past or another obstacle blocks it
    no_way: BlockerClock = field(kw_only=True)
    no_path_xy: tuple[float, float] = (math.nan, math.nan)  # where the robot was when no_way started
    ahead: BlockerClock = field(kw_only=True)  # the current episode's obstacle: replan_after_s
    # blocked_total_s when the robot was first blocked at this place (whatever blocked it since),
    # None once it got away: the time blocked here in all (blocked_max_wait_s)
    wait_base_s: float | None = None
    wait_began_xy: tuple[float, float] = (math.nan, math.nan)
    clear_since: float | None = None        # path ahead clear since (while blocked)
    next_retry: float = -math.inf
    blocked_total_s: float = 0.0
    blocked_events: int = 0
    speed_mps: float = 0.0
    progress_at: float = 0.0                # when the distance left last shrank by progress_min_m
    progress_left_m: float = math.inf       # the distance left then
    progress_tick: float | None = None      # the last progress check
    unheld_s: float = 0.0                   # driving since then, not held for the robot's safety (progress_timeout_s)
    # held for the robot's safety since then, by the hold's reason (safety_hold_timeout_s)
    safety_held_s: dict[str, float] = field(default_factory=dict)
    safety_hold: tuple[str, str] = ("", "")  # the hold of the last check (reason, what said so)
    ended_at: float | None = None
    held_since: float | None = None         # the collision monitor has stopped this goal's commands since
    held: bool = False                      # the current blocked episode is the monitor's hold
    hold_began_at: float | None = None      # first hold of the series (cleared once the robot leaves the place)
    hold_began_xy: tuple[float, float] = (math.nan, math.nan)
    recoveries: int = 0                     # recoveries started in the current series of holds
    recovery: RecoveryBehaviour | None = None  # the one running (state recovering)
    recovery_started: float = 0.0
    recovery_held_since: float | None = None  # the monitor has stopped the recovery's commands since
    spin_tried_at: float | None = None      # the hold (its held_since) the early turn was tried for
    pose_fresh_at: float = -math.inf        # the last lifecycle tick with a fresh pose
    reached_at: float | None = None         # the controller reached the goal on a pose not trusted yet
    edge: RecedingEdge | None = None        # the near edge of what blocks the path ahead, followed
    following: bool = False                 # it walks away ahead: the robot follows
    tracking: dict[str, Any] = field(default_factory=dict)

    @property
    def final(self) -> bool:
        return self.state in NAV_FINAL_STATES


class NavigatorService(Service):
    kind = "navigator"

    async def start(self) -> None:
        self.goal: Goal | None = None
        self.goal_id = 0
        self._map_key: tuple | None = None
        self._mapped: MappedObstacles | None = None
        self._last_feedback = -math.inf
        self._last_republish = -math.inf
        self._plan_stamp = 0.0  # the stamp of the last path published (the withdrawal's: the empty path)
        self._unmapped_cache: tuple[tuple[int, int] | None, np.ndarray] = (None, np.zeros((0, 2)))
        self._poses_received, self._pose_arrived_at = 0, -math.inf  # when the last pose arrived (whatever its stamp)
        self.pose_sub = self.bus.subscribe("pose", Pose, maxsize=1)
        self.amcl_sub = self.bus.subscribe("amcl/pose", Pose, maxsize=1)  # its covariance: the goal check
        self.tracking_sub = self.bus.subscribe("controller/status", TrackingStatus, maxsize=32)
        self.map_sub = self.bus.subscribe("map", OccupancyGridMsg, maxsize=1)
        self.obstacle_sub = self.bus.subscribe("costmap/obstacles", OccupancyGridMsg, maxsize=1)
        self.monitor_sub = self.bus.subscribe("collision_monitor/state", CollisionState, maxsize=1)
        self.scan_sub = self.bus.subscribe("scan", LaserScan, maxsize=1)
        fp = self.config.robot.footprint
        self.footprint = footprint_rect(fp.front_m, fp.rear_m, fp.half_width_m)
        self.bus.declare_queryable("goal", self._on_goal, request=GoalRequest)
        for key in ("goals", "refused", "succeeded", "failed", "cancelled", "replans", "blocked_events", "held_events",
                    "recoveries", "recoveries_refused", "follows"):
            self.health.set(key, 0)
        self.health.set("blocked_s", 0.0)
        self.health.set("state", "idle")
        self._hold_log = ChangeSummary(self.config.navigator.safety_hold_log_period_s)
        self.health.set("safety_hold", "")
        self.health.set("safety_hold_changes", 0)
        self.health.set("safety_hold_changes_unlogged", 0)

    # --- lifecycle -----------------------------------------------------------------------------
    def _transition(self, g: Goal, state: str, reason: str = "", detail: str = "") -> None:
        previous = g.state
        now = self.clock.now()
        if g.blocked_since is not None and state not in ("blocked", "replanning"):
            g.blocked_total_s += now - g.blocked_since
            self.health.set("blocked_s", round(float(self.health.counters.get("blocked_s", 0.0)) + now - g.blocked_since, 3))
            g.blocked_since = None
        g.state, g.reason, g.detail = state, reason, detail
        if previous == "recovering":
            g.recovery = None
            self._publish_recovery_command(g, 0.0, 0.0, "")  # the recovery's last command was a motion
        if state in NAV_FINAL_STATES:
            g.ended_at = now
            self.health.inc(state)
            if self._hold_log.pending():  # the goal's last changes of hold, not left for the next goal's line
                self._log_hold_summary(g, now)
            if g.safety_hold[0]:
                self.health.set("safety_hold", "")
        if g is self.goal:
            self.health.set("state", state)
        self.log.info("nav_state", goal_id=g.goal_id, state=state, previous=previous, reason=reason, detail=detail)
        self.bus.publish("nav/status", NavStatus(stamp=now, goal_id=g.goal_id, state=state, previous=previous, reason=reason,
                                                 detail=detail, distance_left_m=float(self._distance_left(g)),
                                                 elapsed_s=float(now - g.accepted_at), replans=g.replans))

    def _end(self, g: Goal, state: str, reason: str = "", detail: str = "") -> None:
        if g.final:
            return
        if g.path is not None and state != "succeeded":
            self._withdraw_path(g)
        self._transition(g, state, reason, detail)
        self._publish_feedback(g)

    # --- paths ---------------------------------------------------------------------------------
    def _drive(self, g: Goal, points: np.ndarray) -> None:
        """Publish ``points`` as the path of goal ``g`` (the controller starts tracking it)."""
        g.held, g.held_since = False, None
        g.path = np.ascontiguousarray(points, dtype=np.float64)
        g.progress = 0
        g.path_length_m = float(np.sum(np.hypot(*np.diff(g.path, axis=0).T))) if len(g.path) > 1 else 0.0
        g.path_msg = Path(stamp=self.clock.now(), frame_id="map", points=g.path, goal_id=g.goal_id, goal_theta=g.theta)
        self._restart_progress(g, self.clock.now(), math.inf)  # a new path: its progress counts from now
        self.bus.publish("path", g.path_msg)
        self._plan_stamp = g.path_msg.stamp
        self._last_republish = self.clock.now()

    def _withdraw_path(self, g: Goal) -> None:
        """The empty path: the controller stops and drops the goal's path, and the arbiter refuses
        every nav command of an older path from now on (a command in flight, its held last one)."""
        g.path_msg = None
        withdrawal = Path(stamp=self.clock.now(), frame_id="map", points=np.zeros((0, 2)), goal_id=g.goal_id)
        self._plan_stamp = withdrawal.stamp
        self.bus.publish("path", withdrawal)

    def _remaining(self, g: Goal, pose: Pose) -> np.ndarray:
        """The rest of the held path from where the robot is."""
        assert g.path is not None
        rest = g.path[min(g.progress + 1, len(g.path) - 1):]
        return np.vstack([[pose.x, pose.y], rest])

    def _update_progress(self, g: Goal, pose: Pose) -> None:
        if g.path is None or len(g.path) == 0:
            return
        # the nearest point ahead, within a window so a path passing near itself is not cut short
        lo = g.progress
        hi = min(len(g.path), lo + 12)
        d = np.hypot(g.path[lo:hi, 0] - pose.x, g.path[lo:hi, 1] - pose.y)
        g.progress = lo + int(np.argmin(d))

    def _distance_left(self, g: Goal) -> float:
        """Along the path from the robot's projection on it (near the progress index) to the end,
        plus the robot's distance to that projection."""
        pose = self.pose_sub.latest()
        if g.path is None or len(g.path) == 0:
            if pose is None:
                return 0.0
            return math.hypot(g.x - pose.x, g.y - pose.y)
        p = g.path
        i = min(g.progress, len(p) - 1)
        if pose is None or len(p) == 1:
            return float(np.sum(np.hypot(*np.diff(p[i:], axis=0).T))) if len(p) - i > 1 else 0.0
        lo, hi = max(0, i - 1), min(len(p) - 1, i + 2)
        best = (math.inf, 0.0)
        for k in range(lo, hi):
            a, b = p[k], p[k + 1]
            ab = b - a
            L2 = float(ab @ ab)
            t = 0.0 if L2 == 0.0 else min(1.0, max(0.0, float((pose.x - a[0]) * ab[0] + (pose.y - a[1]) * ab[1]) / L2))
            q = a + t * ab
            d = math.hypot(pose.x - q[0], pose.y - q[1])
            rest = math.hypot(*(b - q)) + (float(np.sum(np.hypot(*np.diff(p[k + 1:], axis=0).T))) if len(p) - k > 2 else 0.0)
            if d < best[0]:
                best = (d, rest)
        return best[0] + best[1]

    # --- pose, map and obstacles ---------------------------------------------------------------
    def _fresh_pose(self) -> tuple[Pose | None, str]:
        pose = self.pose_sub.latest()
        if pose is None:
            return None, "no pose in map received yet (is the robot localized?)"
        if pose.frame_id != "map":
            return None, f"the newest pose is in frame {pose.frame_id!r}, not 'map'"
        age = self.clock.now() - pose.stamp
        if age > self.config.navigator.max_pose_age_s:
            return None, f"the newest pose is {age:.2f} s old (limit {self.config.navigator.max_pose_age_s} s)"
        return pose, ""

    async def _take_map(self) -> bool:
        """Take a new map if one came; True when its content differs from the one we had."""
        msg = self.map_sub.latest()
        if msg is None:
            return False
        key = grid_msg_key(msg)
        if key == self._map_key:
            return False
        try:
            grid = msg_to_grid(msg)
            mapped = await asyncio.to_thread(mapped_obstacles, grid, self.config.planner)
        except ValueError as exc:
            self.health.error(f"map {msg.name!r} unusable: {exc}")
            self._map_key = key
            return False
        first = self._map_key is None
        self._map_key, self._mapped = key, mapped
        return not first

    def _layer_fresh(self) -> bool:
        """An obstacle layer in ``map`` younger than ``planner.max_obstacle_age_s`` is at hand."""
        msg = self.obstacle_sub.latest()
        return msg is not None and msg.frame_id == "map" and self.clock.now() - msg.stamp <= self.config.planner.max_obstacle_age_s

    def _unmapped_obstacles(self) -> np.ndarray:
        msg = self.obstacle_sub.latest()
        if msg is None or msg.frame_id != "map":
            return np.zeros((0, 2))
        if self.clock.now() - msg.stamp > self.config.planner.max_obstacle_age_s:
            return np.zeros((0, 2))
        key = (id(msg), id(self._mapped))
        if self._unmapped_cache[0] == key:  # one layer is checked at every cycle until the next comes
            return self._unmapped_cache[1]
        try:
            pts = obstacle_points(msg_to_grid(msg), occupied_pct=self.config.planner.obstacle_occupied_pct)
        except ValueError as exc:
            self.health.error(f"obstacle layer unusable: {exc}")
            return np.zeros((0, 2))
        pts = self._mapped.unmapped(pts) if self._mapped is not None else pts
        self._unmapped_cache = (key, pts)
        return pts

    def _blocked_ahead(self, g: Goal, pose: Pose, points: np.ndarray | None = None, start: int | None = None):
        return self._blockers(g, pose, points, start)[0]

    def _blockers(self, g: Goal, pose: Pose, points: np.ndarray | None = None,
                  start: int | None = None) -> tuple[tuple[int, float] | None, np.ndarray]:
        """The first blocked point of the path ahead (index, distance) or None, and the obstacle
        points in the way."""
        p = g.path if points is None else points
        if p is None:
            return None, np.zeros((0, 2))
        obs = self._unmapped_obstacles()
        fp = self.config.robot.footprint
        return path_blockers(p, g.progress if start is None else start, obs, footprint=(fp.front_m, fp.rear_m, fp.half_width_m),
                             margin_m=self.config.navigator.blocked_margin_m,
                             lookahead_m=self.config.navigator.blocked_lookahead_m, robot_xy=(pose.x, pose.y))

    def _walks_away(self, g: Goal, now: float, hit: tuple[int, float], blockers: np.ndarray) -> bool:
        """What blocks the path ahead walks away along it at ``navigator.follow_min_speed_mps``
        or faster, followed for ``follow_window_s`` (``amrd.navigation.blockers.RecedingEdge``),
        and the robot could drive a window at its top speed before the monitor's slow-down zone
        (``collision_monitor.slowdown_ahead_m``) reached them."""
        nc = self.config.navigator
        if nc.follow_min_speed_mps <= 0 or g.path is None or len(g.path) < 2 or len(blockers) == 0:
            return False
        # only with room to learn that they stopped (a window at the top speed) and still be short
        # of the monitor's slow-down zone: someone who cuts in close and stops is waited for
        room_m = self.config.collision_monitor.slowdown_ahead_m + self.config.controller.max_linear_speed_mps * nc.follow_window_s
        p = g.path
        i = min(hit[0], len(p) - 1)
        a, b = (p[i], p[i + 1]) if i + 1 < len(p) else (p[i - 1], p[i])
        heading = math.atan2(b[1] - a[1], b[0] - a[0])
        if g.edge is None:
            g.edge = RecedingEdge(nc.follow_window_s)
        speed = g.edge.observe(now, near_edge(p[i], heading, blockers), heading)
        following = speed is not None and speed >= nc.follow_min_speed_mps and hit[1] >= room_m
        if following and not g.following and speed is not None:
            self.health.inc("follows")
            self.log.info("following", goal_id=g.goal_id, speed_mps=round(speed, 2), ahead_m=round(hit[1], 2))
        g.following = following
        return following

    @staticmethod
    def _lost_edge(g: Goal) -> None:
        """The path ahead is clear: nothing is followed."""
        if g.edge is not None:
            g.edge.clear()
        g.following = False

    def _another_obstacle(self, g: Goal, now: float, points: np.ndarray, *, ahead: bool = True) -> None:
        """The path ahead is blocked by ``points``: restart the waits whose obstacle moved off
        (``amrd.navigation.blockers``); ``ahead``: the current episode's too."""
        if ahead and g.ahead.observe(now, points):
            self.log.info("blocker_moved", goal_id=g.goal_id, wait="replan_after", points=len(points))
        if g.no_way.observe(now, points):
            self.log.info("blocker_moved", goal_id=g.goal_id, wait="blocked_timeout", points=len(points),
                          restarts=g.no_way.restarts)

    # --- planning ------------------------------------------------------------------------------
    async def _plan(self, g: Goal, start_xy: tuple[float, float], *, use_obstacles: bool | None = None) -> dict[str, Any]:
        """The planner's reply (``ok: false`` with a reason when it refused or could not be asked)."""
        if use_obstacles is None:
            use_obstacles = self.config.navigator.plan_with_obstacles
        req = PlanRequest(start=(float(start_xy[0]), float(start_xy[1])), goal=(g.x, g.y),
                          use_obstacles=bool(use_obstacles), goal_id=g.goal_id)
        for _attempt in range(5):
            try:
                reply = await self.bus.query("plan", req, timeout=self.config.navigator.plan_timeout_s)
            except Exception as exc:  # the bus names a timeout or a missing planner
                return {"ok": False, "reason": "no_planner", "error": f"plan query failed: {exc}"}
            if not reply.get("ok"):
                return {"ok": False, "reason": str(reply.get("reason") or "no_path"), "error": str(reply.get("error") or "refused")}
            try:
                PlanReply.from_wire(reply)
            except DecodeError as exc:
                return {"ok": False, "reason": "no_planner", "error": f"the planner's reply is malformed: {exc}"}
            key = reply.get("map_key")
            if self._map_key is None or key is None or _same_key(key, self._map_key):
                return reply
            await self.clock.sleep(0.2)  # the planner has not built the newest map yet
        return reply

    # --- goal queryable --------------------------------------------------------------------------
    async def _on_goal(self, request: GoalRequest) -> GoalReply | Refusal:
        if request.op == "set":
            reply = await self._set_goal(request)
            if isinstance(reply, Refusal):
                self.health.inc("refused")
                self.log.info("goal_refused", reason=reply.reason, error=reply.error)
            return reply
        if request.op == "cancel":
            return self._cancel()
        return self._status()

    async def _set_goal(self, request: GoalRequest) -> GoalReply | Refusal:
        assert request.x is not None and request.y is not None  # GoalRequest checks a set has both
        x, y, theta = request.x, request.y, request.theta
        pose, why = self._fresh_pose()
        if pose is None:
            return _refuse("stale_pose" if "old" in why else "no_pose", why)
        await self._take_map()
        self.goal_id += 1
        moved_m = self.config.navigator.blocker_moved_m
        g = Goal(self.goal_id, x, y, theta, accepted_at=self.clock.now(), no_way=BlockerClock(moved_m),
                 ahead=BlockerClock(moved_m))
        self.health.inc("goals")
        self._transition(g, "accepted")
        self._transition(g, "planning")
        reply = await self._plan(g, (pose.x, pose.y))
        held_by = None
        if not reply.get("ok") and reply["reason"] in _WAITABLE and self.config.navigator.plan_with_obstacles:
            # no way round what the LiDAR sees now, but a way on the map: the goal is taken and
            # waits (blocked) for the way to open, as a goal blocked on the way would
            static = await self._plan(g, (pose.x, pose.y), use_obstacles=False)
            if static.get("ok"):
                held_by, reply = reply, static
        if not reply.get("ok"):
            self._transition(g, "failed", reply["reason"], reply["error"])
            return _refuse(reply["reason"], reply["error"])
        previous = self.goal
        if previous is not None and not previous.final:
            self._end(previous, "cancelled", "preempted", f"preempted by goal {g.goal_id}")
        self.goal = g
        if held_by is None:
            self._drive(g, np.asarray(reply["points"], dtype=np.float64))
            self._transition(g, "driving")
        else:
            now = self.clock.now()
            g.path = np.asarray(reply["points"], dtype=np.float64)  # held: checked for the way to open
            g.path_length_m = float(reply["path_length_m"])
            g.blocked_since, g.wait_base_s = now, g.blocked_total_s
            g.wait_began_xy = (pose.x, pose.y)
            blockers = self._blockers(g, pose, start=0)[1]
            g.no_way.start(now, blockers)
            g.ahead.start(now, blockers)
            g.no_path_xy = (pose.x, pose.y)
            g.next_retry = now + self.config.navigator.retry_period_s
            g.blocked_events += 1
            self.health.inc("blocked_events")
            self._withdraw_path(g)
            self._transition(g, "blocked", "no_path", held_by["error"])
        self._publish_feedback(g)
        self.log.info("goal_accepted", goal_id=g.goal_id, x=x, y=y, length_m=round(float(reply["path_length_m"]), 3),
                      planning_time_s=round(float(reply["planning_time_s"]), 4), obstacles=reply.get("used_obstacles"))
        return GoalReply(goal_id=g.goal_id, path_length_m=float(reply["path_length_m"]),
                         planning_time_s=float(reply["planning_time_s"]), points=len(reply["points"]), goal=list(reply["goal"]),
                         goal_snapped=bool(reply["goal_snapped"]), start_snapped=bool(reply["start_snapped"]),
                         clearance=str(reply["clearance"]), state=g.state)

    def _cancel(self) -> GoalReply:
        g = self.goal
        if g is None or g.final:
            return GoalReply(cancelled=False, goal_id=None, state=g.state if g is not None else "idle")
        self._end(g, "cancelled", "cancelled", "cancelled on request")
        return GoalReply(cancelled=True, goal_id=g.goal_id, state=g.state)

    def _status(self) -> GoalReply:
        g = self.goal
        out = GoalReply(has_map=self._map_key is not None, has_pose=self.pose_sub.latest() is not None, goal_id=None, state="idle")
        if g is not None:
            end = g.ended_at if g.ended_at is not None else self.clock.now()
            blocked = g.blocked_total_s + (self.clock.now() - g.blocked_since if g.blocked_since is not None else 0.0)
            out = dataclasses.replace(out, goal_id=g.goal_id, goal=[g.x, g.y, g.theta], state=g.state, reason=g.reason,
                                      detail=g.detail, distance_left_m=float(self._distance_left(g)),
                                      elapsed_s=float(end - g.accepted_at), replans=g.replans, blocked_s=float(blocked),
                                      path_length_m=float(g.path_length_m))
        return out

    def _publish_feedback(self, g: Goal) -> None:
        now = self.clock.now()
        self._last_feedback = now
        blocked = g.blocked_total_s + (now - g.blocked_since if g.blocked_since is not None else 0.0)
        end = g.ended_at if g.ended_at is not None else now
        self.bus.publish("nav/feedback", NavFeedback(stamp=now, goal_id=g.goal_id, state=g.state,
                                                     distance_left_m=float(self._distance_left(g)),
                                                     elapsed_s=float(end - g.accepted_at), speed_mps=float(g.speed_mps),
                                                     replans=g.replans, blocked_s=float(blocked)))

    # --- one cycle -------------------------------------------------------------------------------
    async def _take_tracking(self, g: Goal) -> None:
        while self.tracking_sub.pending():
            st = await self.tracking_sub.get(timeout=1.0)
            if st.goal_id != g.goal_id or g.path_msg is None or st.stamp < g.path_msg.stamp:
                continue  # another goal's, or from before the path now driven
            g.speed_mps = float(st.speed_mps)
            g.tracking = {"state": st.state, "reason": st.reason}
            if g.state != "driving":
                continue
            if st.state == "reached":
                await self._check_goal(g, self.clock.now())
                return
            if st.state == "failed":
                reason = "controller"
                if "untrusted" in st.reason:
                    # poses still coming (one within controller.stale_pose_s), each too old or too
                    # uncertain: say which; none: the localization is gone
                    arriving = self.clock.now() - self._pose_arrived_at <= self.config.controller.stale_pose_s
                    reason = distrust_kind(st.reason) if arriving else "pose_lost"
                self._end(g, "failed", reason, st.reason)
                return

    async def step(self) -> None:
        if self.pose_sub.received != self._poses_received:
            self._poses_received, self._pose_arrived_at = self.pose_sub.received, self.clock.now()
        g = self.goal
        map_changed = await self._take_map()
        if g is None or g.final:
            return
        await self._take_tracking(g)
        if g.final:
            return
        now = self.clock.now()
        nc = self.config.navigator
        if g.reached_at is not None and g.state == "driving":
            await self._check_goal(g, now)  # stopped at the goal, waiting for a pose to trust
            if g is self.goal and not g.final and now - self._last_feedback >= 1.0 / nc.feedback_rate_hz:
                self._publish_feedback(g)
            return
        pose, _why = self._fresh_pose()
        if pose is not None:
            g.pose_fresh_at = now
        if pose is not None and g.state in ("driving", "blocked"):
            self._update_progress(g, pose)
        if map_changed and g.state in ("driving", "blocked"):
            await self._replan(g, "map_changed", "the map changed")
        stuck = self._progress_verdict(g, now) if g.state == "driving" else None
        if stuck is not None:
            self._end(g, "failed", *stuck)
        elif g.state == "driving" and pose is not None and (held_for := self._held_for(g, pose, now)) < nc.held_stop_blocked_s \
                and held_for >= nc.recovery_spin_after_held_s and g.spin_tried_at != g.held_since:
            # a short hold facing away from the path: the turn in place the controller needs anyway
            g.spin_tried_at = g.held_since
            self._start_recovery(g, pose, now, allow_backup=False)
        elif g.state == "driving" and pose is not None and self._held_for(g, pose, now) >= nc.held_stop_blocked_s:
            assert g.hold_began_at is not None
            if now - g.hold_began_at >= nc.blocked_timeout_s:
                self._end(g, "failed", "blocked", f"held by the collision monitor for {now - g.hold_began_at:.0f} s without getting "
                          f"away: {self._hold_reason()}")
            elif self._start_recovery(g, pose, now):
                pass
            else:
                g.blocked_since, g.clear_since, g.blocked_events, g.held = now, None, g.blocked_events + 1, True
                g.next_retry = now + nc.replan_after_s
                g.speed_mps = 0.0
                self.health.inc("blocked_events")
                self.health.inc("held_events")
                self._withdraw_path(g)
                self._transition(g, "blocked", "held", f"the collision monitor held the commands for {now - (g.held_since or now):.1f} s: "
                                 f"{self._hold_reason()}")
        elif g.state == "driving" and pose is not None:
            if g.no_way.running and math.hypot(pose.x - g.no_path_xy[0], pose.y - g.no_path_xy[1]) > nc.blocked_lookahead_m:
                g.no_way.stop()  # the way did open: the robot got past where it found none
            if g.wait_base_s is not None and math.hypot(pose.x - g.wait_began_xy[0], pose.y - g.wait_began_xy[1]) > nc.blocked_lookahead_m:
                g.wait_base_s = None
            hit, blockers = self._blockers(g, pose)
            if hit is None:
                self._lost_edge(g)
            elif self._walks_away(g, now, hit, blockers):
                hit = None  # someone walking ahead the way the robot goes: followed, not waited for
            if hit is not None:
                self._another_obstacle(g, now, blockers, ahead=False)  # (a new episode starts its own)
            if hit is not None and g.no_way.elapsed(now) >= nc.blocked_timeout_s:
                # the way opened and closed again (a flickering edge, someone standing in the way)
                # on the same obstacle, without the robot getting past: as long without a way
                # round as a blocked robot waits
                self._end(g, "failed", "blocked", f"no way round the obstacle for {g.no_way.elapsed(now):.0f} s "
                          f"(the way ahead opened and closed again on the same obstacle): an obstacle {hit[1]:.2f} m ahead on the path")
            elif hit is not None:
                g.ahead.stop()
                g.ahead.start(now, blockers)
                if g.wait_base_s is None:
                    g.wait_base_s, g.wait_began_xy = g.blocked_total_s, (pose.x, pose.y)
                g.blocked_since, g.clear_since, g.blocked_events = now, None, g.blocked_events + 1
                g.speed_mps = 0.0
                self.health.inc("blocked_events")
                self._withdraw_path(g)
                self._transition(g, "blocked", "obstacle", f"an obstacle {hit[1]:.2f} m ahead on the path")
            elif g.path_msg is not None and now - self._last_republish >= nc.path_republish_s:
                self.bus.publish("path", g.path_msg)
                self._last_republish = now
        elif g.state == "blocked" and pose is not None:
            await self._while_blocked(g, pose, now)
        elif g.state == "recovering":
            await self._while_recovering(g, pose, now)
        elif g.state == "blocked" and g.blocked_since is not None and now - max(g.blocked_since, g.pose_fresh_at) > nc.blocked_timeout_s:
            # held with the path withdrawn, so the controller is not watching the pose: we do (a
            # pose late at the one tick the wait runs out is not a lost pose: it counts from the last fresh one)
            since = max(g.blocked_since, g.pose_fresh_at)
            self._end(g, "failed", "pose_lost", f"blocked with no fresh pose for {now - since:.0f} s: {_why}")
        if g is self.goal and not g.final and now - self._last_feedback >= 1.0 / nc.feedback_rate_hz:
            self._publish_feedback(g)

    def _goal_distrust(self, now: float) -> tuple[Pose | None, str]:
        """The newest pose and why it cannot be trusted for declaring the goal reached ('' when
        it can): the controller's rule (in ``map``, younger than ``controller.stale_pose_s``,
        heading std within ``controller.max_heading_std_rad``) with the position std within
        what AMCL calls localized (``amcl.localized_max_std_xy_m``): arriving is a claim about
        where the robot is."""
        pose = self.pose_sub.latest()
        if pose is None:
            return None, "no pose"
        amcl = self.amcl_sub.latest()
        cov = amcl.covariance if amcl is not None else pose.covariance
        c = self.config.controller
        return pose, pose_distrust(pose.stamp, pose.frame_id, cov, now, stale_pose_s=c.stale_pose_s,
                                   max_position_std_m=self.config.amcl.localized_max_std_xy_m,
                                   max_heading_std_rad=c.max_heading_std_rad)

    async def _check_goal(self, g: Goal, now: float) -> None:
        """The controller reached the goal: ``succeeded`` on a trusted pose. On an untrusted one
        the robot waits at the goal (the controller has stopped it) up to ``goal_check_wait_s``;
        trusted again there -> ``succeeded``, or, if the trusted pose is no longer within
        ``tracker.goal_tolerance_m`` of the goal (AMCL corrected it), a replan from there; still
        untrusted -> ``failed`` (reason ``not_localized``)."""
        nc = self.config.navigator
        pose, why = self._goal_distrust(now)
        if g.reached_at is None:
            if not why:
                self._end(g, "succeeded")
                return
            g.reached_at = now
            self.log.warning("goal_reached_untrusted", goal_id=g.goal_id, reason=why)
            return
        waited = now - g.reached_at
        if why or pose is None:
            if waited >= nc.goal_check_wait_s:
                # a pose that stopped coming (a starved machine) is not a robot that is lost
                reason = POSE_STALE if distrust_kind(why) == POSE_STALE else NOT_LOCALIZED
                self._end(g, "failed", reason, f"the controller reached the goal, but the pose stayed untrusted "
                          f"for {waited:.1f} s: {why}")
            return
        g.reached_at = None
        off = math.hypot(pose.x - g.x, pose.y - g.y)
        self.log.info("goal_pose_trusted", goal_id=g.goal_id, after_s=round(waited, 3), off_goal_m=round(off, 3))
        if off <= self.config.tracker.goal_tolerance_m:
            self._end(g, "succeeded")
        else:
            await self._replan(g, "relocalized", f"the pose trusted again at the goal is {off:.2f} m from it")

    @staticmethod
    def _restart_progress(g: Goal, now: float, left: float) -> None:
        g.progress_at, g.progress_left_m, g.progress_tick = now, left, now
        g.unheld_s = 0.0
        g.safety_held_s = {}

    def _safety_hold(self, g: Goal, now: float) -> tuple[str, str]:
        """Whether the robot is held for its own safety now, and why: (``pose_stale`` /
        ``not_localized``, the reason) when the pose fails the controller's rule (the controller
        stops the wheels on it: judged here at the navigator's own time, and as the controller's
        status said it at its time), (``monitor_blind``, its reason) when the collision monitor
        stops this goal's commands for a stale scan; ('', '') when it is not held so."""
        c = self.config.controller
        pose = self.pose_sub.latest()
        if pose is None:
            why = "no pose"
        else:
            amcl = self.amcl_sub.latest()
            cov = amcl.covariance if amcl is not None else pose.covariance
            why = pose_distrust(pose.stamp, pose.frame_id, cov, now, stale_pose_s=c.stale_pose_s,
                                max_position_std_m=c.max_position_std_m, max_heading_std_rad=c.max_heading_std_rad)
        said = str(g.tracking.get("reason") or "")
        if not why and said.startswith("holding:"):
            why = said.removeprefix("holding:").strip()
        if why:
            return distrust_kind(why), why
        m = self.monitor_sub.latest()
        if (m is not None and m.state == "stopped" and m.zone == "blind" and m.goal_id in (0, g.goal_id)
                and now - m.stamp <= max(1.0, 2.0 / self.config.collision_monitor.state_rate_hz)):
            return "monitor_blind", m.reason
        return "", ""

    def _log_safety_hold(self, g: Goal, hold: tuple[str, str], now: float) -> None:
        """The first change of the hold is logged at once; a hold that flickers (poses late by
        about controller.stale_pose_s on a starved machine) is summarised once a
        navigator.safety_hold_log_period_s: changes counted, and the states they went into."""
        limiter = self._hold_log
        if hold[0] != g.safety_hold[0]:
            self.health.set("safety_hold", hold[0])
            if limiter.change(now, hold[0] or "none"):
                unlogged, into = limiter.take(now)
                self.log.info("safety_hold", goal_id=g.goal_id, hold=hold[0] or "none", was=g.safety_hold[0] or "none",
                              reason=hold[1], **({"changes_unlogged": unlogged, "into": into} if unlogged else {}))
            self.health.set("safety_hold_changes", limiter.changes)
            self.health.set("safety_hold_changes_unlogged", limiter.pending())
        elif limiter.due(now):
            self._log_hold_summary(g, now)

    def _log_hold_summary(self, g: Goal, now: float) -> None:
        unlogged, into = self._hold_log.take(now)
        self.health.set("safety_hold_changes_unlogged", 0)
        self.log.info("safety_hold_summary", goal_id=g.goal_id, changes=unlogged, into=into, hold=g.safety_hold[0] or "none",
                      reason=g.safety_hold[1], held_s={k: round(v, 1) for k, v in g.safety_held_s.items()},
                      period_s=self._hold_log.period_s)

    def _progress_verdict(self, g: Goal, now: float) -> tuple[str, str] | None:
        """Nav2's progress checker, on the time the robot could drive: (reason, detail) to fail
        the goal with, None while it goes on. Time held for the robot's own safety
        (``_safety_hold``: the wheels stopped on an untrusted pose or a blind monitor) is not
        counted against ``progress_timeout_s`` (``no_progress``) but against
        ``safety_hold_timeout_s`` (failed with the hold's reason): a starved machine whose
        poses keep going stale ends its goal saying so. Turning to the goal heading is progress."""
        nc = self.config.navigator
        left = self._distance_left(g)
        dt = now - g.progress_tick if g.progress_tick is not None else 0.0
        g.progress_tick = now
        said = str(g.tracking.get("reason") or "")
        hold = self._safety_hold(g, now)
        self._log_safety_hold(g, hold, now)
        g.safety_hold = hold
        if left <= g.progress_left_m - nc.progress_min_m or (said and not said.startswith("holding:")):
            self._restart_progress(g, now, left)
            return None
        if hold[0]:
            g.safety_held_s[hold[0]] = g.safety_held_s.get(hold[0], 0.0) + max(0.0, dt)
        else:
            g.unheld_s += max(0.0, dt)
        held_s = sum(g.safety_held_s.values())
        holds = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(g.safety_held_s.items(), key=lambda kv: -kv[1]))
        if held_s >= nc.safety_hold_timeout_s:
            reason = max(g.safety_held_s, key=lambda k: g.safety_held_s[k])
            return reason, (f"held for the robot's safety {held_s:.1f} s in all without getting {nc.progress_min_m:g} m nearer "
                            f"({holds}; last: {hold[1] or 'trusted again'})")
        if g.unheld_s > nc.progress_timeout_s:
            return "no_progress", (f"driving without getting {nc.progress_min_m:g} m nearer in {nc.progress_timeout_s:g} s "
                                   f"({said or 'no reason from the controller'})" + (f"; held besides: {holds}" if holds else ""))
        return None

    def _hold_reason(self) -> str:
        m = self.monitor_sub.latest()
        return m.reason if m is not None and m.reason else "stopped"

    def _held_for(self, g: Goal, pose: Pose, now: float) -> float:
        """How long the collision monitor has stopped this goal's commands (stop zone or
        approach), 0 when it does not; keeps the series of holds (``hold_began_*``) until the
        robot has left the place where it began."""
        nc = self.config.navigator
        if g.hold_began_at is not None and math.hypot(pose.x - g.hold_began_xy[0], pose.y - g.hold_began_xy[1]) > nc.blocked_lookahead_m:
            g.hold_began_at, g.recoveries = None, 0
        m = self.monitor_sub.latest()
        holding = (m is not None and m.state == "stopped" and m.zone in ("stop", "approach") and m.source == "nav"
                   and m.goal_id == g.goal_id and now - m.stamp <= max(1.0, nc.held_stop_blocked_s))
        if not holding:
            g.held_since = None
            return 0.0
        if g.held_since is None:
            g.held_since = now
        if g.hold_began_at is None:
            g.hold_began_at, g.hold_began_xy = now, (pose.x, pose.y)
        return now - g.held_since

    async def _while_blocked(self, g: Goal, pose: Pose, now: float) -> None:
        nc = self.config.navigator
        if g.held:
            # the monitor's hold: its stop is not visible while the path is withdrawn (nothing to
            # judge), so the robot waits replan_after_s and plans again from where it is
            if now >= g.next_retry:
                await self._replan(g, "held", "held by the collision monitor")
            return
        if not self._layer_fresh():
            # no fresh obstacle layer: "nothing ahead" would be blindness, not a clear way
            g.clear_since = None
            assert g.blocked_since is not None
            if now - g.blocked_since >= nc.blocked_timeout_s:
                self._end(g, "failed", "blocked", f"blocked with no fresh obstacle layer for {now - g.blocked_since:.0f} s")
            return
        here_s = (g.blocked_total_s + now - g.blocked_since - g.wait_base_s
                  if g.wait_base_s is not None and g.blocked_since is not None else 0.0)
        if here_s >= nc.blocked_max_wait_s:
            self._end(g, "failed", "blocked", f"blocked here for {here_s:.0f} s in all (blocked_max_wait_s) by "
                      f"obstacles that kept coming in the way, {g.blocked_events + g.ahead.restarts} in turn")
            return
        hit, blockers = self._blockers(g, pose)
        if hit is None:
            self._lost_edge(g)
        if hit is None or self._walks_away(g, now, hit, blockers):
            g.clear_since = now if g.clear_since is None else g.clear_since
            if now - g.clear_since >= nc.resume_after_clear_s:
                self._drive(g, self._remaining(g, pose))
                self._transition(g, "driving", "", "the path ahead is clear again")
            return
        g.clear_since = None
        g.ahead.start(now, blockers)  # (a goal taken blocked: the first obstacle seen on the path ahead)
        # another obstacle restarts the no-way clock only: a way blocked by one person after
        # another for replan_after_s is planned round (waiting for each held the robot for minutes
        # among five people walking loops)
        self._another_obstacle(g, now, blockers, ahead=False)
        if g.ahead.elapsed(now) >= nc.replan_after_s and now >= g.next_retry:
            await self._replan(g, "obstacle", "an obstacle stays on the path")

    # --- recovery (amrd.navigation.recovery) ----------------------------------------------------
    def _scan_points(self, now: float) -> tuple[np.ndarray | None, str]:
        """The newest scan's points in base_link, if it is as fresh as the collision monitor needs."""
        scan = self.scan_sub.latest()
        if scan is None:
            return None, "no scan received"
        if scan.frame_id != "laser":
            return None, f"the newest scan is in frame {scan.frame_id!r}, not 'laser'"
        age = now - (scan.stamp + scan.scan_time)
        if age > self.config.collision_monitor.max_scan_age_s:
            return None, f"the newest scan is {age:.2f} s old"
        m = self.config.robot.laser
        return scan_to_base(scan.angle, scan.range, m.x_m, m.y_m, m.theta_rad, scan.range_min, scan.range_max), ""

    def _start_recovery(self, g: Goal, pose: Pose, now: float, allow_backup: bool = True) -> bool:
        """Held by the monitor: start a recovery (turn toward the path, else back up unless not
        ``allow_backup``) when one is left and the monitor would pass it; False sends the goal on
        to the held ``blocked`` (or, for the early turn, keeps waiting)."""
        nc = self.config.navigator
        if g.recoveries >= nc.recovery_max_attempts or self.config.mcu.control_mode != "computer":
            return False  # (in mcu mode the MCU drives to points only: no turn in place, no reversing)
        points, why = self._scan_points(now)
        behaviour = None
        if points is not None:
            t = self.config.tracker
            lookahead = t.threshold_m if t.mode == "seed" else t.lookahead_m
            heading = path_heading((pose.x, pose.y), g.path[g.progress:], lookahead) if g.path is not None else None
            behaviour, why = choose_recovery(pose.xyt, heading, points, self.footprint, self.config.collision_monitor,
                                             spin_speed_radps=nc.recovery_spin_speed_radps,
                                             heading_tolerance_rad=nc.recovery_heading_tolerance_rad,
                                             backup_distance_m=nc.recovery_backup_distance_m,
                                             backup_speed_mps=nc.recovery_backup_speed_mps,
                                             spin_clearance_m=nc.recovery_spin_clearance_m, allow_backup=allow_backup)
        if behaviour is None and not allow_backup:
            return False  # no turn needed or none free: the hold goes on to held_stop_blocked_s
        if behaviour is None:
            self.health.inc("recoveries_refused")
            self.log.info("recovery_refused", goal_id=g.goal_id, reason=why)
            return False
        g.recoveries += 1
        g.recovery, g.recovery_started, g.recovery_held_since = behaviour, now, None
        g.held, g.held_since, g.speed_mps = False, None, 0.0
        self.health.inc("recoveries")
        self._withdraw_path(g)
        self._transition(g, "recovering", behaviour.name, f"recovery {g.recoveries} of {nc.recovery_max_attempts}: "
                         f"held by the collision monitor ({self._hold_reason()})")
        self._publish_recovery_command(g, *behaviour.velocity(), behaviour.name)
        return True

    def _publish_recovery_command(self, g: Goal, v: float, w: float, name: str) -> None:
        moving = v != 0.0 or w != 0.0
        # (path_stamp: the withdrawal's, the plan the recovery belongs to; the arbiter refuses the
        # arcs of the path withdrawn before it)
        self.bus.publish("cmd/vel/nav", VelocityCommand(stamp=self.clock.now(), v_mps=float(v), omega_radps=float(w), source="nav",
                                                        goal_id=g.goal_id, enabled=moving,
                                                        reason=f"recovery: {name}" if moving else "recovery over",
                                                        path_stamp=self._plan_stamp))

    async def _while_recovering(self, g: Goal, pose: Pose | None, now: float) -> None:
        """One step of the running recovery: its next command, or, once it is done (or must stop
        short), a replan from where the robot is."""
        nc = self.config.navigator
        b = g.recovery
        if b is None:  # over, the replan could not start (no fresh pose)
            if now - g.recovery_started > nc.blocked_timeout_s:
                self._end(g, "failed", "pose_lost", "recovering with no fresh pose")
            elif pose is not None:
                await self._replan(g, "recovery", "after the recovery")
            return
        points, why = self._scan_points(now)
        out: tuple[float, float] | str | None
        if pose is None:
            out = "no fresh pose"
        elif now - g.recovery_started > nc.recovery_timeout_s:
            out = f"not done in {nc.recovery_timeout_s:g} s" + (f" ({why})" if points is None else "")
        elif points is None:
            # a late scan (as the monitor, blind: stop) pauses the behaviour; its timeout bounds the wait
            self._publish_recovery_command(g, 0.0, 0.0, b.name)
            return
        else:
            out = b.command(pose.xyt, points, self.footprint, self.config.collision_monitor)
        m = self.monitor_sub.latest()
        if (m is not None and m.state == "stopped" and m.source == "nav" and m.goal_id == g.goal_id
                and m.stamp > g.recovery_started + 0.2):
            g.recovery_held_since = now if g.recovery_held_since is None else g.recovery_held_since
            if isinstance(out, tuple) and now - g.recovery_held_since >= 0.5 * nc.held_stop_blocked_s:
                out = f"the collision monitor stops it: {m.reason}"
        else:
            g.recovery_held_since = None
        if isinstance(out, tuple):
            self._publish_recovery_command(g, out[0], out[1], b.name)
            return
        self._publish_recovery_command(g, 0.0, 0.0, b.name)
        g.recovery = None
        detail = f"{b.name} done" if out is None else f"{b.name} stopped short: {out}"
        if isinstance(b, Spin) and isinstance(out, str) and pose is not None and points is not None:
            # the turn closed in on something as it went (Nav2's sequence: spin, then back up)
            backup = BackUp(pose.xyt, nc.recovery_backup_distance_m, nc.recovery_backup_speed_mps)
            if not backup.refusal(points, self.footprint, self.config.collision_monitor):
                self._transition(g, "recovering", backup.name, detail)
                g.recovery, g.recovery_started, g.recovery_held_since = backup, now, None
                self._publish_recovery_command(g, *backup.velocity(), backup.name)
                return
        self.log.info("recovery_over", goal_id=g.goal_id, behaviour=b.name, detail=detail)
        if pose is not None:
            await self._replan(g, "recovery", detail)

    async def _replan(self, g: Goal, reason: str, detail: str) -> None:
        """``replanning`` from the current pose; ``driving`` on the new path, else back to
        ``blocked`` (an obstacle: wait and retry) or ``failed``."""
        pose, why = self._fresh_pose()
        if pose is None:
            return  # no replan from a pose we do not have; the controller holds the wheels
        nc = self.config.navigator
        was_blocked = g.state == "blocked"
        if g.blocked_since is None and reason == "map_changed":
            self._withdraw_path(g)  # the old path may cross the new map's walls
        self._transition(g, "replanning", reason, detail)
        reply = await self._plan(g, (pose.x, pose.y))
        if g is not self.goal or g.final or g.state != "replanning":
            return  # cancelled or preempted meanwhile
        now = self.clock.now()
        if reply.get("ok"):
            points = np.asarray(reply["points"], dtype=np.float64)
            still = self._blocked_ahead(g, pose, points=points, start=0)
            if still is None:
                g.replans += 1
                self.health.inc("replans")
                self._drive(g, points)
                self._transition(g, "driving", "", f"replanned ({reason}): {float(reply['path_length_m']):.2f} m")
                return
            reply = {"ok": False, "reason": "no_path", "error": f"the new path is blocked too, {still[1]:.2f} m ahead"}
        if reason == "map_changed" and not was_blocked:
            self._end(g, "failed", reply["reason"], f"no path after the map changed: {reply['error']}")
            return
        if reply["reason"] not in _WAITABLE:
            self._end(g, "failed", reply["reason"], reply["error"])
            return
        if g.blocked_since is None:
            g.blocked_since = now
        if not g.no_way.running:
            g.no_way.start(now, self._blockers(g, pose)[1])
            g.no_path_xy = (pose.x, pose.y)
        if g.no_way.elapsed(now) >= nc.blocked_timeout_s:
            self._end(g, "failed", "blocked", f"no way round the obstacle for {g.no_way.elapsed(now):.0f} s: {reply['error']}")
            return
        g.next_retry = now + nc.retry_period_s
        self._transition(g, "blocked", "no_path", reply["error"])

    async def run(self) -> None:
        rate = Rate(self.clock, self.config.navigator.rate_hz)
        while True:
            await self.step()
            await rate.wait()

    async def stop(self) -> None:
        g = getattr(self, "goal", None)
        if g is None or g.final or self.bus.closed:
            return
        with contextlib.suppress(Exception):
            self._end(g, "failed", "navigator_stopped", "the navigator stopped")


def _refuse(reason: str, error: str) -> Refusal:
    return Refusal(error=error, reason=reason)


def _same_key(a, b) -> bool:
    """A map key from a msgpack reply (lists) against ours (tuples)."""
    def norm(k):
        return tuple(norm(v) for v in k) if isinstance(k, (list, tuple)) else k
    return norm(a) == norm(b)
