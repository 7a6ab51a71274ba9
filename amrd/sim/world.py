"""The embedded simulated world: the true map, the true robot and the hardware it replaces.

``SimWorld(config, clock)`` holds
  - the true map (``config.sim.map_file``; the robot's own map, ``map_server.map_file``, may differ),
  - the robot physics (``amrd.sim.physics``) started at ``config.sim.start``,
  - a ``RayCaster`` on the true map, behind ``scan_source(bearings, t)``: the true ranges seen
    from the laser (mount ``config.robot.laser``) at the robot's true pose at time ``t``,
    interpolated in the truth history (the robot moves during a revolution),
  - the hardware emulators, built by ``build_devices()``: the RPLIDAR emulator on a pty (fed by
    ``scan_source``), the simulated I2C bus and the MCU emulator on it (UART feedback on a pty),
  - the truth history (time, pose, wheel speeds, contact) for evaluation only,
  - the scenario's obstacles (``config.sim.obstacles``, ``amrd.sim.obstacles``): boxes, discs and
    walking people in the TRUE world only (never in the robot's map), seen by the ray caster and
    touched by the physics; their times count from ``start_scenario()`` (the ``sim_world``
    service calls it when its physics loop starts), or from the world's construction without.

``prepare(config)`` points the daemon's drivers at the emulators (``lidar.port``,
``mcu.uart.port``, ``mcu.i2c.backend = "sim"``) and returns the extras the daemon hands to its
services: ``{"world": world, "i2c_bus": bus}``. Call it before the daemon builds its services.

The physics is advanced by ``advance_to(t)`` (the ``sim_world`` service calls it on the daemon's
``Clock``), reading the MCU emulator's motor command each step and feeding back the wheel speeds.
No navigation code may read anything here: the robot learns about the world only through the
LiDAR and the MCU link, as on the real platform.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from typing import Any

import numpy as np
import structlog

from ..geometry import compose, wrap_angle
from ..maps.io import load_map
from ..messages.types import SimTruth
from ..paths import resolve_data_path
from .obstacles import ObstacleSet
from .physics import PhysicsParams, RobotPhysics, integrate_arc
from .raycast import RayCaster


class TruthHistory:
    """Ground truth samples (t, x, y, theta, omega_right, omega_left, clearance flag) at the physics
    rate, kept for ``max_samples``; ``pose_at(t)`` interpolates between samples."""

    COLUMNS = ("t", "x", "y", "theta", "omega_right", "omega_left", "collision")

    def __init__(self, max_samples: int) -> None:
        if max_samples < 16:
            raise ValueError(f"truth history needs at least 16 samples, got {max_samples}")
        self.max_samples = int(max_samples)
        # One allocation for the whole capacity: the kernel maps its pages as rows are written, so
        # resident memory grows with the samples held and nothing is copied. Growing by doubling
        # freed a large array after each copy, and each such free raises glibc's mmap threshold
        # (up to 32 MB), so the daemon's later arrays below it come from the heap, where freed
        # memory is kept rather than returned.
        self._data = np.empty((self.max_samples, len(self.COLUMNS)), dtype=np.float64)
        self._n = 0
        self.dropped = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes of the samples held (what of the capacity is resident)."""
        return self._n * self._data.shape[1] * self._data.itemsize

    def append(self, t: float, x: float, y: float, theta: float, wr: float, wl: float, collision: bool) -> None:
        if self._n and t < self._data[self._n - 1, 0]:
            raise ValueError(f"truth history must be appended in time order: {t} after {self._data[self._n - 1, 0]}")
        if self._n == self.max_samples:  # full: forget the oldest quarter in one move, not one row per step
            k = self._n // 4
            self._data[: self._n - k] = self._data[k: self._n]
            self._n -= k
            self.dropped += k
        self._data[self._n] = (t, x, y, theta, wr, wl, 1.0 if collision else 0.0)
        self._n += 1

    def array(self) -> np.ndarray:
        """A copy of the samples, one row per step, columns ``COLUMNS``."""
        return self._data[: self._n].copy()

    def clear(self) -> None:
        self._n = 0

    def pose_at(self, t: float) -> tuple[float, float, float] | None:
        """Pose at time t, interpolated (the shorter way round for theta); clamped to the oldest
        sample; None when t is after the newest sample or there is none."""
        n = self._n
        if n == 0:
            return None
        ts = self._data[:n, 0]
        if t > ts[-1]:
            return None
        i = int(np.searchsorted(ts, t, side="right"))
        if i == 0:
            r = self._data[0]
            return (float(r[1]), float(r[2]), float(r[3]))
        a, b = self._data[i - 1], self._data[i] if i < n else self._data[i - 1]
        span = b[0] - a[0]
        f = 0.0 if span <= 0 else (t - a[0]) / span
        return (float(a[1] + f * (b[1] - a[1])), float(a[2] + f * (b[2] - a[2])),
                wrap_angle(float(a[3] + f * wrap_angle(float(b[3] - a[3])))))

    def path_length(self) -> float:
        d = self._data[: self._n]
        if len(d) < 2:
            return 0.0
        return float(np.hypot(np.diff(d[:, 1]), np.diff(d[:, 2])).sum())


