"""Obstacle inflation: which cells the robot's reference point (base_link) may occupy.

Two rules:

* ``seed_square`` -- the seed's boundary increase (§5.1): a cell is an obstacle when its PGM byte
  is below ``free_threshold_byte`` (250, i.e. p > 0.0196 by eq. 5.1, so unknown 205 counts too);
  every free cell within B cells of an obstacle in the square (Chebyshev) neighbourhood becomes
  boundary. The square over-inflates along the diagonals by a factor sqrt(2).
* ``round`` -- the better default: a cell is inflated when the Euclidean distance between its
  centre and the centre of the nearest obstacle cell is at most the robot radius (in cells), from
  the exact Euclidean distance transform of ``amrd.maps.distance`` (saturated at the radius).

The result is a cost-class grid in the ``OccupancyGrid`` layout (row 0 at the origin):
FREE 0, INFLATED 1 (the seed's dark grey boundary), OBSTACLE 2, UNKNOWN 3. Only FREE is traversable
(UNKNOWN is FREE as well when ``unknown_is_free``). Pure numpy + numba, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from ..maps.distance import squared_distance_transform

FREE = 0
INFLATED = 1
OBSTACLE = 2
UNKNOWN = 3


class InflationError(ValueError):
    """Bad input to the inflation functions (shape, dtype or parameter)."""


def occupancy_threshold_pct(free_threshold_byte: int) -> float:
    """The occupancy percent equivalent of the seed's byte threshold: byte >= t <=> occ <= this.

    Eq. 5.1: p = (255 - x) / 255, so x >= 250 <=> p <= 5/255 <=> occupancy <= 1.96 %.
    """
    if not 0 <= int(free_threshold_byte) <= 255:
        raise InflationError(f"free_threshold_byte must be in 0..255, got {free_threshold_byte!r}")
    return 100.0 * (255 - int(free_threshold_byte)) / 255.0


def classify_grid(data: np.ndarray, *, free_threshold_byte: int, unknown_is_free: bool) -> np.ndarray:
    """Cost classes (FREE / OBSTACLE / UNKNOWN) of an int8 occupancy grid, before inflation.

    A known cell is FREE when its occupancy is at most the percent equivalent of the byte
    threshold; an unknown (-1) cell is UNKNOWN, or FREE when ``unknown_is_free``.
    """
    d = np.asarray(data)
    if d.ndim != 2 or d.size == 0:
        raise InflationError(f"occupancy grid must be a non-empty 2-D array, got shape {d.shape}")
    if d.dtype != np.int8:
        raise InflationError(f"occupancy grid must be int8 (-1 unknown, 0..100), got {d.dtype}")
    limit = occupancy_threshold_pct(free_threshold_byte)
    cls = np.full(d.shape, OBSTACLE, dtype=np.uint8)
    cls[(d >= 0) & (d.astype(np.float64) <= limit + 1e-9)] = FREE
    cls[d < 0] = FREE if unknown_is_free else UNKNOWN
    return cls


def classify_image(image: np.ndarray, *, free_threshold_byte: int, unknown_is_free: bool,
                   unknown_byte: int | None = None) -> np.ndarray:
    """Cost classes straight from the PGM bytes (top row first), the seed's own rule (§5.1).

    Byte >= threshold: FREE, otherwise OBSTACLE. When ``unknown_byte`` is given (map_saver writes
    205), those pixels are UNKNOWN (or FREE with ``unknown_is_free``). Returned in the grid layout
    (row 0 at the origin, i.e. the image flipped upside down).
    """
    img = np.asarray(image)
    if img.ndim != 2 or img.size == 0:
        raise InflationError(f"map image must be a non-empty 2-D array, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise InflationError(f"map image must be uint8 grey bytes, got {img.dtype}")
    occupancy_threshold_pct(free_threshold_byte)  # validates the threshold
    cls = np.where(img >= free_threshold_byte, FREE, OBSTACLE).astype(np.uint8)
    if unknown_byte is not None and unknown_byte < free_threshold_byte:
        cls[img == unknown_byte] = FREE if unknown_is_free else UNKNOWN
    return np.ascontiguousarray(cls[::-1])


def _sources(cls: np.ndarray) -> np.ndarray:
    """Cells that push the robot away: obstacles and (not traversable) unknown cells."""
    return (cls == OBSTACLE) | (cls == UNKNOWN)


def inflate_square(cls: np.ndarray, boundary_cells: int) -> np.ndarray:
    """The seed's boundary increase: FREE cells within ``boundary_cells`` (Chebyshev) of a source
    become INFLATED. Separable sliding-window maximum through prefix sums (O(cells))."""
    cls = _check_cls(cls)
    b = int(boundary_cells)
    if b < 0:
        raise InflationError(f"boundary_cells must be >= 0, got {boundary_cells!r}")
    out = cls.copy()
    if b == 0:
        return out
    src = _sources(cls).astype(np.int32)
    near = _window_any(_window_any(src, b, axis=0), b, axis=1)
    out[(cls == FREE) & (near > 0)] = INFLATED
    return out


def _window_any(a: np.ndarray, b: int, axis: int) -> np.ndarray:
    """out[i] = sum of a[i-b .. i+b] along ``axis`` (clipped at the borders)."""
    n = a.shape[axis]
    cs = np.cumsum(a, axis=axis, dtype=np.int64)
    cs = np.concatenate([np.zeros_like(np.take(cs, [0], axis=axis)), cs], axis=axis)
    hi = np.minimum(np.arange(n) + b + 1, n)
    lo = np.maximum(np.arange(n) - b, 0)
    return np.take(cs, hi, axis=axis) - np.take(cs, lo, axis=axis)


def inflate_round(cls: np.ndarray, radius_cells: float) -> np.ndarray:
    """FREE cells whose centre is within ``radius_cells`` of a source cell's centre -> INFLATED."""
    return inflate_round_layers(cls, (radius_cells,))[0]


