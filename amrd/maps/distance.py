"""Exact Euclidean distance transform of an obstacle mask (one implementation for every user).

AMCL's likelihood field tabulates the distance to the nearest obstacle (saturated at its
``max_dist``); the planner's round inflation needs the squared distance up to the robot radius.
Both run the same transform:

1. Meijster's first phase: per column, the distance in cells to the nearest obstacle, two sweeps
   along the rows (contiguous in memory), capped at ``max_cells + 1``.
2. Felzenszwalb & Huttenlocher's lower envelope of parabolas along each row (O(cells)).

Why the cap is exact: a capped column value is still >= the cap, so any result below
``(max_cells + 1)^2`` comes from uncapped columns and is the true squared distance; a cell whose
true distance exceeds ``max_cells`` therefore never gets a value <= ``max_cells^2``. The cap also
keeps the column distances in int32 and lets a saturated user skip nothing it needs.

Two output stages over the one transform:

``distances_into``     every cell: the squared distance (or its root times a scale); +inf where
                       the distance exceeds ``max_cells`` (``max_cells < 0``: no saturation, +inf
                       only when there is no obstacle at all).
``tabulate_distances`` the cells that are not obstacles: ``out[k, r, c] = lut[min(d2, T - 1), k]``,
                       so a function of the distance (AMCL's Gaussian) is evaluated once per
                       distinct squared distance, not once per cell.

Pure numba (``cache=True, nogil=True``): arrays in, arrays out, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_NO_OBSTACLE = 1.0e20  # "no obstacle in this column within the cap": a parabola that never counts


class DistanceError(ValueError):
    """Bad input to the distance transform (shape, dtype or parameter)."""


@njit(cache=True, nogil=True)
def _column_distances(obstacle, cap):
    """Per column, the distance in cells to the nearest obstacle cell, capped at ``cap``."""
    h, w = obstacle.shape
    g = np.empty((h, w), dtype=np.int32)
    for c in range(w):
        g[0, c] = 0 if obstacle[0, c] else cap
    for r in range(1, h):
        for c in range(w):
            if obstacle[r, c]:
                g[r, c] = 0
            else:
                v = g[r - 1, c] + 1
                g[r, c] = v if v < cap else cap
    for r in range(h - 2, -1, -1):
        for c in range(w):
            v = g[r + 1, c] + 1
            if v < g[r, c]:
                g[r, c] = v
    return g


@njit(cache=True, nogil=True)
def _lower_envelope_1d(f, n, out, v, z):
    """1-D squared distance transform of the sampled function f[0:n] (Felzenszwalb 2012)."""
    k = -1
    for q in range(n):
        fq = f[q]
        if fq >= _NO_OBSTACLE:
            continue  # an infinite parabola never belongs to the envelope
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            p = v[k]
            s = ((fq + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s <= z[k]:
                k -= 1
                if k < 0:
                    break
            else:
                break
        k += 1
        v[k] = q
        z[k] = s if k > 0 else -np.inf
        z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            out[q] = _NO_OBSTACLE
        return
    j = 0
    for q in range(n):
        while z[j + 1] < q:
            j += 1
        p = v[j]
        out[q] = (q - p) * (q - p) + f[p]


@njit(cache=True, nogil=True)
def _row_squared_distances(g, r, cap, f, d, v, z):
    """d[0:w] = squared distances (cells) of row r from the column distances g; >= 1e20: none."""
    w = g.shape[1]
    for c in range(w):
        gv = g[r, c]
        f[c] = _NO_OBSTACLE if gv >= cap else float(gv) * float(gv)
    _lower_envelope_1d(f, w, d, v, z)


@njit(cache=True, nogil=True)
def _cap(obstacle, max_cells):
    h, w = obstacle.shape
    return (h + w + 1) if max_cells < 0 else (max_cells + 1)


@njit(cache=True, nogil=True)
def distances_into(obstacle, max_cells, squared, scale, out):
    """out[r, c] = d2 (``squared``) or sqrt(d2) * ``scale``, d the distance in cells from the
    cell centre to the nearest ``obstacle`` (uint8 H x W) centre; +inf beyond ``max_cells``
    (``max_cells < 0``: unsaturated). ``out`` is float32 or float64 H x W."""
    h, w = obstacle.shape
    cap = _cap(obstacle, max_cells)
    limit = np.inf if max_cells < 0 else float(max_cells) * float(max_cells)
    g = _column_distances(obstacle, cap)
    f = np.empty(w, dtype=np.float64)
    d = np.empty(w, dtype=np.float64)
    v = np.empty(w, dtype=np.int64)
    z = np.empty(w + 1, dtype=np.float64)
    for r in range(h):
        _row_squared_distances(g, r, cap, f, d, v, z)
        for c in range(w):
            dc = d[c]
            if dc >= _NO_OBSTACLE or dc > limit:
                out[r, c] = np.inf
            elif squared:
                out[r, c] = dc
            else:
                out[r, c] = math.sqrt(dc) * scale


@njit(cache=True, nogil=True)
def tabulate_distances(obstacle, max_cells, lut, out):
    """For every cell that is not ``obstacle``: out[k, r, c] = lut[min(d2, T - 1), k].

    ``lut`` is float32 (T, K), indexed by the squared distance in cells d2 (an integer); T - 1
    must be >= ``max_cells``^2 for the table to be exact up to the saturation. ``out`` is float32
    (K, H, W); obstacle cells are left as they are (the caller fills them, e.g. from a second
    call on the complement).
    """
    h, w = obstacle.shape
    cap = max_cells + 1
    g = _column_distances(obstacle, cap)
    f = np.empty(w, dtype=np.float64)
    d = np.empty(w, dtype=np.float64)
    v = np.empty(w, dtype=np.int64)
    z = np.empty(w + 1, dtype=np.float64)
    top = lut.shape[0] - 1
    n_tables = lut.shape[1]
    for r in range(h):
        _row_squared_distances(g, r, cap, f, d, v, z)
        for c in range(w):
            if obstacle[r, c]:
                continue
            dc = d[c]
            k = top if dc >= top else int(dc)
            if n_tables == 2:  # AMCL's distance and log p: unrolled, the generic loop costs 25 %
                out[0, r, c] = lut[k, 0]
                out[1, r, c] = lut[k, 1]
            else:
                for t in range(n_tables):
                    out[t, r, c] = lut[k, t]


def obstacle_mask(mask: np.ndarray, what: str = "obstacle mask") -> np.ndarray:
    """``mask`` (bool or 0/1 integers, 2-D, non-empty) as C-contiguous uint8; DistanceError otherwise."""
    m = np.asarray(mask)
    if m.ndim != 2 or m.size == 0:
        raise DistanceError(f"{what} must be a non-empty 2-D array, got shape {m.shape}")
    if m.dtype != np.bool_ and not np.issubdtype(m.dtype, np.integer):
        raise DistanceError(f"{what} must be boolean (or 0/1 integers), got {m.dtype}")
    return np.ascontiguousarray(m != 0, dtype=np.uint8)


def squared_distance_transform(sources: np.ndarray, max_cells: int | None = None) -> np.ndarray:
    """Exact squared Euclidean distance (cells, float64) from every cell to the nearest True cell.

    With ``max_cells`` the transform is saturated: distances up to ``max_cells`` are exact, the
    farther cells get +inf (cheaper: int32 column distances capped early). Without a source at
    all every distance is +inf.
    """
    src = obstacle_mask(sources, "sources")
    if max_cells is None:
        cells = -1
    else:
        cells = int(max_cells)
        if cells != max_cells or cells < 0:
            raise DistanceError(f"max_cells must be an integer >= 0, got {max_cells!r}")
    out = np.empty(src.shape, dtype=np.float64)
    distances_into(src, cells, True, 1.0, out)
    return out


def warm_up() -> None:
    """Compile (or load from the cache) both output stages for the dtypes the callers use."""
    src = np.zeros((4, 5), dtype=np.uint8)
    src[1, 2] = 1
    distances_into(src, -1, True, 1.0, np.empty((4, 5), dtype=np.float64))
    distances_into(src, -1, False, 0.05, np.empty((4, 5), dtype=np.float32))
    tabulate_distances(src, 2, np.zeros((5, 2), dtype=np.float32), np.empty((2, 4, 5), dtype=np.float32))
