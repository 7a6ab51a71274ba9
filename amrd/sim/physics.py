"""Differential-drive robot physics of the simulated world (pure numerics: no I/O, no asyncio).

What the MCU's duty cycles do to the true robot, per physics step of length ``dt``:

1. Steady-state wheel speed from each duty cycle by inverting the seed's motor model
   DC = m * r * omega + q (eq. 5.9-5.10), with no motion below the dead band ``dc_min``
   (``amrd.control.controller.wheel_speed_from_duty_cycle``, the same code the daemon inverts),
   clamped to the top wheel speed (robot.max_linear_speed_mps / r: 13.75 rad/s, seed eq. 3.2).
2. First-order motor lag, discretised exactly: omega <- omega_ss + (omega - omega_ss) e^(-dt/tau).
3. Ground speed of each wheel = rim speed * (1 - slip) * (1 + n), n a seeded Ornstein-Uhlenbeck
   process (std ``wheel_speed_noise_pct``, correlation time ``wheel_noise_correlation_s``) so
   the noise does not depend on the step rate (white noise at 200 Hz would average away).
4. The unicycle arc is integrated exactly for the step's mean body velocities (the exact mean of
   the exponential wheel transient), so the result does not depend on the step size for a
   constant command.
5. The true footprint rectangle (``config.robot.footprint``) is tested against the true map's
   obstacle cells (separating-axis test, exact for the rectangle against each square cell);
   a step that would make it overlap an obstacle, or leave the map, is not taken: the robot
   stops where it was, the wheels stall (speed 0) and the step is reported as a collision.
6. Obstacles that are not on the map (``amrd.sim.obstacles``: boxes, discs, people) are placed at
   the step's end time. A step whose motion would make the footprint touch one it did not touch
   is refused like a wall; a person walking into the robot overlaps it (people do not stop). Each
   new contact with an obstacle is judged once, when it begins: it counts against the robot when
   the footprint's point nearest the obstacle was moving toward it faster than
   ``contact_fault_speed_mps``, otherwise it is counted separately (``contacts_not_robot``).

Frames: the pose is base_link in the true map frame (x, y, theta), theta counter-clockwise.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numba import njit

from ..control.controller import wheel_speed_from_duty_cycle
from ..geometry import wrap_angle
from ..maps.grid import OccupancyGrid
from .obstacles import BOX, ObstacleSet, footprint_shape_distances

# --- compiled kernel: footprint against the obstacle cells ---------------------------------------

@njit(cache=True, nogil=True, inline="always")
def _in_body_frame(qx, qy, x, y, c, s):
    """World point (qx, qy) in the frame of a body at (x, y) heading (cos, sin) = (c, s)."""
    dx = qx - x
    dy = qy - y
    return c * dx + s * dy, -s * dx + c * dy


@njit(cache=True, nogil=True)
def _footprint_contact_kernel(occ, ox, oy, res, x, y, theta, front, rear, half_width, margin):
    """Overlap and clearance of the footprint rectangle at pose (x, y, theta).

    The rectangle spans [-rear, front] x [-half_width, half_width] in base_link. Returns
    (overlapping obstacle cells, cells outside the map under the footprint, clearance) where
    clearance is the smallest distance from the rectangle to an obstacle cell within ``margin``
    (``margin`` itself when none is that close; 0 when overlapping).
    """
    h, w = occ.shape
    c = math.cos(theta)
    s = math.sin(theta)
    # rectangle corners in the world, for its axis-aligned bounding box
    xmin = 1e300
    xmax = -1e300
    ymin = 1e300
    ymax = -1e300
    cx = np.empty(4)
    cy = np.empty(4)
    k = 0
    for lx in (front, -rear):
        for ly in (half_width, -half_width):
            wx = x + c * lx - s * ly
            wy = y + s * lx + c * ly
            cx[k] = wx
            cy[k] = wy
            k += 1
            xmin = min(xmin, wx)
            xmax = max(xmax, wx)
            ymin = min(ymin, wy)
            ymax = max(ymax, wy)
    c0 = int(math.floor((xmin - margin - ox) / res))
    c1 = int(math.floor((xmax + margin - ox) / res))
    r0 = int(math.floor((ymin - margin - oy) / res))
    r1 = int(math.floor((ymax + margin - oy) / res))
    overlaps = 0
    outside = 0
    clearance = margin
    for row in range(r0, r1 + 1):
        y0 = oy + row * res
        y1 = y0 + res
        for col in range(c0, c1 + 1):
            x0 = ox + col * res
            x1 = x0 + res
            inside_map = 0 <= row < h and 0 <= col < w
            if inside_map and occ[row, col] == 0:
                continue
            # separating axes 1-2: the world axes (rectangle's bounding box against the cell)
            hit = not (xmax <= x0 or xmin >= x1 or ymax <= y0 or ymin >= y1)
            if hit:
                # separating axes 3-4: the rectangle's own axes (cell corners in base_link)
                pmin_u = 1e300
                pmax_u = -1e300
                pmin_v = 1e300
                pmax_v = -1e300
                for qx in (x0, x1):
                    for qy in (y0, y1):
                        u, v = _in_body_frame(qx, qy, x, y, c, s)
                        pmin_u = min(pmin_u, u)
                        pmax_u = max(pmax_u, u)
                        pmin_v = min(pmin_v, v)
                        pmax_v = max(pmax_v, v)
                hit = not (pmax_u <= -rear or pmin_u >= front or pmax_v <= -half_width or pmin_v >= half_width)
            if hit:
                if inside_map:
                    overlaps += 1
                else:
                    outside += 1
                clearance = 0.0
                continue
            if not inside_map or clearance == 0.0:
                continue
            # disjoint convex polygons: the distance is reached at a vertex of one of them
            d = 1e300
            for qx in (x0, x1):
                for qy in (y0, y1):
                    u, v = _in_body_frame(qx, qy, x, y, c, s)
                    eu = max(-rear - u, 0.0, u - front)
                    ev = max(-half_width - v, 0.0, v - half_width)
                    d = min(d, math.sqrt(eu * eu + ev * ev))
            for j in range(4):
                ex = max(x0 - cx[j], 0.0, cx[j] - x1)
                ey = max(y0 - cy[j], 0.0, cy[j] - y1)
                d = min(d, math.sqrt(ex * ex + ey * ey))
            clearance = min(clearance, d)
    return overlaps, outside, clearance


# --- parameters and state -------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class PhysicsParams:
    """What the simulated body needs of the ``robot`` and ``sim.physics`` sections, flat for the
    integrator: built by ``from_config`` only (the defaults and the checks live in the config,
    once); a test varies a value in the config it builds from."""

    wheel_radius_m: float
    axle_length_m: float
    dc_m: float
    dc_q: float
    dc_min_pct: float
    max_wheel_speed_radps: float  # robot.max_linear_speed_mps / wheel_radius_m
    motor_time_constant_s: float
    wheel_speed_noise_pct: float
    wheel_noise_correlation_s: float
    slip_pct: float
    footprint_front_m: float
    footprint_rear_m: float
    footprint_half_width_m: float
    max_step_s: float  # 1 / sim.physics.rate_hz
    contact_fault_speed_mps: float

    @classmethod
    def from_config(cls, config) -> PhysicsParams:
        """From an ``AmrdConfig`` with a ``sim`` section (robot geometry, motor model, sim physics)."""
        robot = config.robot
        phys = config.sim.physics
        return cls(
            wheel_radius_m=robot.wheel_radius_m,
            axle_length_m=robot.axle_length_m,
            dc_m=robot.duty_cycle.m,
            dc_q=robot.duty_cycle.q,
            dc_min_pct=robot.duty_cycle.dc_min_pct,
            max_wheel_speed_radps=robot.max_linear_speed_mps / robot.wheel_radius_m,
            motor_time_constant_s=phys.motor_time_constant_s,
            wheel_speed_noise_pct=phys.wheel_speed_noise_pct,
            wheel_noise_correlation_s=phys.wheel_noise_correlation_s,
            slip_pct=phys.slip_pct,
            footprint_front_m=robot.footprint.front_m,
            footprint_rear_m=robot.footprint.rear_m,
            footprint_half_width_m=robot.footprint.half_width_m,
            max_step_s=1.0 / phys.rate_hz,
            contact_fault_speed_mps=phys.contact_fault_speed_mps,
        )


@dataclasses.dataclass
class RobotState:
    """True state: base_link pose in the map, wheel rotation speeds (rad/s, + = forward), body
    velocities of the last step, sim time (s)."""

    t: float = 0.0
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    omega_right: float = 0.0
    omega_left: float = 0.0
    v: float = 0.0
    omega: float = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


@dataclasses.dataclass(frozen=True)
class Contact:
    """A footprint check: obstacle cells under the footprint, footprint cells outside the map,
    and the clearance to the nearest obstacle (m, capped at the search margin)."""

    obstacle_cells: int
    outside_cells: int
    clearance_m: float

    @property
    def collides(self) -> bool:
        return self.obstacle_cells > 0 or self.outside_cells > 0


@dataclasses.dataclass(frozen=True)
class CollisionEvent:
    """A contact against the robot: with the map (cells) or with scenario obstacle ``obstacle``
    (its entry index, -1 for the map) at ``closing_speed_mps`` toward it."""

    t: float
    x: float
    y: float
    theta: float
    obstacle_cells: int
    outside_cells: int
    obstacle: int = -1
    closing_speed_mps: float = 0.0


# --- pure kinematics --------------------------------------------------------------------------

def integrate_arc(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """Exact unicycle motion for constant (v, omega) over dt: a circular arc (a segment when
    omega is 0). Near omega = 0 the closed form loses precision, so a series is used there."""
    dth = omega * dt
    if abs(dth) < 1e-6:
        # sin(dth)/dth and (1-cos(dth))/dth to third order
        a = 1.0 - dth * dth / 6.0
        b = dth / 2.0 - dth ** 3 / 24.0
    else:
        a = math.sin(dth) / dth
        b = (1.0 - math.cos(dth)) / dth
    d = v * dt
    c, s = math.cos(theta), math.sin(theta)
    return (x + d * (a * c - b * s), y + d * (a * s + b * c), wrap_angle(theta + dth))


def body_velocity(omega_right: float, omega_left: float, wheel_radius: float, axle_length: float) -> tuple[float, float]:
    """(v, omega) of the body from the wheels' ground speeds (seed eq. 5.7-5.8 inverted)."""
    vr = omega_right * wheel_radius
    vl = omega_left * wheel_radius
    return 0.5 * (vr + vl), (vr - vl) / axle_length


def closing_speed(pose: tuple[float, float, float], v: float, omega: float, point: np.ndarray,
                  shape: np.ndarray) -> float:
    """Speed (m/s) at which the footprint's ``point`` moves toward ``shape`` (an
    ``amrd.sim.obstacles`` row) for body velocities (v, omega) at ``pose``; < 0 moving away."""
    x, y, th = pose
    px, py = float(point[0]), float(point[1])
    cx, cy = float(shape[1]), float(shape[2])
    if shape[0] == BOX:
        c, s = math.cos(shape[3]), math.sin(shape[3])
        u = c * (px - cx) + s * (py - cy)
        w = -s * (px - cx) + c * (py - cy)
        u, w = min(max(u, -shape[4]), shape[4]), min(max(w, -shape[5]), shape[5])
        qx, qy = cx + c * u - s * w, cy + s * u + c * w
    else:
        qx, qy = cx, cy
    nx, ny = qx - px, qy - py
    norm = math.hypot(nx, ny)
    if norm < 1e-9:  # the point is inside the shape: toward its centre from the robot's
        nx, ny = cx - x, cy - y
        norm = math.hypot(nx, ny)
        if norm < 1e-9:
            return abs(v)
    vx = v * math.cos(th) - omega * (py - y)
    vy = v * math.sin(th) + omega * (px - x)
    return (vx * nx + vy * ny) / norm


# --- the simulator --------------------------------------------------------------------------

class RobotPhysics:
    """The true robot in a true map. ``step(dc_right, dc_left, dt)`` advances it; ``contact()``
    tells how close the footprint is to the obstacles. Deterministic for a given ``seed``.

    Collisions are counted twice: ``collisions`` counts refused steps, ``collision_events``
    separate contacts. A stalled motor still pushing creeps on and is refused again and again;
    that is one contact until the robot has moved freely for ``CONTACT_RELEASE_S``.
    """

    CONTACT_RELEASE_S = 0.25

    def __init__(self, grid: OccupancyGrid, params: PhysicsParams, start: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 *, obstacle_threshold: int, seed: int = 1, t0: float = 0.0,
                 obstacles: ObstacleSet | None = None) -> None:
        if grid.origin[2] != 0.0:
            raise ValueError("the true map must be axis-aligned (origin yaw 0)")
        if not (1 <= obstacle_threshold <= 100):
            raise ValueError(f"obstacle_threshold must be in 1..100, got {obstacle_threshold!r}")
        self.grid = grid
        self.params = params
        self.occ = np.ascontiguousarray(grid.data >= obstacle_threshold, dtype=np.uint8)
        self._ox, self._oy = float(grid.origin[0]), float(grid.origin[1])
        self._res = float(grid.resolution)
        self._rng = np.random.default_rng(seed)
        self._noise = np.zeros(2)  # OU state of the right and left wheel (fraction)
        self.state = RobotState(t=float(t0))
        self.collisions = 0          # steps refused because of a collision
        self.collision_events = 0    # separate contacts (a run of refused steps counts once)
        self.last_collision: CollisionEvent | None = None
        self.in_collision = False
        self._free_s = 0.0           # time moved freely since the last refused step
        self.distance_m = 0.0        # true path length travelled
        self.obstacles = obstacles if obstacles is not None and len(obstacles) else None
        self.wall_contacts = 0       # separate contacts with the map (all against the robot)
        self.contacts_robot = 0      # obstacle contacts against the robot (it moved toward it)
        self.contacts_not_robot = 0  # obstacle contacts that were not (a person walked into it)
        self.min_obstacle_clearance_m = math.inf
        self._obstacle_free_s: dict[int, float] = {}  # obstacle index in contact -> time apart since
        self.teleport(start)

    # --- queries ----------------------------------------------------------------------------
    def contact(self, pose: tuple[float, float, float] | None = None, margin_m: float = 0.0) -> Contact:
        x, y, th = self.state.pose if pose is None else pose
        p = self.params
        n_obs, n_out, clear = _footprint_contact_kernel(
            self.occ, self._ox, self._oy, self._res, float(x), float(y), float(th),
            p.footprint_front_m, p.footprint_rear_m, p.footprint_half_width_m, float(margin_m))
        return Contact(int(n_obs), int(n_out), float(clear))

    def warm_up(self) -> None:
        """Compile the kernel now (numba caches it on disk), not in the first physics step."""
        self.contact(margin_m=0.1)

    # --- commands ---------------------------------------------------------------------------
    def teleport(self, pose: tuple[float, float, float], t: float | None = None) -> None:
        """Put the robot at ``pose`` at rest (kidnapped-robot tests); refuses a pose in collision."""
        x, y, th = (float(v) for v in pose)
        if not all(math.isfinite(v) for v in (x, y, th)):
            raise ValueError(f"teleport pose must be finite, got {pose!r}")
        c = self.contact((x, y, th))
        if c.collides:
            raise ValueError(f"pose ({x:.3f}, {y:.3f}, {th:.3f}) puts the footprint on {c.obstacle_cells} obstacle "
                             f"cell(s) and {c.outside_cells} cell(s) outside the map")
        st = self.state
        st.x, st.y, st.theta = x, y, wrap_angle(th)
        st.omega_right = st.omega_left = st.v = st.omega = 0.0
        if t is not None:
            st.t = float(t)
        self.in_collision = False

    def steady_wheel_speed(self, dc_pct: float) -> float:
        """Wheel speed (rad/s) a constant duty cycle settles at: the inverted motor model with the
        dead band, clamped to the top wheel speed."""
        p = self.params
        w = wheel_speed_from_duty_cycle(float(dc_pct), p.wheel_radius_m, p.dc_m, p.dc_q, p.dc_min_pct)
        return max(-p.max_wheel_speed_radps, min(p.max_wheel_speed_radps, w))

    def step(self, dc_right_pct: float, dc_left_pct: float, dt: float) -> bool:
        """Advance by dt seconds under constant duty cycles (sub-stepped to ``max_step_s``).
        Returns True when a collision stopped the robot during the step."""
        if not (math.isfinite(dc_right_pct) and math.isfinite(dc_left_pct)):
            raise ValueError(f"duty cycles must be finite, got ({dc_right_pct!r}, {dc_left_pct!r})")
        if not (dt >= 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a finite number >= 0, got {dt!r}")
        if dt == 0:
            return False
        wr_ss = self.steady_wheel_speed(dc_right_pct)
        wl_ss = self.steady_wheel_speed(dc_left_pct)
        n = max(1, math.ceil(dt / self.params.max_step_s - 1e-3))
        h = dt / n
        hit = False
        for _ in range(n):
            hit |= self._substep(wr_ss, wl_ss, h)
        return hit

    def _substep(self, wr_ss: float, wl_ss: float, h: float) -> bool:
        p, st = self.params, self.state
        tau = p.motor_time_constant_s
        decay = math.exp(-h / tau)
        # exact mean of omega_ss + (omega0 - omega_ss) e^(-t/tau) over the step
        mean_gain = tau / h * (1.0 - decay)
        wr_mean = wr_ss + (st.omega_right - wr_ss) * mean_gain
        wl_mean = wl_ss + (st.omega_left - wl_ss) * mean_gain
        wr_end = wr_ss + (st.omega_right - wr_ss) * decay
        wl_end = wl_ss + (st.omega_left - wl_ss) * decay
        sigma = p.wheel_speed_noise_pct / 100.0
        if sigma > 0.0:
            a = math.exp(-h / p.wheel_noise_correlation_s)
            self._noise = self._noise * a + sigma * math.sqrt(1.0 - a * a) * self._rng.standard_normal(2)
        grip = 1.0 - p.slip_pct / 100.0
        gr = grip * (1.0 + self._noise[0])
        gl = grip * (1.0 + self._noise[1])
        v, omega = body_velocity(wr_mean * gr, wl_mean * gl, p.wheel_radius_m, p.axle_length_m)
        nx, ny, nth = integrate_arc(st.x, st.y, st.theta, v, omega, h)
        st.t += h
        if (nx, ny, nth) != (st.x, st.y, st.theta):
            c = self.contact((nx, ny, nth))
            if c.collides:
                self.collisions += 1
                if not self.in_collision:
                    self.collision_events += 1
                    self.wall_contacts += 1
                self.in_collision = True
                self._free_s = 0.0
                self.last_collision = CollisionEvent(st.t, nx, ny, nth, c.obstacle_cells, c.outside_cells)
                st.omega_right = st.omega_left = st.v = st.omega = 0.0  # stalled against the obstacle
                return True
            self._free_s += h
            if self._free_s >= self.CONTACT_RELEASE_S:
                self.in_collision = False
        if self.obstacles is not None and self._obstacle_step(st.t, (st.x, st.y, st.theta), (nx, ny, nth), v, omega, h):
            self.collisions += 1
            st.omega_right = st.omega_left = st.v = st.omega = 0.0
            return True
        self.distance_m += math.hypot(nx - st.x, ny - st.y)
        st.x, st.y, st.theta = nx, ny, nth
        st.omega_right, st.omega_left = wr_end, wl_end
        st.v, st.omega = v, omega
        return False

    def _obstacle_step(self, t: float, old: tuple[float, float, float], new: tuple[float, float, float],
                       v: float, omega: float, h: float) -> bool:
        """Contacts with the obstacles at time t for a step from pose ``old`` to ``new`` (see the
        module docstring, 6); True when the step must be refused."""
        obs = self.obstacles
        assert obs is not None  # called only with a scenario's obstacles
        shapes = obs.shapes_at(t)
        idx = obs.present_indices(t)
        p = self.params
        dims = (p.footprint_front_m, p.footprint_rear_m, p.footprint_half_width_m)
        d_old, near_old = footprint_shape_distances(old, *dims, shapes)
        d_new = d_old if new == old else footprint_shape_distances(new, *dims, shapes)[0]
        blocking = (d_new <= 0.0) & (d_old > 0.0)
        refused = bool(blocking.any())
        touching = (d_old <= 0.0) | blocking if refused else d_new <= 0.0
        if len(shapes):
            self.min_obstacle_clearance_m = min(self.min_obstacle_clearance_m,
                                                float((d_old if refused else d_new).min()))
        in_contact = set()
        for j in np.nonzero(touching)[0]:
            k = int(idx[j])
            in_contact.add(k)
            if k in self._obstacle_free_s:
                self._obstacle_free_s[k] = 0.0
                continue
            self._obstacle_free_s[k] = 0.0
            speed = closing_speed(old, v, omega, near_old[j], shapes[j])
            if speed > p.contact_fault_speed_mps:
                self.contacts_robot += 1
                self.collision_events += 1
                self.last_collision = CollisionEvent(t, new[0], new[1], new[2], 0, 0, obstacle=k,
                                                     closing_speed_mps=speed)
            else:
                self.contacts_not_robot += 1
        for k in list(self._obstacle_free_s):
            if k not in in_contact:
                self._obstacle_free_s[k] += h
                if self._obstacle_free_s[k] >= self.CONTACT_RELEASE_S:
                    del self._obstacle_free_s[k]
        return refused

    @property
    def contacts_total(self) -> int:
        """Every separate contact: with the map, and with obstacles whoever moved."""
        return self.wall_contacts + self.contacts_robot + self.contacts_not_robot

    @property
    def in_obstacle_contact(self) -> bool:
        return bool(self._obstacle_free_s)
