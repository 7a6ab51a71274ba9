"""``planner``: global path planning on the served map (seed §5.1-5.3).

Subscribes ``map`` (OccupancyGridMsg; a map equal to the current one is not rebuilt), ``pose``
(Pose in ``map``, the continuous pose) and ``nav/status`` (to report the controller's view).
At start it also asks the ``map`` queryable once, so it does not wait for the next publication.

Queryable ``goal``:

* ``{"op": "set", "x", "y", "theta"?}`` -> plans from the CURRENT pose in ``map`` and replies
  ``{"ok": true, "goal_id", "path_length_m", "planning_time_s", "points", "goal": [x, y],
  "goal_snapped", "start_snapped", "clearance"}`` (``preferred``: with the clearance margin,
  ``minimum``: on the bare inflation), then publishes ``path``. Refusals ``{"ok": false, "error",
  "reason"}`` with reason ``bad_request``, ``not_a_number``, ``no_map``, ``no_pose``,
  ``stale_pose``, ``outside_map``, ``goal_blocked`` (inside an obstacle or its inflation, after
  the optional snap within ``planner.goal_snap_radius_m``), ``start_outside_map``,
  ``start_blocked`` or ``no_path``. A refused goal leaves the active goal as it was.
* ``{"op": "cancel"}`` -> publishes an empty ``path`` for the active goal (the controller stops and
  reports ``aborted``).
* ``{"op": "status"}`` -> goal, state, path length, map and pose availability.

A new map while a goal is active replans from the current pose (same goal_id); if that fails the
empty path is published and the goal is dropped. The active path is republished every
``planner.path_republish_s`` so a restarted controller picks it up.

Planning runs in a worker thread (the numba kernels release the GIL): the loop keeps serving.
Health: maps, map_builds, goals, refused, planning_time_s, path_length_m, state.
"""

from __future__ import annotations

import asyncio
import math
import zlib
from typing import Any

import numpy as np

from ..maps.convert import msg_to_grid
from ..messages.types import NavStatus, OccupancyGridMsg, Path, Pose
from ..planning import GridPlanner, PlanningError, warm_up_kernels
from ..service import Service


def _number(v) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v)


