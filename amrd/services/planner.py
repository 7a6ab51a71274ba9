"""``planner``: the ``plan`` server -- global paths on the served map (seed §5.1-5.3), with or
without the obstacle layer.

Subscribes ``map`` (OccupancyGridMsg; a map equal to the current one is not rebuilt) and
``costmap/obstacles`` (the obstacle layer, OccupancyGridMsg in ``map``). At start it also asks
the ``map`` queryable once, so it does not wait for the next publication.

Queryable ``plan`` (request ``amrd.messages.queries.PlanRequest``):

* ``{"start": [x, y], "goal": [x, y], "use_obstacles": bool, "goal_id"?: int}`` -> ``{"ok": true,
  "points": [[x, y], ...], "path_length_m", "planning_time_s", "goal": [x, y], "goal_snapped",
  "start_snapped", "clearance", "used_obstacles", "obstacle_age_s", "map", "map_key"}``.
  ``use_obstacles``: plan on the static map plus the newest obstacle layer (when it is younger
  than ``planner.max_obstacle_age_s``; ``used_obstacles`` says whether it was); otherwise on the
  static inflated map alone. Only the layer's unmapped obstacles are added (farther than
  ``planner.mapped_obstacle_tolerance_m`` from the static map's own). ``map_key`` identifies the map the path was planned on
  (``amrd.maps.convert.grid_msg_key``), so a caller can tell a path planned on an older map.
* Refusals ``{"ok": false, "reason", "error"}`` with reason ``bad_request``, ``not_a_number``,
  ``no_map`` (none received yet), ``map_loading`` (a map arrived and is being taken in: the
  inflation and the mapped obstacles of a 2048^2 floor take seconds; ask again), ``outside_map``, ``goal_blocked`` (inside an obstacle or its inflation, after the
  optional snap within ``planner.goal_snap_radius_m``), ``start_outside_map``, ``start_blocked``
  or ``no_path``.

The goal's lifecycle (which goal, from which pose, when to replan) is the navigator's; the planner
only answers. Planning runs in a worker thread (the numba kernels release the GIL): the loop keeps
serving. Health: maps, map_builds, plans, refused, obstacle_plans, planning_time_s, path_length_m.
"""

from __future__ import annotations

import asyncio
import time

from ..maps.convert import grid_msg_key, msg_to_grid
from ..messages.queries import MapReply, MapRequest, PlanReply, PlanRequest, Refusal
from ..messages.types import OccupancyGridMsg
from ..planning import GlobalPlanner, PlanningError, make_planner, warm_up_kernels
from ..planning.obstacles import mapped_obstacles, stamp_obstacles
from ..service import Service


class PlanRefused(Exception):
    def __init__(self, reason: str, error: str) -> None:
        self.reason = reason
        super().__init__(error)