def inflate_round_layers(cls: np.ndarray, radii_cells) -> list[np.ndarray]:
    """``inflate_round`` for each radius, from one distance transform (the planner's bare and
    preferred-clearance layers differ only in the radius)."""
    cls = _check_cls(cls)
    radii = [float(r) for r in radii_cells]
    for r in radii:
        if not (r >= 0.0 and math.isfinite(r)):
            raise InflationError(f"inflation radius must be a finite number >= 0 (cells), got {r!r}")
    outs = [cls.copy() for _ in radii]
    largest = max(radii, default=0.0)
    if largest == 0.0:
        return outs
    # only distances up to the largest radius matter: the saturated transform is exact there
    d2 = squared_distance_transform(_sources(cls), max_cells=math.ceil(largest))
    free = cls == FREE
    for out, r in zip(outs, radii):
        if r > 0.0:
            out[free & (d2 <= r * r + 1e-9)] = INFLATED
    return outs


def _check_cls(cls: np.ndarray) -> np.ndarray:
    c = np.asarray(cls)
    if c.ndim != 2 or c.size == 0 or c.dtype != np.uint8:
        raise InflationError(f"cost classes must be a non-empty 2-D uint8 array, got {c.dtype} {c.shape}")
    if c.max() > UNKNOWN:
        raise InflationError(f"cost classes must be FREE/INFLATED/OBSTACLE/UNKNOWN (0..3), got a {int(c.max())}")
    return c


def inflate(cls: np.ndarray, *, mode: str, boundary_cells: int | None = None, radius_cells: float | None = None) -> np.ndarray:
    """Dispatch on the config's ``planner.inflation``: ``seed_square`` needs ``boundary_cells``,
    ``round`` ``radius_cells`` (the other is not used)."""
    return inflate_with_margin(cls, mode=mode, boundary_cells=boundary_cells, radius_cells=radius_cells)[0]


def inflate_with_margin(cls: np.ndarray, *, mode: str, boundary_cells: int | None = None, radius_cells: float | None = None,
                        margin_cells: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """The inflation and, with ``margin_cells`` > 0, the same inflation grown by the margin
    (``seed_square``: by ceil(margin) cells); ``None`` for the grown one without a margin."""
    m = float(margin_cells)
    if not (m >= 0.0 and math.isfinite(m)):
        raise InflationError(f"margin must be a finite number >= 0 (cells), got {margin_cells!r}")
    if mode == "seed_square":
        if boundary_cells is None:
            raise InflationError("seed_square inflation needs boundary_cells")
        bare = inflate_square(cls, boundary_cells)
        return bare, (inflate_square(cls, boundary_cells + math.ceil(m)) if m > 0 else None)
    if mode == "round":
        if radius_cells is None:
            raise InflationError("round inflation needs radius_cells")
        if m == 0:
            return inflate_round(cls, radius_cells), None
        bare, grown = inflate_round_layers(cls, (radius_cells, float(radius_cells) + m))
        return bare, grown
    if mode == "none":
        bare = _check_cls(cls).copy()
        return bare, (bare.copy() if m > 0 else None)
    raise InflationError(f"inflation mode must be round, seed_square or none, got {mode!r}")