class PlannerService(Service):
    kind = "planner"

    async def start(self) -> None:
        await asyncio.to_thread(warm_up_kernels)
        self.planner: GridPlanner | None = None
        self._map_key: tuple | None = None
        self._map_name = ""
        self.goal_id = 0
        self.active: dict[str, Any] | None = None  # goal_id, x, y, theta, path (Path), length, time
        self._plan_lock = asyncio.Lock()
        self.map_sub = self.bus.subscribe("map", OccupancyGridMsg, maxsize=1)
        self.pose_sub = self.bus.subscribe("pose", Pose, maxsize=1)
        self.status_sub = self.bus.subscribe("nav/status", NavStatus, maxsize=1)
        # the daemon's bus scope undeclares this and the subscriptions when the service stops
        self.bus.declare_queryable("goal", self._on_goal)
        for key in ("maps", "map_builds", "goals", "refused"):
            self.health.set(key, 0)
        self.health.set("state", "no_map")

    # --- map -----------------------------------------------------------------------------------
    async def _ask_map_once(self) -> None:
        try:
            reply = await self.bus.query("map", {}, timeout=2.0)
        except Exception as exc:  # nobody serves it yet: the periodic publication will come
            self.log.info("map_query_failed", error=str(exc))
            return
        if reply.get("ok") and isinstance(reply.get("map"), (bytes, bytearray)):
            try:
                await self._on_map(OccupancyGridMsg.decode(bytes(reply["map"])))
            except Exception as exc:
                self.health.error(f"map reply unusable: {exc}")

    async def _on_map(self, msg: OccupancyGridMsg) -> None:
        self.health.inc("maps")
        key = (msg.data.shape, msg.resolution, msg.origin_x, msg.origin_y, msg.origin_yaw,
               zlib.crc32(np.ascontiguousarray(msg.data).tobytes()))
        if key == self._map_key:
            return
        try:
            grid = msg_to_grid(msg)
            planner = await asyncio.to_thread(GridPlanner.from_config, grid, self.config.planner, self.config.robot)
        except (ValueError, TypeError) as exc:
            self.health.error(f"map {msg.name!r} rejected: {exc}")
            self.log.warning("map_rejected", name=msg.name, error=str(exc))
            return
        async with self._plan_lock:
            self.planner = planner
            self._map_key = key
            self._map_name = msg.name
            self.health.inc("map_builds")
            self.health.set("map", msg.name)
            self.health.set("state", "active" if self.active else "idle")
            self.log.info("map_ready", name=msg.name, shape=list(msg.data.shape))
            if self.active is not None:
                await self._replan_active()

    async def _replan_active(self) -> None:
        a = self.active
        assert a is not None and self.planner is not None
        pose = self.pose_sub.latest()
        if pose is None:
            return
        try:
            res = await asyncio.to_thread(self.planner.plan, (pose.x, pose.y), (a["x"], a["y"]))
        except PlanningError as exc:
            self.log.warning("replan_failed", goal_id=a["goal_id"], reason=exc.reason, error=str(exc))
            self.health.error(f"goal {a['goal_id']} dropped after a map change: {exc}")
            self._publish_empty(a["goal_id"])
            self.active = None
            self.health.set("state", "idle")
            return
        self._set_path(a, res)

    # --- goals ---------------------------------------------------------------------------------
    async def _on_goal(self, request: dict[str, Any]) -> dict[str, Any]:
        op = request.get("op")
        if op == "set":
            reply = await self._set_goal(request)
            if not reply["ok"]:
                self.health.inc("refused")
                self.log.info("goal_refused", reason=reply.get("reason"), error=reply["error"])
            return reply
        if op == "cancel":
            return self._cancel()
        if op == "status":
            return self._status()
        return self._refuse("bad_request", f"op must be set, cancel or status, got {op!r}")

    @staticmethod
    def _refuse(reason: str, error: str) -> dict[str, Any]:
        return {"ok": False, "reason": reason, "error": error}

    async def _set_goal(self, request: dict[str, Any]) -> dict[str, Any]:
        x, y = _number(request.get("x")), _number(request.get("y"))
        if x is None or y is None:
            return self._refuse("bad_request", f"goal needs numbers x and y, got x={request.get('x')!r}, y={request.get('y')!r}")
        theta = request.get("theta")
        if theta is not None:
            theta = _number(theta)
            if theta is None or not math.isfinite(theta):
                return self._refuse("not_a_number", f"theta must be a finite number or absent, got {request.get('theta')!r}")
        if not (math.isfinite(x) and math.isfinite(y)):
            return self._refuse("not_a_number", f"goal must be finite, got ({x}, {y})")
        if self.planner is None:
            return self._refuse("no_map", "no map received yet (is map_server running?)")
        pose = self.pose_sub.latest()
        if pose is None:
            return self._refuse("no_pose", "no pose in map received yet (is the robot localized?)")
        if pose.frame_id != "map":
            return self._refuse("no_pose", f"the newest pose is in frame {pose.frame_id!r}, not 'map'")
        age = self.clock.now() - pose.stamp
        if age > self.config.planner.max_pose_age_s:
            return self._refuse("stale_pose", f"the newest pose is {age:.2f} s old (limit {self.config.planner.max_pose_age_s} s)")
        async with self._plan_lock:
            planner = self.planner
            try:
                res = await asyncio.to_thread(planner.plan, (pose.x, pose.y), (x, y))
            except PlanningError as exc:
                return self._refuse(exc.reason, str(exc))
            self.goal_id += 1
            goal = {"goal_id": self.goal_id, "x": x, "y": y, "theta": theta}
            self.active = goal
            self._set_path(goal, res)
        self.health.inc("goals")
        self.log.info("goal_accepted", goal_id=self.goal_id, x=x, y=y, length_m=round(res.length_m, 3),
                      planning_time_s=round(res.planning_time_s, 4), snapped=res.goal_snapped)
        return {"ok": True, "goal_id": self.goal_id, "path_length_m": res.length_m, "planning_time_s": res.planning_time_s,
                "points": int(len(res.points)), "goal": [res.goal_xy[0], res.goal_xy[1]],
                "goal_snapped": res.goal_snapped, "start_snapped": res.start_snapped, "clearance": res.clearance}

    def _set_path(self, goal: dict[str, Any], res) -> None:
        msg = Path(stamp=self.clock.now(), frame_id="map", points=np.ascontiguousarray(res.points, dtype=np.float64),
                   goal_id=goal["goal_id"], goal_theta=goal["theta"])
        goal["path"] = msg
        goal["length_m"] = res.length_m
        goal["planning_time_s"] = res.planning_time_s
        self.bus.publish("path", msg)
        self.health.set("planning_time_s", round(res.planning_time_s, 5))
        self.health.set("path_length_m", round(res.length_m, 3))
        self.health.set("state", "active")

    def _publish_empty(self, goal_id: int) -> None:
        self.bus.publish("path", Path(stamp=self.clock.now(), frame_id="map", points=np.zeros((0, 2)), goal_id=goal_id))

    def _cancel(self) -> dict[str, Any]:
        a = self.active
        if a is None:
            return {"ok": True, "cancelled": False, "goal_id": None}
        self._publish_empty(a["goal_id"])
        self.active = None
        self.health.set("state", "idle")
        self.log.info("goal_cancelled", goal_id=a["goal_id"])
        return {"ok": True, "cancelled": True, "goal_id": a["goal_id"]}

    def _status(self) -> dict[str, Any]:
        a = self.active
        nav = self.status_sub.latest()
        out: dict[str, Any] = {"ok": True, "has_map": self.planner is not None, "map": self._map_name,
                               "has_pose": self.pose_sub.latest() is not None, "goal_id": None, "state": "idle"}
        if a is not None:
            out.update(goal_id=a["goal_id"], goal=[a["x"], a["y"], a["theta"]], state="active",
                       path_length_m=a.get("length_m"), planning_time_s=a.get("planning_time_s"))
        if nav is not None and (a is None or nav.goal_id == a["goal_id"]):
            out["nav"] = {"goal_id": nav.goal_id, "state": nav.state, "distance_left_m": nav.distance_left_m,
                          "reason": nav.reason}
        return out

    # --- loop ----------------------------------------------------------------------------------
    async def run(self) -> None:
        await self._ask_map_once()
        republish = self.config.planner.path_republish_s
        next_republish = self.clock.now() + republish
        while True:
            try:
                msg = await self.map_sub.get(timeout=self.clock.clock_to_wall(republish))
                await self._on_map(msg)
            except asyncio.TimeoutError:
                pass
            now = self.clock.now()
            if now >= next_republish:
                next_republish = now + republish
                a = self.active
                nav = self.status_sub.latest()
                if a is not None and nav is not None and nav.goal_id == a["goal_id"] and nav.state in ("reached", "failed", "aborted"):
                    self.active = None  # the controller finished it
                    self.health.set("state", "idle")
                elif a is not None and "path" in a:
                    self.bus.publish("path", a["path"])