class PlannerService(Service):
    kind = "planner"

    async def start(self) -> None:
        await asyncio.to_thread(warm_up_kernels)
        self.planner: GlobalPlanner | None = None
        self._map_key: tuple | None = None
        self._map_name = ""
        # a map being taken in (name, width x height, clock time it arrived): "not yet", not "no map"
        self._loading: tuple[str, str, float] | None = None
        self._plan_lock = asyncio.Lock()
        self.map_sub = self.bus.subscribe("map", OccupancyGridMsg, maxsize=1)
        self.obstacle_sub = self.bus.subscribe("costmap/obstacles", OccupancyGridMsg, maxsize=1)
        # the daemon's bus scope undeclares this and the subscriptions when the service stops
        self.bus.declare_queryable("plan", self._on_plan, request=PlanRequest)
        for key in ("maps", "map_builds", "plans", "refused", "obstacle_plans"):
            self.health.set(key, 0)
        self.health.set("state", "no_map")

    # --- map -----------------------------------------------------------------------------------
    async def _ask_map_once(self) -> None:
        try:
            reply = await self.bus.query("map", MapRequest(), timeout=2.0)
        except Exception as exc:  # nobody serves it yet: the periodic publication will come
            self.log.info("map_query_failed", error=str(exc))
            return
        if reply.get("ok"):
            try:
                await self._on_map(OccupancyGridMsg.decode(MapReply.from_wire(reply).map))
            except Exception as exc:
                self.health.error(f"map reply unusable: {exc}")

    async def _on_map(self, msg: OccupancyGridMsg) -> None:
        self.health.inc("maps")
        key = grid_msg_key(msg)
        if key == self._map_key:
            return
        shape = msg.data.shape
        self._loading = (msg.name, f"{shape[-1]}x{shape[0]}", self.clock.now())
        self.health.set("state", "map_loading" if self.planner is None else "ready")
        try:
            grid = msg_to_grid(msg)
            planner = await asyncio.to_thread(make_planner, grid, self.config.planner, self.config.robot)
            mapped = await asyncio.to_thread(mapped_obstacles, grid, self.config.planner)
        except (ValueError, TypeError) as exc:
            self._loading = None
            if self.planner is None:
                self.health.set("state", "no_map")
            self.health.error(f"map {msg.name!r} rejected: {exc}")
            self.log.warning("map_rejected", name=msg.name, error=str(exc))
            return
        async with self._plan_lock:
            self._loading = None
            self.planner = planner
            self.mapped = mapped
            self._map_key = key
            self._map_name = msg.name
            self.health.inc("map_builds")
            self.health.set("map", msg.name)
            self.health.set("state", "ready")
            self.log.info("map_ready", name=msg.name, shape=list(msg.data.shape))

    # --- plan ----------------------------------------------------------------------------------
    async def _on_plan(self, request: PlanRequest) -> PlanReply | Refusal:
        try:
            return await self._plan(request)
        except PlanRefused as exc:
            self.health.inc("refused")
            self.log.info("plan_refused", reason=exc.reason, error=str(exc))
            return Refusal(error=str(exc), reason=exc.reason)

    def _obstacle_layer(self):
        """(grid, age in s) of the newest obstacle layer, or (None, age or None) when there is
        none or it is too old to trust."""
        msg = self.obstacle_sub.latest()
        if msg is None:
            return None, None
        age = self.clock.now() - msg.stamp
        if msg.frame_id != "map" or age > self.config.planner.max_obstacle_age_s:
            return None, age
        try:
            return msg_to_grid(msg), age
        except ValueError as exc:
            self.health.error(f"obstacle layer unusable: {exc}")
            return None, age

    async def _plan(self, req: PlanRequest) -> PlanReply:
        if self.planner is None:
            if self._loading is not None:
                name, size, since = self._loading
                raise PlanRefused("map_loading", f"map loading: {name or 'the map'!r} ({size} cells) arrived "
                                  f"{self.clock.now() - since:.1f} s ago and is being taken in; ask again")
            raise PlanRefused("no_map", "no map received yet (is map_server running?)")
        layer, age = self._obstacle_layer() if req.use_obstacles else (None, None)
        async with self._plan_lock:
            static, mapped = self.planner, self.mapped
            map_key, map_name = self._map_key, self._map_name

            def work():
                t0 = time.perf_counter()
                planner = static
                if layer is not None:
                    combined = stamp_obstacles(static.grid, layer, occupied_pct=self.config.planner.obstacle_occupied_pct,
                                                mapped=mapped)
                    planner = make_planner(combined, self.config.planner, self.config.robot)
                res = planner.plan(req.start, req.goal)
                res.planning_time_s = time.perf_counter() - t0  # with the layer's combination
                return res

            try:
                res = await asyncio.to_thread(work)
            except PlanningError as exc:
                raise PlanRefused(exc.reason, str(exc)) from None
        self.health.inc("plans")
        if layer is not None:
            self.health.inc("obstacle_plans")
        self.health.set("planning_time_s", round(res.planning_time_s, 5))
        self.health.set("path_length_m", round(res.length_m, 3))
        self.log.info("planned", goal_id=req.goal_id, length_m=round(res.length_m, 3), obstacles=layer is not None,
                      planning_time_s=round(res.planning_time_s, 4))
        return PlanReply(points=res.points.tolist(), path_length_m=float(res.length_m),
                         planning_time_s=float(res.planning_time_s), goal=(float(res.goal_xy[0]), float(res.goal_xy[1])),
                         goal_snapped=bool(res.goal_snapped), start_snapped=bool(res.start_snapped), clearance=res.clearance,
                         used_obstacles=layer is not None, obstacle_age_s=None if age is None else float(age), map=map_name,
                         map_key=list(map_key) if map_key is not None else None)

    # --- loop ----------------------------------------------------------------------------------
    async def run(self) -> None:
        await self._ask_map_once()
        async for msg in self.map_sub:
            await self._on_map(msg)
