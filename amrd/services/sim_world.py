"""``sim_world``: runs the embedded simulated world inside the daemon (sim config only, first in
the services list so the emulated devices are up before the drivers open them).

It takes the world built by ``amrd sim`` from ``ctx.extras["world"]`` and runs, from ``start()``
on (the LiDAR and MCU drivers of the next services open the ptys during their own start):
  - the physics loop at ``sim.physics.rate_hz`` on the daemon's Clock (sim time),
  - the LiDAR emulator's and the MCU emulator's ``run()`` coroutines,
and from ``run()`` the ground-truth publisher: ``sim/truth`` (SimTruth) at ``sim.publish_truth_hz``,
for evaluation only -- no navigation service subscribes to it.

Health: sim time, collisions (contacts against the robot and refused physics steps), every
contact (``contacts_total``, ``contacts_not_robot``: a person walked into it), the clearance of
the footprint, the achieved physics rate, the real-time factor (sim seconds per wall second,
measured) and the process CPU share.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from ..clock import Rate
from ..service import Service


class SimWorldService(Service):
    kind = "sim_world"

    async def start(self) -> None:
        world = self.ctx.extras.get("world")
        if world is None:
            raise RuntimeError("sim_world needs the simulated world in extras['world']: run it under `amrd sim`")
        self.world = world
        world.build_devices()
        world.warm_up()
        world.start_scenario()
        self._reported_collisions = world.physics.collision_events
        self._tasks: list[asyncio.Task] = []
        loop = asyncio.get_running_loop()
        self._tasks.append(loop.create_task(self._physics_loop(), name="sim_world.physics"))
        self._tasks.append(loop.create_task(world.lidar.run(), name="sim_world.lidar_emulator"))
        self._tasks.append(loop.create_task(world.mcu.run(), name="sim_world.mcu_emulator"))
        self.health.set("time_scale", self.clock.scale)
        self.health.set("lidar_port", world.lidar.path)
        self.health.set("uart_port", world.mcu.uart_path)
        self.log.info("sim_world_started", map=world.map_file.yaml_path, lidar=world.lidar.path,
                      uart=world.mcu.uart_path, start=world.state.pose, time_scale=self.clock.scale)

    async def _physics_loop(self) -> None:
        world = self.world
        assert self.config.sim is not None  # the sim world runs only with a sim section
        rate = Rate(self.clock, self.config.sim.physics.rate_hz)
        ticks = 0
        wall0, sim0 = time.monotonic(), self.clock.now()
        cpu0 = time.process_time()
        max_gap = 0.0
        last = world.time
        while True:
            now = self.clock.now()
            max_gap = max(max_gap, now - last)
            last = now
            world.advance_to(now)
            ticks += 1
            if world.physics.collision_events != self._reported_collisions:
                self._reported_collisions = world.physics.collision_events
                ev = world.physics.last_collision
                what = (f"scenario obstacle {ev.obstacle} at {ev.closing_speed_mps:.2f} m/s" if ev.obstacle >= 0 else
                        f"{ev.obstacle_cells} obstacle cell(s), {ev.outside_cells} outside the map")
                self.health.error(f"collision at ({ev.x:.3f}, {ev.y:.3f}, {ev.theta:.3f}): footprint on {what}")
                self.log.warning("collision", t=ev.t, x=ev.x, y=ev.y, theta=ev.theta, obstacle=ev.obstacle,
                                 closing_speed_mps=ev.closing_speed_mps,
                                 obstacle_cells=ev.obstacle_cells, outside_cells=ev.outside_cells)
            wall = time.monotonic() - wall0
            if wall >= 1.0:  # gauges once per wall second
                sim_dt = now - sim0
                self.health.set("physics_rate_hz", round(ticks / sim_dt, 1) if sim_dt > 0 else 0.0)
                self.health.set("real_time_factor", round(sim_dt / wall, 3))
                self.health.set("cpu_share", round((time.process_time() - cpu0) / wall, 3))
                self.health.set("max_step_gap_s", round(max_gap, 4))
                self.health.set("gauge_window_start_s", round(sim0, 4))  # the sim time these gauges count from
                wall0, sim0, cpu0, ticks, max_gap = time.monotonic(), now, time.process_time(), 0, 0.0
            await rate.wait()

    async def run(self) -> None:
        world = self.world
        assert self.config.sim is not None
        rate = Rate(self.clock, self.config.sim.publish_truth_hz)
        while True:
            for task in self._tasks:
                if task.done():  # an emulator or the physics crashed: that is this service's crash
                    task.result()
                    raise RuntimeError(f"{task.get_name()} ended")
            self.bus.publish("sim/truth", world.truth())
            clearance = world.clearance()
            st = world.state
            self.health.set("sim_time_s", round(st.t, 3))
            self.health.set("pose", [round(st.x, 3), round(st.y, 3), round(st.theta, 3)])
            self.health.set("collisions", world.physics.collision_events)
            self.health.set("collision_steps", world.physics.collisions)
            self.health.set("contacts_total", world.physics.contacts_total)
            self.health.set("contacts_not_robot", world.physics.contacts_not_robot)
            self.health.set("clearance_m", round(clearance, 3))
            self.health.set("min_clearance_m", round(world.min_clearance_m, 3))
            self.health.set("distance_m", round(world.physics.distance_m, 3))
            self.health.set("mcu_backlog", world.mcu.backlog)
            await rate.wait()

    async def stop(self) -> None:
        tasks = getattr(self, "_tasks", [])
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks = []
