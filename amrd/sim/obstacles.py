"""Things in the true world that are not on the robot's map: boxes, discs and walking people
(pure numerics: no I/O apart from ``load_scenario``, no asyncio).

``ObstacleSet(specs, t0)`` turns the validated scenario entries (``amrd.config.sim``: box, disc,
person) into shapes at any sim time: ``shapes_at(t)`` is an (N, 6) float64 array of the obstacles
present at t, one row ``(kind, x, y, theta, a, b)`` with kind ``DISC`` (a = radius) or ``BOX``
(a = half length along theta, b = half width); people are discs heading where they walk. The
index of each row's scenario entry is in ``present_indices(t)``.

Two compiled kernels use that array:
  - ``cast_shapes`` shortens ray ranges to the nearest shape hit (exact ray/disc and ray/oriented
    box intersection), applied by the ``RayCaster`` after the grid traversal, so the emulated LiDAR
    sees obstacles through the same call and the same wire bytes;
  - ``footprint_shape_distances``: distance from the robot's footprint rectangle to each shape
    (0 when they overlap; separating-axis test for boxes), with the closest point on the
    footprint, which the physics uses for contacts and the fault rule.

Times in a scenario are seconds from the start of the simulation; ``t0`` is that start on the
daemon's Clock.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import numpy as np
from numba import njit

DISC = 0.0
BOX = 1.0
SHAPE_COLUMNS = ("kind", "x", "y", "theta", "a", "b")
KIND_CODES = {"box": 0, "disc": 1, "person": 2}  # as carried in SimTruth.obstacles


# --- compiled kernels ---------------------------------------------------------------------------

@njit(cache=True, nogil=True)
def _ray_shapes_kernel(xs, ys, angles, shapes, out):
    """out[i] = min(out[i], distance along ray i to the first shape it enters); a ray starting
    inside a shape returns 0."""
    n = shapes.shape[0]
    for i in range(angles.shape[0]):
        dx = math.cos(angles[i])
        dy = math.sin(angles[i])
        best = out[i]
        for j in range(n):
            kind = shapes[j, 0]
            cx = shapes[j, 1]
            cy = shapes[j, 2]
            px = xs[i] - cx
            py = ys[i] - cy
            if kind == 0.0:
                r = shapes[j, 4]
                # |p + t d|^2 = r^2, |d| = 1
                bq = px * dx + py * dy
                cq = px * px + py * py - r * r
                if cq <= 0.0:
                    best = 0.0
                    continue
                if bq >= 0.0:
                    continue
                disc = bq * bq - cq
                if disc < 0.0:
                    continue
                t = -bq - math.sqrt(disc)
                if t < best:
                    best = t
            else:
                c = math.cos(shapes[j, 3])
                s = math.sin(shapes[j, 3])
                hl = shapes[j, 4]
                hw = shapes[j, 5]
                # the ray in the box frame, slab test
                u = c * px + s * py
                v = -s * px + c * py
                du = c * dx + s * dy
                dv = -s * dx + c * dy
                tmin = -1e300
                tmax = 1e300
                hit = True
                for k in range(2):
                    o = u if k == 0 else v
                    d = du if k == 0 else dv
                    h = hl if k == 0 else hw
                    if abs(d) < 1e-15:
                        if o < -h or o > h:
                            hit = False
                            break
                    else:
                        t1 = (-h - o) / d
                        t2 = (h - o) / d
                        if t1 > t2:
                            t1, t2 = t2, t1
                        if t1 > tmin:
                            tmin = t1
                        if t2 < tmax:
                            tmax = t2
                if not hit or tmax < tmin or tmax < 0.0:
                    continue
                t = tmin if tmin > 0.0 else 0.0
                if t < best:
                    best = t
        out[i] = best


@njit(cache=True, nogil=True, inline="always")
def _to_world(cx, cy, c, s, u, v):
    """Point (u, v) of the frame at (cx, cy) with axes (c, s), in the world frame."""
    return cx + c * u - s * v, cy + s * u + c * v


@njit(cache=True, nogil=True)
def _point_rect_distance(px, py, cx, cy, c, s, u0, u1, v0, v1):
    """Distance from (px, py) to the rectangle [u0, u1] x [v0, v1] in the frame at (cx, cy) with
    axes (c, s), and the closest point of the rectangle (world frame)."""
    dx = px - cx
    dy = py - cy
    u = c * dx + s * dy
    v = -s * dx + c * dy
    qu = min(max(u, u0), u1)
    qv = min(max(v, v0), v1)
    qx, qy = _to_world(cx, cy, c, s, qu, qv)
    return math.hypot(px - qx, py - qy), qx, qy


@njit(cache=True, nogil=True, inline="always")
def _keep_nearer(near, j, best, d, px, py):
    """The smaller of ``best`` and ``d``; when ``d`` is smaller, ``near[j]`` becomes (px, py)."""
    if d < best:
        near[j, 0] = px
        near[j, 1] = py
        return d
    return best


@njit(cache=True, nogil=True)
def _footprint_shapes_kernel(x, y, theta, front, rear, half_width, shapes, dist, near):
    """dist[j]: distance from the footprint [-rear, front] x [-half_width, half_width] at
    (x, y, theta) to shape j (0 when overlapping); near[j]: the footprint's point closest to it
    (for an overlap: the footprint point closest to the shape's centre)."""
    c = math.cos(theta)
    s = math.sin(theta)
    fu = np.array((front, front, -rear, -rear))
    fv = np.array((half_width, -half_width, -half_width, half_width))
    for j in range(shapes.shape[0]):
        cx = shapes[j, 1]
        cy = shapes[j, 2]
        if shapes[j, 0] == 0.0:
            r = shapes[j, 4]
            d, qx, qy = _point_rect_distance(cx, cy, x, y, c, s, -rear, front, -half_width, half_width)
            dist[j] = max(d - r, 0.0)
            near[j, 0] = qx
            near[j, 1] = qy
            continue
        bc = math.cos(shapes[j, 3])
        bs = math.sin(shapes[j, 3])
        hl = shapes[j, 4]
        hw = shapes[j, 5]
        bu = np.array((hl, hl, -hl, -hl))
        bv = np.array((hw, -hw, -hw, hw))
        # separating axes: the footprint's two and the box's two
        overlap = True
        for axis in range(4):
            if axis < 2:
                ax, ay = (c, s) if axis == 0 else (-s, c)
            else:
                ax, ay = (bc, bs) if axis == 2 else (-bs, bc)
            amin = 1e300
            amax = -1e300
            bmin = 1e300
            bmax = -1e300
            for k in range(4):
                wx, wy = _to_world(x, y, c, s, fu[k], fv[k])
                p = wx * ax + wy * ay
                amin = min(amin, p)
                amax = max(amax, p)
                wx, wy = _to_world(cx, cy, bc, bs, bu[k], bv[k])
                p = wx * ax + wy * ay
                bmin = min(bmin, p)
                bmax = max(bmax, p)
            if amax <= bmin or bmax <= amin:
                overlap = False
                break
        if overlap:
            dist[j] = 0.0
            _d, qx, qy = _point_rect_distance(cx, cy, x, y, c, s, -rear, front, -half_width, half_width)
            near[j, 0] = qx
            near[j, 1] = qy
            continue
        # disjoint convex polygons: the distance is reached at a vertex of one of them
        best = 1e300
        for k in range(4):
            # a footprint corner against the box (the corner is the footprint's nearest point),
            # then a box corner against the footprint (its nearest point on the footprint)
            wx, wy = _to_world(x, y, c, s, fu[k], fv[k])
            d, _qx, _qy = _point_rect_distance(wx, wy, cx, cy, bc, bs, -hl, hl, -hw, hw)
            best = _keep_nearer(near, j, best, d, wx, wy)
            wx, wy = _to_world(cx, cy, bc, bs, bu[k], bv[k])
            d, qx, qy = _point_rect_distance(wx, wy, x, y, c, s, -rear, front, -half_width, half_width)
            best = _keep_nearer(near, j, best, d, qx, qy)
        dist[j] = best


def cast_shapes(xs: np.ndarray, ys: np.ndarray, angles: np.ndarray, shapes: np.ndarray, ranges: np.ndarray) -> None:
    """Shorten ``ranges`` (in place, float64) to the first shape each ray enters."""
    if shapes.shape[0]:
        _ray_shapes_kernel(xs, ys, angles, shapes, ranges)


def footprint_shape_distances(pose: Sequence[float], front_m: float, rear_m: float, half_width_m: float,
                              shapes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distances (N,), closest footprint points (N, 2)) from the footprint at ``pose`` to each shape."""
    n = shapes.shape[0]
    dist = np.empty(n)
    near = np.empty((n, 2))
    if n:
        _footprint_shapes_kernel(float(pose[0]), float(pose[1]), float(pose[2]), float(front_m), float(rear_m),
                                 float(half_width_m), shapes, dist, near)
    return dist, near


# --- the obstacles over time --------------------------------------------------------------------

class _Walk:
    """A person's walk: a polyline at constant speed (closed when looping)."""

    def __init__(self, waypoints: Sequence[Sequence[float]], speed: float, loop: bool, start: float) -> None:
        pts = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        if loop and len(pts) > 1:
            pts = np.vstack([pts, pts[:1]])
        seg = np.hypot(np.diff(pts[:, 0]), np.diff(pts[:, 1]))
        self.pts = pts
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.cum[-1])
        self.speed = float(speed)
        self.loop = bool(loop)
        self.start = float(start)
        # heading of each segment; a person standing still faces along its first segment
        headings = np.arctan2(np.diff(pts[:, 1]), np.diff(pts[:, 0])) if len(pts) > 1 else np.zeros(1)
        self.headings = headings if len(headings) else np.zeros(1)

    def pose(self, t: float) -> tuple[float, float, float, float, float]:
        """(x, y, heading, vx, vy) at t seconds from the start of the simulation."""
        if self.length <= 0.0:
            p = self.pts[0]
            return float(p[0]), float(p[1]), float(self.headings[0]), 0.0, 0.0
        s = max(0.0, t - self.start) * self.speed
        moving = t > self.start
        if self.loop:
            s = s % self.length
        elif s >= self.length:
            p = self.pts[-1]
            return float(p[0]), float(p[1]), float(self.headings[-1]), 0.0, 0.0
        i = int(np.searchsorted(self.cum, s, side="right")) - 1
        i = min(max(i, 0), len(self.cum) - 2)
        seg = self.cum[i + 1] - self.cum[i]
        f = 0.0 if seg <= 0 else (s - self.cum[i]) / seg
        a, b = self.pts[i], self.pts[i + 1]
        h = float(self.headings[i])
        v = self.speed if moving else 0.0
        return (float(a[0] + f * (b[0] - a[0])), float(a[1] + f * (b[1] - a[1])), h,
                v * math.cos(h), v * math.sin(h))


class ObstacleSet:
    """The scenario's obstacles on the sim clock (see the module docstring)."""

    def __init__(self, specs: Sequence[Any], t0: float = 0.0) -> None:
        self.specs = list(specs)
        self.t0 = float(t0)
        n = len(self.specs)
        self._static = np.zeros((n, 6))
        self._appear = np.zeros(n)
        self._vanish = np.full(n, np.inf)
        self._kind_code = np.zeros(n)
        self._walks: dict[int, _Walk] = {}
        for i, sp in enumerate(self.specs):
            self._appear[i] = sp.appear_s
            if sp.vanish_s is not None:
                self._vanish[i] = sp.vanish_s
            self._kind_code[i] = KIND_CODES[sp.type]
            if sp.type == "box":
                self._static[i] = (BOX, sp.x, sp.y, sp.theta, 0.5 * sp.length, 0.5 * sp.width)
            elif sp.type == "disc":
                self._static[i] = (DISC, sp.x, sp.y, 0.0, sp.radius, sp.radius)
            else:
                self._static[i] = (DISC, 0.0, 0.0, 0.0, sp.radius, sp.radius)
                self._walks[i] = _Walk(sp.waypoints, sp.speed_mps, sp.loop, sp.start_s)
        self._cache_t = math.nan
        self._cache: tuple[np.ndarray, np.ndarray, np.ndarray] = (np.zeros((0, 6)), np.zeros(0, dtype=np.int64),
                                                                  np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.specs)

    def restart(self, t0: float) -> None:
        """Count the scenario's times from Clock time ``t0`` from now on."""
        self.t0 = float(t0)
        self._cache_t = math.nan

    @property
    def has_moving(self) -> bool:
        return bool(self._walks)

    def _at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if t == self._cache_t:
            return self._cache
        rel = t - self.t0
        present = np.nonzero((self._appear <= rel) & (rel < self._vanish))[0]
        shapes = self._static[present].copy()
        vel = np.zeros((len(present), 2))
        for k, i in enumerate(present):
            walk = self._walks.get(int(i))
            if walk is not None:
                x, y, h, vx, vy = walk.pose(rel)
                shapes[k, 1:4] = (x, y, h)
                vel[k] = (vx, vy)
        self._cache_t = t
        self._cache = (shapes, present, vel)
        return self._cache

    def shapes_at(self, t: float) -> np.ndarray:
        """(N, 6) shapes present at Clock time t (rows: ``SHAPE_COLUMNS``). Do not modify."""
        return self._at(t)[0]

    def present_indices(self, t: float) -> np.ndarray:
        """Scenario entry index of each row of ``shapes_at(t)``."""
        return self._at(t)[1]

    def velocities_at(self, t: float) -> np.ndarray:
        """(N, 2) velocity (m/s, map frame) of each row of ``shapes_at(t)``."""
        return self._at(t)[2]

    def truth_rows(self, t: float) -> np.ndarray:
        """(N, 7) for ``SimTruth.obstacles``: index, kind (0 box, 1 disc, 2 person), x, y, theta,
        length, width (a disc's length and width are its diameter)."""
        shapes, idx, _vel = self._at(t)
        out = np.empty((len(idx), 7))
        out[:, 0] = idx
        out[:, 1] = self._kind_code[idx]
        out[:, 2:5] = shapes[:, 1:4]
        out[:, 5] = 2.0 * shapes[:, 4]
        out[:, 6] = 2.0 * shapes[:, 5]
        return out

    def check_inside(self, x0: float, y0: float, x1: float, y1: float, where: str = "obstacles") -> None:
        """Raise ``ValueError`` naming the entry and key of the first shape that reaches outside
        the map's extent [x0, x1] x [y0, y1]."""
        def out(x: float, y: float, r: float) -> bool:
            return x - r < x0 or x + r > x1 or y - r < y0 or y + r > y1

        bounds = f"the map spans x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} m"
        for i, sp in enumerate(self.specs):
            if sp.type == "person":
                for k, (x, y) in enumerate(sp.waypoints):
                    if out(x, y, sp.radius):
                        raise ValueError(f"{where}[{i}].waypoints[{k}]: a person of radius {sp.radius} m at "
                                         f"({x}, {y}) is outside the map ({bounds})")
                continue
            if sp.type == "disc":
                ex = ey = sp.radius
            else:
                c, s = abs(math.cos(sp.theta)), abs(math.sin(sp.theta))
                ex = 0.5 * (sp.length * c + sp.width * s)
                ey = 0.5 * (sp.length * s + sp.width * c)
            for key, bad in (("x", sp.x - ex < x0 or sp.x + ex > x1), ("y", sp.y - ey < y0 or sp.y + ey > y1)):
                if bad:
                    raise ValueError(f"{where}[{i}].{key}: the {sp.type} at ({sp.x}, {sp.y}) reaches outside the "
                                     f"map ({bounds})")


def load_scenario(path: str | os.PathLike[str]) -> list[Any]:
    """The obstacle entries of a scenario file (YAML, one key ``obstacles:``), validated like
    the config: ``ConfigError`` naming the file, the entry index and the key."""
    from ..config import ConfigError, read_yaml
    from ..config.base import ValidationError, format_validation_error
    from ..config.sim import Scenario

    source = os.fspath(path)
    data = read_yaml(source, source)
    if not isinstance(data, dict):
        raise ConfigError(source, [f"<root>: must be a mapping with the key 'obstacles', got {type(data).__name__}"])
    try:
        return list(Scenario.model_validate(data).obstacles)
    except ValidationError as exc:
        raise ConfigError(source, format_validation_error(exc)) from None


def scenario_run(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The run a shipped scenario was written for, from its header comment lines (``# map:``,
    ``# start: X Y THETA``, ``# goals: X,Y X,Y ...``, ``# expect: OUTCOME [REASON]``, optional
    ``# loc_tolerance_m: D``, ``# time_scale: S`` (the fastest sim time scale the scenario is run
    at by default: the daemon and the world keep up with it on a 2-core machine) and
    ``# set: KEY=VALUE ...`` (dotted config overrides, values in YAML, e.g. ``controller.law=rpp``));
    keys ``map``, ``start``, ``goals``, ``expect``, ``expect_reason``, ``loc_tolerance_m`` and
    ``time_scale`` (None when not given), ``overrides`` (dotted key -> value). The schema itself
    is the ``obstacles:`` list only: this is the benches' and tests' convention, not part of it."""
    import yaml

    out: dict[str, Any] = {"loc_tolerance_m": None, "time_scale": None, "overrides": {}}
    with open(os.fspath(path), encoding="utf-8") as fh:
        for line in fh:
            if not line.startswith("#"):
                break
            key, _, value = line[1:].partition(":")
            key, value = key.strip(), value.strip()
            if key == "map":
                out["map"] = value
            elif key == "start":
                out["start"] = tuple(float(v) for v in value.split())
            elif key == "goals":
                out["goals"] = [tuple(float(v) for v in g.split(",")) for g in value.split()]
            elif key == "loc_tolerance_m":
                out["loc_tolerance_m"] = float(value)
            elif key == "time_scale":
                out["time_scale"] = float(value)
            elif key == "set":
                for item in value.split():
                    dotted, eq, raw = item.partition("=")
                    if not eq or not dotted or not raw:
                        raise ValueError(f"{os.fspath(path)}: '# set:' takes KEY=VALUE items, got {item!r}")
                    out["overrides"][dotted] = yaml.safe_load(raw)
            elif key == "expect":
                parts = value.split()
                out["expect"], out["expect_reason"] = parts[0], (parts[1] if len(parts) > 1 else "")
    missing = [k for k in ("map", "start", "goals", "expect") if k not in out]
    if missing:
        raise ValueError(f"{os.fspath(path)}: header comment lines missing: {', '.join(missing)}")
    return out
