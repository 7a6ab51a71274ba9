"""Bresenham's integer line walk between two cells, as inline numba helpers for the kernels that
trace LiDAR beams through a grid: the obstacle layer's clearing (``amrd.costmap.layer``) and the
SLAM map update (``amrd.slam.kernels``).

``line_start(r0, c0, r1, c1)`` gives the walk's constants and its first error term;
``line_step(r, c, err, ...)`` one step to the next cell. Inlined at numba IR level (scalars in,
scalars out): the kernels compile to the loop they wrote out before.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True, inline="always")
def line_start(r0, c0, r1, c1):  # pragma: no cover - numba
    """(dr, dc, step_r, step_c, err) of the walk from (r0, c0) to (r1, c1): the absolute row and
    column distances, the unit steps along each, and the initial error ``dc - dr``."""
    dc = abs(c1 - c0)
    dr = abs(r1 - r0)
    step_c = 1 if c1 > c0 else -1
    step_r = 1 if r1 > r0 else -1
    return dr, dc, step_r, step_c, dc - dr


@njit(cache=True, nogil=True, inline="always")
def line_step(r, c, err, dr, dc, step_r, step_c):  # pragma: no cover - numba
    """The next cell of the walk and its error term: (r, c, err)."""
    e2 = 2 * err
    if e2 > -dr:
        err -= dr
        c += step_c
    if e2 < dc:
        err += dc
        r += step_r
    return r, c, err