class SimWorld:
    """The simulated robot's world (see the module docstring). ``clock`` is the daemon's Clock."""

    # the emulator asks for samples at most this far ahead of the physics (s): extrapolate
    MAX_EXTRAPOLATION_S = 0.25

    def __init__(self, config: Any, clock: Any) -> None:
        if config.sim is None:
            raise ValueError("SimWorld needs a config with a 'sim' section (use etc/sim.yaml)")
        self.config = config
        self.clock = clock
        sim = config.sim
        map_path = resolve_data_path(sim.map_file)
        self.map_file = load_map(map_path)  # MapError names the file and the problem
        self.grid = self.map_file.grid
        if self.grid.origin[2] != 0.0:
            raise ValueError(f"{map_path}: the true map must be axis-aligned (origin yaw 0), got {self.grid.origin[2]}")
        self.params = PhysicsParams.from_config(config)
        start = (sim.start.x_m, sim.start.y_m, sim.start.theta_rad)
        t0 = clock.now()
        self.obstacles = ObstacleSet(sim.obstacles, t0=t0)
        g = self.grid
        self.obstacles.check_inside(g.origin[0], g.origin[1], g.origin[0] + g.width * g.resolution,
                                    g.origin[1] + g.height * g.resolution, where="sim.obstacles")
        self.physics = RobotPhysics(self.grid, self.params, start, seed=sim.seed,
                                    obstacle_threshold=sim.physics.obstacle_threshold, t0=t0,
                                    obstacles=self.obstacles)
        self.raycaster = RayCaster(self.grid, occupied_threshold=sim.physics.obstacle_threshold)
        self.laser_mount = (config.robot.laser.x_m, config.robot.laser.y_m, config.robot.laser.theta_rad)
        self.max_range_m = float(sim.lidar.range_max_m)
        self.history = TruthHistory(max(16, int(sim.truth_history_s * sim.physics.rate_hz)))
        self.min_clearance_m = math.inf
        self.teleports = 0
        self.watchdog_gaps = 0  # advances that stopped the motors at the MCU's watchdog deadline (a stalled process)
        self._record()
        # devices (build_devices)
        self.lidar: Any = None
        self.mcu: Any = None
        self.i2c_bus: Any = None
        self._pty_dir: str | None = None
        self._own_pty_dir = False
        self._closed = False

    # --- devices ------------------------------------------------------------------------------
    def build_devices(self) -> None:
        """Create the LiDAR emulator, the simulated I2C bus and the MCU emulator (their ptys exist
        from here on). Idempotent."""
        if self.lidar is not None:
            return
        from ..drivers.i2c import SimulatedI2CBus
        from .lidar_emulator import LidarEmulator
        from .mcu_emulator import McuEmulator

        sim = self.config.sim
        if sim.pty_dir:
            os.makedirs(sim.pty_dir, exist_ok=True)
            self._pty_dir = sim.pty_dir
        else:
            self._pty_dir = tempfile.mkdtemp(prefix="amrd-sim-")
            self._own_pty_dir = True
        self.lidar = LidarEmulator(sim.lidar, self.scan_source, self.clock, sim.seed,
                                   link=os.path.join(self._pty_dir, "lidar"))
        self.i2c_bus = SimulatedI2CBus.from_sim_config(sim.mcu, sim.seed, self.clock.now)
        self.mcu = McuEmulator(self.config, self.i2c_bus, self.clock, link=os.path.join(self._pty_dir, "mcu-uart"))

    def prepare(self, config: Any) -> dict[str, Any]:
        """Point ``config``'s drivers at the emulators; returns the daemon's extras."""
        self.build_devices()
        config.lidar.port = self.lidar.path
        config.mcu.uart.port = self.mcu.uart_path
        config.mcu.i2c.backend = "sim"
        return {"world": self, "i2c_bus": self.i2c_bus}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.mcu is not None:
            # what the motors were last told, after the daemon has stopped (the SIGTERM test reads it)
            dc_right, dc_left = self.mcu.motor_command()
            logic = getattr(self.mcu, "logic", None)  # (a test's stand-in MCU has the motor interface only)
            state = {} if logic is None else {"lrb": int(logic.lrb), "prb": int(logic.prb),
                                              "motor_enable": int(logic.motor_enable),
                                              "dc_watchdog_stops": int(logic.counters.dc_watchdog_stops)}
            structlog.get_logger("amrd.sim").info("sim_world_closed", dc_right=round(float(dc_right), 3),
                                                  dc_left=round(float(dc_left), 3), **state)
        for dev in (self.lidar, self.mcu):
            if dev is not None:
                dev.close()
        if self.i2c_bus is not None:
            self.i2c_bus.close()
        if self._own_pty_dir and self._pty_dir:
            shutil.rmtree(self._pty_dir, ignore_errors=True)

    def start_scenario(self) -> None:
        """Start the scenario's clock now: ``appear_s``, ``start_s`` ... count from here (the
        daemon may have spent seconds compiling before the world runs)."""
        self.obstacles.restart(self.clock.now())

    def warm_up(self) -> None:
        """Compile the world's kernels (footprint contact, ray casting) before the loop runs."""
        self.physics.warm_up()
        self.raycaster.scan(self.physics.state.pose, np.linspace(-math.pi, math.pi, 8, endpoint=False), 1.0)

    # --- physics ------------------------------------------------------------------------------
    @property
    def state(self):
        return self.physics.state

    @property
    def time(self) -> float:
        return self.physics.state.t

    def motor_command(self) -> tuple[float, float]:
        return self.mcu.motor_command() if self.mcu is not None else (0.0, 0.0)

    def advance_to(self, t: float) -> int:
        """Integrate the physics up to clock time t in steps of at most 1/rate_hz, reading the
        MCU's duty cycles once per call (the MCU updates them at its own cycle), up to the MCU's
        watchdog deadline at most (``motor_command_until``: after a stall of this process the
        motors stopped there, as the real MCU's would). Returns the number of steps in which a
        collision stopped the robot."""
        st = self.physics.state
        if t - st.t <= 0:
            return 0
        dc_r, dc_l = self.motor_command()
        # a gap longer than the MCU's watchdog (this process stalled: the MCU emulator did not
        # run either): the real MCU stops the motors at its deadline, so they run only until then
        # (a motor interface with no watchdog of its own, e.g. a test's fixed duty cycles, holds)
        until = getattr(self.mcu, "motor_command_until", lambda: math.inf)() if self.mcu is not None else math.inf
        hits = 0
        if until < t and (dc_r != 0.0 or dc_l != 0.0):
            hits += self._integrate(dc_r, dc_l, until)  # (nothing when the deadline is already past)
            self.watchdog_gaps += 1
            dc_r, dc_l = 0.0, 0.0
        hits += self._integrate(dc_r, dc_l, t)
        if self.mcu is not None:
            self.mcu.set_wheel_feedback(st.omega_right, st.omega_left)
        return hits

    def _integrate(self, dc_r: float, dc_l: float, t: float) -> int:
        st = self.physics.state
        dt = t - st.t
        if dt <= 0:
            return 0
        h = self.params.max_step_s
        # stamps are epoch seconds (~1.8e9, ulp 0.24 us): a tolerance of 1e-3 step keeps the
        # count exact where dt is a whole number of steps up to rounding
        n = max(1, math.ceil(dt / h - 1e-3))
        h = dt / n
        hits = 0
        for k in range(n):
            hit = self.physics.step(dc_r, dc_l, h)
            if k == n - 1:
                st.t = t  # no drift of the sim time against the clock
            hits += hit
            self._record(hit)
        return hits

    def _record(self, collision: bool = False) -> None:
        st = self.physics.state
        self.history.append(st.t, st.x, st.y, st.theta, st.omega_right, st.omega_left, collision)

    def clearance(self) -> float:
        """Distance from the true footprint to the nearest obstacle now (capped at the margin);
        the smallest value seen is kept in ``min_clearance_m``."""
        c = self.physics.contact(margin_m=self.config.sim.physics.clearance_margin_m).clearance_m
        self.min_clearance_m = min(self.min_clearance_m, c)
        return c

    def teleport(self, pose: tuple[float, float, float]) -> None:
        """Kidnap the robot: put it at ``pose`` at rest, now. The truth history restarts there
        (no interpolation across the jump)."""
        self.physics.teleport(pose)
        self.history.clear()
        self._record()
        self.teleports += 1

    # --- the LiDAR's view -----------------------------------------------------------------------
    def pose_at(self, t: float) -> tuple[float, float, float]:
        """True base_link pose at time t: interpolated in the history, extrapolated along the
        current arc (at most MAX_EXTRAPOLATION_S) when t is ahead of the physics."""
        p = self.history.pose_at(t)
        if p is not None:
            return p
        st = self.physics.state
        ahead = min(t - st.t, self.MAX_EXTRAPOLATION_S)
        return integrate_arc(st.x, st.y, st.theta, st.v, st.omega, max(0.0, ahead))

    def laser_pose_at(self, t: float) -> tuple[float, float, float]:
        return compose(self.pose_at(t), self.laser_mount)

    def scan_source(self, bearings_rad: np.ndarray, t: float) -> np.ndarray:
        """True ranges (m, inf = no return within range_max_m) along ``bearings_rad`` (laser
        frame, counter-clockwise) from the laser's true pose at time t."""
        t = float(t)
        shapes = self.obstacles.shapes_at(t) if len(self.obstacles) else None
        return self.raycaster.scan(self.laser_pose_at(t), bearings_rad, self.max_range_m, shapes)

    # --- evaluation -----------------------------------------------------------------------------
    def truth(self) -> SimTruth:
        st = self.physics.state
        return SimTruth(stamp=st.t, x=st.x, y=st.y, theta=st.theta, v=st.v, omega=st.omega,
                        wheel_omega_right=st.omega_right, wheel_omega_left=st.omega_left,
                        collision=self.physics.in_collision or self.physics.in_obstacle_contact,
                        obstacles=self.obstacles.truth_rows(st.t) if len(self.obstacles) else None)

    def summary(self) -> dict[str, Any]:
        """The run so far: ``collisions`` are the contacts against the robot (with the map, or with
        an obstacle it moved toward), ``contacts_total`` every contact, ``min_clearance_static_m``
        the footprint's closest approach to the true map (measured up to
        ``sim.physics.clearance_margin_m``, 2 m, which it reads when nothing came nearer; sampled at
        the truth rate), ``min_clearance_obstacles_m`` to the scenario's obstacles (every
        physics step; None when none was ever present)."""
        ph = self.physics
        st = ph.state
        return {
            "sim_time_s": st.t,
            "x": st.x, "y": st.y, "theta": st.theta,
            "distance_m": ph.distance_m,
            "collision_steps": ph.collisions,
            "collisions": ph.collision_events,
            "contacts_total": ph.contacts_total,
            "contacts_not_robot": ph.contacts_not_robot,
            "min_clearance_m": self.min_clearance_m,
            "min_clearance_static_m": self.min_clearance_m,
            "min_clearance_obstacles_m": (ph.min_obstacle_clearance_m
                                          if math.isfinite(ph.min_obstacle_clearance_m) else None),
            "teleports": self.teleports,
        }
