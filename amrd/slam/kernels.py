"""Compiled kernels of the scan matcher: the whole per-scan path (seed §2.2.1, eq. 2.2-2.7).

Six kernels, all ``@njit(cache=True, nogil=True)``, shared by every caller:

``scan_to_points``      range filter, spacing filter, de-skew and laser -> base_link transform.
``match_levels``        Gauss-Newton of eq. 2.5 on every map level, coarse to fine, in one call.
``correlative_search``  brute-force search of a pose window (recovery when Gauss-Newton fails).
``update_map``          ray-cast map update of one level with hector's marks (free / occupied);
                        ``update_levels`` runs it on every level in one call.
``interpolate``         eq. 2.2-2.7 bilinear value and gradient at arbitrary points, plain or
                        read where the hits fell (what the finest level matches); tests, tools.

Grid coordinates: a world point (x, y) of a level with origin (ox, oy) and cell size ``res`` sits
at fractional cell coordinates ``gx = (x - ox) / res`` (column), ``gy = (y - oy) / res`` (row);
cell (r, c) covers [c, c+1) x [r, r+1) and its value is taken at its centre (c + 0.5, r + 0.5),
matching ``amrd.maps.OccupancyGrid``. The matcher works in cell units of the level for the
translation (as hector does) so that the Hessian is well scaled on every level.

``value`` arrays hold what the matcher matches against: the occupancy probability of a cell,
except that cells believed free (log-odds < 0) count as 0 (hector's convention), and so do cells
never observed (an endpoint in unexplored space is not a match).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..maps.lines import line_start, line_step

# Stats vector written by gauss_newton (index names used by the Python side).
ST_H = 0  # 9 entries: Hessian (data term only), row-major, cell units for translation
ST_SCORE = 9  # sum of M over endpoints inside the grid
ST_INSIDE = 10  # endpoints inside the grid
ST_MATCHED = 11  # endpoints touching a cell believed occupied (one of the 4 neighbours > 0.5)
ST_RESID = 12  # sum of (1 - M)^2 over endpoints inside the grid
ST_ITERS = 13  # iterations actually run
ST_SIZE = 14  # then the data-term gradient b (3 entries)
# What the matcher judges a match by, computed in the kernel from the entries above (so the
# per-scan Python side only copies numbers; at 360 beams it was a tenth of the time per scan).
ST_COND = 17  # translation eigenvalue ratio lmin / lmax of the data Hessian, 0 without information
ST_INFO = 18  # largest translation eigenvalue of the data Hessian (per cell^2), 0 without information
ST_COV_OK = 19  # 1 when ST_COV holds a finite covariance, else 0
ST_COV = 20  # 9 entries: the match's covariance over (x, y, theta), m^2 / rad^2, row-major (see _judge_stats)
ST_HLINES = 29  # 3 entries (00, 01, 11): the translation Hessian with each straight surface's terms on its normal (_surface_sums)
ST_LEN = 32  # entries of a stats vector

# The scan's surfaces (``_surface_sums``): one ends where the next endpoint is farther than a
# straight surface seen at this incidence could put it (the adaptive breakpoint of Borges and
# Aldon, 2004, lambda = 10 deg), plus this many cells (an endpoint's noise against a grid) ...
SURFACE_BREAK_SIN = math.sin(math.radians(10.0))
SURFACE_BREAK_CELLS = 3.0
# ... and its endpoints lie on a line when their scatter's minor axis is below this share of its
# major one (a wall seen over 0.1 m with 1 cm of range noise: 0.12; a corner, a post: near 1)
SURFACE_LINE_RATIO = 0.2

# A cell's mean hit position is a running mean over at most this many hits.
HIT_MEAN_WINDOW = 32.0


@njit(cache=True, nogil=True, inline="always")
def _quad_at(gx, gy):
    """The bilinear quad around fractional cell coordinates (gx, gy): its lower-left cell's
    column and row (floats, floored) and the point's fractions (fx, fy) inside it."""
    u = gx - 0.5
    v = gy - 0.5
    fu = math.floor(u)
    fv = math.floor(v)
    return fu, fv, u - fu, v - fv


@njit(cache=True, nogil=True, inline="always")
def _quad_outside(c0, r0, h, w):
    """True when one of the four cells of the quad at (column c0, row r0) is off an h x w map."""
    return c0 < 0 or r0 < 0 or c0 + 1 >= w or r0 + 1 >= h


@njit(cache=True, nogil=True, inline="always")
def _quad_cell(value, gx, gy):
    """The quad at (gx, gy) on ``value``: its lower-left cell (c0, r0) as ints, the fractions
    (fx, fy), and whether all four cells are on the map."""
    h, w = value.shape
    fu, fv, fx, fy = _quad_at(gx, gy)
    c0 = int(fu)
    r0 = int(fv)
    return c0, r0, fx, fy, not _quad_outside(c0, r0, h, w)


@njit(cache=True, nogil=True, inline="always")
def _surface_offset(fx, fy, a00, a01, a10, a11, hx00, hx01, hx10, hx11, hy00, hy01, hy10, hy11):
    """The local surface offset d (cell units) of a quad: the mean of its cells' hit offsets
    (hx.., hy..) weighted by bilinear weight times cell value (a..); (0, 0) where the quad holds
    no surface (free and unknown cells carry none)."""
    w00 = (1.0 - fx) * (1.0 - fy) * a00
    w01 = fx * (1.0 - fy) * a01
    w10 = (1.0 - fx) * fy * a10
    w11 = fx * fy * a11
    sw = w00 + w01 + w10 + w11
    if sw > 1e-9:
        return ((w00 * hx00 + w01 * hx01 + w10 * hx10 + w11 * hx11) / sw,
                (w00 * hy00 + w01 * hy01 + w10 * hy10 + w11 * hy11) / sw)
    return 0.0, 0.0


@njit(cache=True, nogil=True, inline="always")
def _load_quad(value, c0, r0, v00, v01, v10, v11, i):
    """Column i of v00..v11: the quad's four cell values (zeros off the map). Returns whether
    all four cells are on the map."""
    h, w = value.shape
    if _quad_outside(c0, r0, h, w):
        v00[i] = 0.0
        v01[i] = 0.0
        v10[i] = 0.0
        v11[i] = 0.0
        return False
    v00[i] = value[r0, c0]
    v01[i] = value[r0, c0 + 1]
    v10[i] = value[r0 + 1, c0]
    v11[i] = value[r0 + 1, c0 + 1]
    return True


@njit(cache=True, nogil=True, inline="always")
def _bilinear_of(fx, fy, a00, a01, a10, a11):
    """Bilinear value and gradient (per cell unit, eq. 2.2-2.7) at fractions (fx, fy) of a quad
    whose cells hold a00 (lower left), a01 (right of it), a10 (above it), a11; and the largest."""
    m = (1.0 - fy) * ((1.0 - fx) * a00 + fx * a01) + fy * ((1.0 - fx) * a10 + fx * a11)
    dmx = (1.0 - fy) * (a01 - a00) + fy * (a11 - a10)
    dmy = (1.0 - fx) * (a10 - a00) + fx * (a11 - a01)
    return m, dmx, dmy, max(max(a00, a01), max(a10, a11))


@njit(cache=True, nogil=True, inline="always")
def _bilinear(value, gx, gy):
    """Bilinear value and gradient (per cell unit) at fractional cell coordinates (eq. 2.2-2.7).

    Returns (M, dM/dgx, dM/dgy, largest of the four cell values, inside). Outside the map (any
    of the four neighbours missing) M = 0 with zero gradient, so such endpoints drop out."""
    c0, r0, fx, fy, inside = _quad_cell(value, gx, gy)
    if not inside:
        return 0.0, 0.0, 0.0, 0.0, False
    m, dmx, dmy, vmax = _bilinear_of(fx, fy, value[r0, c0], value[r0, c0 + 1], value[r0 + 1, c0], value[r0 + 1, c0 + 1])
    return m, dmx, dmy, vmax, True


@njit(cache=True, nogil=True, inline="always")
def _bilinear_at_surface(value, hit_mean, gx, gy):
    """``_bilinear`` evaluated where the hits fell, not at the cell centres.

    A cell's value sits at its centre, so plain bilinear interpolation (piecewise linear across
    a wall) has its maximum on the centre of the occupied cells, up to half a cell from the
    surface the hits came from: Gauss-Newton then pulls endpoints to cell centres (1.6 cm at
    0.05 m cells on walls lying on cell lines). ``hit_mean[r, c]`` holds the mean hit position
    in cell (r, c) relative to its centre (cell units). Their average over the four neighbours,
    weighted by bilinear weight times cell value (free and unknown cells carry no surface), is
    the local offset d of the surface; M is read at (gx, gy) - d, so the maximum lies on the
    mean hit position. The gradient is that of the shifted field (d is taken as locally
    constant, exact along a straight wall)."""
    c0, r0, fx, fy, inside = _quad_cell(value, gx, gy)
    if not inside:
        return 0.0, 0.0, 0.0, 0.0, False
    dx, dy = _surface_offset(fx, fy, value[r0, c0], value[r0, c0 + 1], value[r0 + 1, c0], value[r0 + 1, c0 + 1],
                             hit_mean[r0, c0, 0], hit_mean[r0, c0 + 1, 0], hit_mean[r0 + 1, c0, 0],
                             hit_mean[r0 + 1, c0 + 1, 0], hit_mean[r0, c0, 1], hit_mean[r0, c0 + 1, 1],
                             hit_mean[r0 + 1, c0, 1], hit_mean[r0 + 1, c0 + 1, 1])
    return _bilinear(value, gx - dx, gy - dy)


@njit(cache=True, nogil=True)
def interpolate(value, hit_mean, surface, gx, gy, out):
    """out[i] = (M, dM/dgx, dM/dgy) at (gx[i], gy[i]) in cell units; NaN rows outside the map.

    ``surface``: read where the hits fell (``_bilinear_at_surface``, what the finest level
    matches) instead of the plain bilinear read (``_bilinear``, eq. 2.2-2.7)."""
    for i in range(gx.shape[0]):
        if surface:
            m, dx, dy, _vmax, inside = _bilinear_at_surface(value, hit_mean, gx[i], gy[i])
        else:
            m, dx, dy, _vmax, inside = _bilinear(value, gx[i], gy[i])
        if inside:
            out[i, 0] = m
            out[i, 1] = dx
            out[i, 2] = dy
        else:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan


@njit(cache=True, nogil=True)
def scan_to_points(ranges, angles, trig, time_offsets, min_range, max_range, min_spacing,
                   laser_x, laser_y, laser_th, vx, vy, omega, out):
    """Filter a scan and map its endpoints to base_link at the scan stamp; returns the count.

    ``trig[i]`` = (angle, cos, sin) of beam i as last computed: a scanner's beam angles are
    mostly the same from scan to scan, and their cos / sin were a third of this kernel's time, so
    they are recomputed only where ``angles[i]`` differs (start with NaN angles: all computed).

    Keeps finite ranges in [min_range, max_range]; drops an endpoint nearer than ``min_spacing``
    to the previously kept one (dense scans carry little extra information per point and cost
    time per point). De-skew: point i was measured at ``time_offsets[i]`` after the stamp, while
    the base moved with velocity (vx, vy, omega) (base frame, per second); its endpoint is mapped
    through that small motion so all points refer to the pose at the stamp.
    """
    n = 0
    cl = math.cos(laser_th)
    sl = math.sin(laser_th)
    last_x = 1e30
    last_y = 1e30
    sp2 = min_spacing * min_spacing
    for i in range(ranges.shape[0]):
        r = ranges[i]
        if not (r >= min_range and r <= max_range):  # also rejects NaN
            continue
        a = angles[i]
        if not math.isfinite(a):
            continue
        if trig[i, 0] != a:
            trig[i, 0] = a
            trig[i, 1] = math.cos(a)
            trig[i, 2] = math.sin(a)
        px = r * trig[i, 1]
        py = r * trig[i, 2]
        bx = laser_x + cl * px - sl * py
        by = laser_y + sl * px + cl * py
        t = time_offsets[i]
        if t != 0.0 and math.isfinite(t):
            th = omega * t
            c = math.cos(th)
            s = math.sin(th)
            bx, by = vx * t + c * bx - s * by, vy * t + s * bx + c * by
        dx = bx - last_x
        dy = by - last_y
        if sp2 > 0.0 and dx * dx + dy * dy < sp2:
            continue
        out[n, 0] = bx
        out[n, 1] = by
        last_x = bx
        last_y = by
        n += 1
    return n


# Rows of the work array of ``_sums`` (one column per endpoint; allocated by ``match_levels``).
_W_PX, _W_PY, _W_GX, _W_GY, _W_FX, _W_FY, _W_COL, _W_ROW = 0, 1, 2, 3, 4, 5, 6, 7
_W_V = 8  # 4 rows: the four cell values of the bilinear quad (00, 01, 10, 11)
_W_HM = 12  # 8 rows: the four cells' mean hit offsets, x then y per cell (sub-cell surface only)
_W_ROWS = 20


@njit(cache=True, nogil=True, error_model="numpy")
def _sums(value, hit_mean, surface, ox, oy, inv_res, n_pts, x, y, th, acc, work, ok):
    """One pass over the endpoints at pose (x, y, th) of one level: the data-term Hessian and
    gradient of eq. 2.5 (cell units for translation) and the match quality, into ``acc``
    (the ST_* layout, then b0, b1, b2 at ST_SIZE..ST_SIZE+2). ``surface``: read the sub-cell
    surface (``_bilinear_at_surface``) instead of plain cell-centre interpolation (``_bilinear``).

    The same arithmetic as those two, per endpoint and in the same order (the result is
    bit-identical; tests compare it with ``interpolate``), but
    staged over all endpoints: the arithmetic stages are branch-free loops the compiler turns
    into SIMD code, only the table look-ups are scalar, and the sums run last, in endpoint
    order. Done point by point, the dependency chain of each endpoint (transform, floor, look-up,
    weights, look-up, sums) left the core idle: a pass took twice as long. ``work`` has
    ``_W_ROWS`` rows of at least ``n_pts`` columns, the endpoints in rows _W_PX, _W_PY; ``ok``
    (n_pts booleans) receives which endpoints fell inside the map. error_model="numpy": the one
    division is guarded (sw > 1e-9), and Python's zero-division check would keep the loop scalar."""
    px = work[_W_PX]
    py = work[_W_PY]
    gxa = work[_W_GX]
    gya = work[_W_GY]
    fxa = work[_W_FX]
    fya = work[_W_FY]
    cola = work[_W_COL]
    rowa = work[_W_ROW]
    v00 = work[_W_V]
    v01 = work[_W_V + 1]
    v10 = work[_W_V + 2]
    v11 = work[_W_V + 3]
    c = math.cos(th)
    s = math.sin(th)
    # stage 1: fractional cell coordinates of the bilinear quad
    for i in range(n_pts):
        qx = px[i]
        qy = py[i]
        gx = (x + c * qx - s * qy - ox) * inv_res
        gy = (y + s * qx + c * qy - oy) * inv_res
        gxa[i] = gx
        gya[i] = gy
        cola[i], rowa[i], fxa[i], fya[i] = _quad_at(gx, gy)
    # stage 2: look-ups (outside the map: all four neighbours must exist)
    for i in range(n_pts):
        c0 = int(cola[i])
        r0 = int(rowa[i])
        ok[i] = _load_quad(value, c0, r0, v00, v01, v10, v11, i)
        if not ok[i]:
            if surface:
                for j in range(8):
                    work[_W_HM + j, i] = 0.0
            continue
        if surface:
            work[_W_HM, i] = hit_mean[r0, c0, 0]
            work[_W_HM + 1, i] = hit_mean[r0, c0 + 1, 0]
            work[_W_HM + 2, i] = hit_mean[r0 + 1, c0, 0]
            work[_W_HM + 3, i] = hit_mean[r0 + 1, c0 + 1, 0]
            work[_W_HM + 4, i] = hit_mean[r0, c0, 1]
            work[_W_HM + 5, i] = hit_mean[r0, c0 + 1, 1]
            work[_W_HM + 6, i] = hit_mean[r0 + 1, c0, 1]
            work[_W_HM + 7, i] = hit_mean[r0 + 1, c0 + 1, 1]
    if surface:
        hx00 = work[_W_HM]
        hx01 = work[_W_HM + 1]
        hx10 = work[_W_HM + 2]
        hx11 = work[_W_HM + 3]
        hy00 = work[_W_HM + 4]
        hy01 = work[_W_HM + 5]
        hy10 = work[_W_HM + 6]
        hy11 = work[_W_HM + 7]
        # stage 3: the local surface offset d (value-weighted mean hit offset of the quad) and
        # the quad around (gx, gy) - d, where the surface read is taken
        for i in range(n_pts):
            dx, dy = _surface_offset(fxa[i], fya[i], v00[i], v01[i], v10[i], v11[i], hx00[i], hx01[i], hx10[i],
                                     hx11[i], hy00[i], hy01[i], hy10[i], hy11[i])
            cola[i], rowa[i], fxa[i], fya[i] = _quad_at(gxa[i] - dx, gya[i] - dy)
        # stage 4: look-ups of the shifted quad
        for i in range(n_pts):
            if ok[i]:
                ok[i] = _load_quad(value, int(cola[i]), int(rowa[i]), v00, v01, v10, v11, i)
    # stage 5: bilinear value and gradient (eq. 2.2-2.7) and the rotation Jacobian (eq. 2.7)
    ma = gxa
    dmxa = gya
    dmya = cola
    dtha = rowa
    vmaxa = work[_W_HM]  # (its offsets are consumed)
    for i in range(n_pts):
        m, dmx, dmy, vmax = _bilinear_of(fxa[i], fya[i], v00[i], v01[i], v10[i], v11[i])
        ma[i] = m
        dmxa[i] = dmx
        dmya[i] = dmy
        qx = px[i]
        qy = py[i]
        # d(gx, gy)/d(theta) in cell units (eq. 2.7, scaled by 1/res)
        dtha[i] = (dmx * (-s * qx - c * qy) + dmy * (c * qx - s * qy)) * inv_res
        vmaxa[i] = vmax
    # stage 6: the sums, in endpoint order
    h00 = h01 = h02 = h11 = h12 = h22 = 0.0
    b0 = b1 = b2 = 0.0
    score = 0.0
    resid = 0.0
    inside_n = 0
    matched = 0
    for i in range(n_pts):
        if not ok[i]:
            continue
        m = ma[i]
        dmx = dmxa[i]
        dmy = dmya[i]
        dth = dtha[i]
        inside_n += 1
        score += m
        if vmaxa[i] > 0.5:  # the endpoint touches a cell believed occupied
            matched += 1
        r = 1.0 - m
        resid += r * r
        h00 += dmx * dmx
        h01 += dmx * dmy
        h02 += dmx * dth
        h11 += dmy * dmy
        h12 += dmy * dth
        h22 += dth * dth
        b0 += dmx * r
        b1 += dmy * r
        b2 += dth * r
    acc[0] = h00
    acc[1] = h01
    acc[2] = h02
    acc[3] = h01
    acc[4] = h11
    acc[5] = h12
    acc[6] = h02
    acc[7] = h12
    acc[8] = h22
    acc[ST_SCORE] = score
    acc[ST_INSIDE] = inside_n
    acc[ST_MATCHED] = matched
    acc[ST_RESID] = resid
    acc[ST_SIZE] = b0
    acc[ST_SIZE + 1] = b1
    acc[ST_SIZE + 2] = b2


@njit(cache=True, nogil=True, inline="always")
def _line_normal(k, sx, sy, sxx, sxy, syy):
    """The unit normal (nx, ny) of the line through k points with these sums (their scatter's
    minor axis), or (0, 0) when they are no line (fewer than three, or a scatter whose minor
    axis is over ``SURFACE_LINE_RATIO`` of its major)."""
    if k < 3.0:
        return 0.0, 0.0
    mx = sx / k
    my = sy / k
    cxx = sxx / k - mx * mx
    cxy = sxy / k - mx * my
    cyy = syy / k - my * my
    disc = math.sqrt(max(0.25 * (cxx - cyy) * (cxx - cyy) + cxy * cxy, 0.0))
    lmax = 0.5 * (cxx + cyy) + disc
    lmin = 0.5 * (cxx + cyy) - disc
    if not (lmax > 0.0) or lmin > SURFACE_LINE_RATIO * lmax:
        return 0.0, 0.0
    # the eigenvector of lmin is the longer row of C - lmax I
    ax = cxx - lmax
    ay = cxy
    bx = cxy
    by = cyy - lmax
    if ax * ax + ay * ay >= bx * bx + by * by:
        ex, ey = ax, ay
    else:
        ex, ey = bx, by
    nrm = math.sqrt(ex * ex + ey * ey)
    if nrm < 1e-300:
        return 0.0, 0.0
    return ex / nrm, ey / nrm


@njit(cache=True, nogil=True)
def _surface_sums(n_pts, work, ok, inv_res, stats):
    """ST_HLINES: the translation block of the data-term Hessian at the pose of the last
    ``_sums`` pass (its per-endpoint terms are still in ``work``) with the terms of every
    straight surface projected on its normal. A surface is a run of consecutive endpoints (beam
    order) inside the map that no break separates (``SURFACE_BREAK_*``); it is straight when its
    endpoints lie on a line (``_line_normal``). Along a straight wall the grid's gradient is the
    raster of its cells, no information about where the robot is along it: what is left is the
    information of surfaces that face a direction (the corridor's far end, a door recess, a
    corner, a person)."""
    px = work[_W_PX]
    py = work[_W_PY]
    dmxa = work[_W_GY]
    dmya = work[_W_COL]
    h00 = h01 = h11 = 0.0
    a00 = a01 = a11 = 0.0
    k = sx = sy = sxx = sxy = syy = 0.0
    open_ = False
    lx = ly = 0.0
    slack = SURFACE_BREAK_CELLS / inv_res
    for i in range(n_pts + 1):
        inside = i < n_pts and ok[i]
        join = False
        bx = by = 0.0
        if inside:
            bx = px[i]
            by = py[i]
            if open_:
                rb = math.sqrt(bx * bx + by * by)
                dx = bx - lx
                dy = by - ly
                reach = abs(lx * by - ly * bx) / (max(rb, 1e-9) * SURFACE_BREAK_SIN) + slack
                join = dx * dx + dy * dy <= reach * reach
        if open_ and not join:
            nx, ny = _line_normal(k, sx, sy, sxx, sxy, syy)
            if nx != 0.0 or ny != 0.0:
                ann = nx * nx * a00 + 2.0 * nx * ny * a01 + ny * ny * a11
                a00 = ann * nx * nx
                a01 = ann * nx * ny
                a11 = ann * ny * ny
            h00 += a00
            h01 += a01
            h11 += a11
            a00 = a01 = a11 = 0.0
            k = sx = sy = sxx = sxy = syy = 0.0
            open_ = False
        if inside:
            k += 1.0
            sx += bx
            sy += by
            sxx += bx * bx
            sxy += bx * by
            syy += by * by
            dmx = dmxa[i]
            dmy = dmya[i]
            a00 += dmx * dmx
            a01 += dmx * dmy
            a11 += dmy * dmy
            open_ = True
            lx = bx
            ly = by
    stats[ST_HLINES] = h00
    stats[ST_HLINES + 1] = h01
    stats[ST_HLINES + 2] = h11


@njit(cache=True, nogil=True, inline="always")
def _eigenvector_of(h00, h01, h11, lmin):
    """The unit eigenvector (ex, ey) of the eigenvalue ``lmin`` of the symmetric 2x2 matrix
    [[h00, h01], [h01, h11]]; (0, 0) where it has no direction (H = lmin I)."""
    # (H - lmin I) e = 0: e is orthogonal to the rows of H - lmin I; take the longer row
    ax = h00 - lmin
    ay = h01
    bx = h01
    by = h11 - lmin
    if ax * ax + ay * ay >= bx * bx + by * by:
        ex, ey = -ay, ax
    else:
        ex, ey = -by, bx
    nrm = math.sqrt(ex * ex + ey * ey)
    if nrm < 1e-300:
        return 0.0, 0.0
    return ex / nrm, ey / nrm


@njit(cache=True, nogil=True, inline="always")
def _weak_direction(h00, h01, h11, degenerate_condition):
    """Unit eigenvector (ex, ey) of the smallest eigenvalue of the 2x2 translation Hessian when
    its ratio to the largest is below ``degenerate_condition`` (a corridor, a single wall);
    (0, 0) when both directions are constrained or there is no information at all."""
    tr = h00 + h11
    det = h00 * h11 - h01 * h01
    disc = math.sqrt(max(0.25 * tr * tr - det, 0.0))
    lmax = 0.5 * tr + disc
    lmin = 0.5 * tr - disc
    if not (lmax > 1e-12) or lmin >= degenerate_condition * lmax:
        return 0.0, 0.0
    return _eigenvector_of(h00, h01, h11, lmin)


@njit(cache=True, nogil=True, inline="always")
def _hessian_of(stats):
    """The six distinct entries h00, h01, h02, h11, h12, h22 of the symmetric 3x3 Hessian in
    ``stats`` (ST_H, row-major)."""
    return stats[0], stats[1], stats[2], stats[4], stats[5], stats[8]


@njit(cache=True, nogil=True, inline="always")
def _judge_stats(stats, res0, prior_w_t, prior_w_r):
    """ST_COND, ST_INFO and the covariance (ST_COV_OK, ST_COV) from the finest level's Hessian
    and residual in ``stats``. The covariance is sigma^2 (H + prior)^-1 in metres / radians, with
    sigma^2 the residual per degree of freedom (the prior is part of H so it is finite for a
    degenerate scan, large along the unconstrained direction; closed-form symmetric 3x3
    inverse), plus, along the translation Hessian's weak direction e, what the grid cannot
    resolve there: where the information along e is the raster of straight walls running along
    it (the share of e' H e that ST_HLINES does not hold), the match finds the nearest ripple of
    that raster, not the robot's place along e, so its error along e is uniform over a cell:
    res^2 / 12 times that share (a corridor's walls only: a cell's 14 mm at 0.05 m)."""
    h00, h01, h02, h11, h12, h22 = _hessian_of(stats)
    tr = h00 + h11
    det2 = h00 * h11 - h01 * h01
    disc = math.sqrt(max(tr * tr / 4.0 - det2, 0.0))
    lmax = tr / 2.0 + disc
    lmin = tr / 2.0 - disc
    cond = lmin / lmax if lmax > 1e-12 else 0.0
    stats[ST_COND] = max(cond, 0.0)
    stats[ST_INFO] = max(lmax, 0.0)
    wt = prior_w_t * res0 * res0
    a = h00 + wt
    b = h01
    c = h02
    d = h11 + wt
    e = h12
    f = h22 + prior_w_r
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    det = a * c00 + b * c01 + c * c02
    stats[ST_COV_OK] = 0.0
    if not (math.isfinite(det) and det > 1e-300):
        return
    n_inside = stats[ST_INSIDE]
    sigma2 = max(stats[ST_RESID] / max(n_inside - 3.0, 1.0), 1e-4)
    k = sigma2 / det
    r2 = res0 * res0
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    # the weak direction e (unit eigenvector of lmin) and the raster's share of its information
    ex, ey = _eigenvector_of(h00, h01, h11, lmin)
    raster = 0.0
    if (ex != 0.0 or ey != 0.0) and lmax > 1e-12:
        along = ex * ex * h00 + 2.0 * ex * ey * h01 + ey * ey * h11
        hl = ST_HLINES
        real = ex * ex * stats[hl] + 2.0 * ex * ey * stats[hl + 1] + ey * ey * stats[hl + 2]
        if along > 1e-12:
            raster = min(max(1.0 - real / along, 0.0), 1.0)
    grid = raster * r2 / 12.0
    cov = (k * c00 * r2 + grid * ex * ex, k * c01 * r2 + grid * ex * ey, k * c02 * res0,
           k * c01 * r2 + grid * ex * ey, k * c11 * r2 + grid * ey * ey, k * c12 * res0,
           k * c02 * res0, k * c12 * res0, k * c22)
    ok = True
    for j in range(9):
        stats[ST_COV + j] = cov[j]
        if not math.isfinite(cov[j]):
            ok = False
    stats[ST_COV_OK] = 1.0 if ok else 0.0


@njit(cache=True, nogil=True)
def match_levels(values, hit_means, ox, oy, res0, pts, n_pts, start, prior_w_t, prior_w_r, iterations, top_level,
                 max_step_cells, max_step_rad, tol_cells, tol_coarse_cells, degenerate_condition,
                 surface_switch_cells, pose, stats):
    """Gauss-Newton of eq. 2.5 on levels ``top_level`` .. 0 (coarse to fine) in one call; ``pose``
    receives the result (it starts at ``start``). ``values[k]`` is level k's value grid, cell size
    ``res0 * 2**k``, all levels sharing the origin (ox, oy); ``iterations[k]`` caps the steps on
    level k.

    The data term is hector's: minimise sum (1 - M(S_i(xi)))^2 with the Jacobian of eq. 2.7.
    A weak quadratic prior towards ``start`` (``prior_w_t`` per m^2, ``prior_w_r`` per rad^2)
    makes the system solvable for any scan. Where the translation Hessian of the data is
    degenerate (eigenvalue ratio < ``degenerate_condition``: a corridor, a single wall), the step
    is solved in the constrained subspace only, so the pose along the unconstrained direction
    stays at the prediction instead of sliding on noise. Steps are clamped (``max_step_cells`` per
    axis, ``max_step_rad``); a level stops as soon as its step moves every endpoint by less than
    a tolerance (rotation counted at the mean endpoint range): ``tol_cells`` of a cell on the
    finest level, ``tol_coarse_cells`` of its cells on a coarser one, which only hands the next
    level a start (that level's optimum lies up to half of its own cell away, the cell-centre
    bias of the interpolation), so a scan that is already aligned costs one pass per level. A
    singular or non-finite system stops the level and leaves the pose unchanged.

    ``stats`` (ST_LEN entries) receives the finest level's data-term Hessian and match quality at
    the returned pose (see ST_*, including the covariance); ST_ITERS the steps taken on all levels.
    When the finest level ends at its iteration cap (or a failed solve), the stats of its last
    pass describe the pose before the last step, so one more pass is made at the final pose.

    ``hit_means[k]`` holds level k's per-cell mean hit positions; the finest level is matched
    against the sub-cell surface (``_bilinear_at_surface``) once a plain step is below
    ``surface_switch_cells``, so the optimum lies where the hits fell rather than on cell
    centres; <= 0 matches plain cell-centre interpolation only (hector).
    """
    if stats.shape[0] < ST_LEN:
        raise ValueError("match_levels: stats needs ST_LEN entries")
    pose[0] = start[0]
    pose[1] = start[1]
    pose[2] = start[2]
    work = np.empty((_W_ROWS, max(n_pts, 1)))
    ok = np.empty(max(n_pts, 1), dtype=np.bool_)
    r_sum = 0.0
    for i in range(n_pts):
        work[_W_PX, i] = pts[i, 0]
        work[_W_PY, i] = pts[i, 1]
        r_sum += math.sqrt(pts[i, 0] * pts[i, 0] + pts[i, 1] * pts[i, 1])
    r_mean = r_sum / n_pts if n_pts > 0 else 1.0
    steps = 0
    use_surface = surface_switch_cells > 0.0
    for k in range(top_level, -1, -1):
        value = values[k]
        hit_mean = hit_means[k]
        res = res0 * (1 << k)
        inv_res = 1.0 / res
        wt = prior_w_t * res * res  # per cell^2
        n_iter = iterations[k]
        tol = tol_cells if k == 0 else tol_coarse_cells
        fresh = False  # stats describe the current pose
        # plain cell-centre interpolation finds the basin; on the finest level the sub-cell
        # surface takes over once a step is below surface_switch_cells (it moves the optimum by
        # at most half a cell, and its gradient is only exact close to a surface); <= 0: never
        surface = False
        for _it in range(n_iter):
            x = pose[0]
            y = pose[1]
            th = pose[2]
            _sums(value, hit_mean, surface, ox, oy, inv_res, n_pts, x, y, th, stats, work, ok)
            fresh = surface or k > 0 or not use_surface  # level 0 reports the surface match
            h00, h01, h02, h11, h12, h22 = _hessian_of(stats)
            # prior: w * (start - pose), translation in cell units
            ex = (start[0] - x) * inv_res
            ey = (start[1] - y) * inv_res
            et = start[2] - th
            et = math.atan2(math.sin(et), math.cos(et))
            g0 = stats[ST_SIZE] + wt * ex
            g1 = stats[ST_SIZE + 1] + wt * ey
            g2 = stats[ST_SIZE + 2] + prior_w_r * et
            a00 = h00 + wt
            a11 = h11 + wt
            a22 = h22 + prior_w_r
            wx, wy = _weak_direction(h00, h01, h11, degenerate_condition)
            if wx == 0.0 and wy == 0.0:
                det = (a00 * (a11 * a22 - h12 * h12) - h01 * (h01 * a22 - h12 * h02)
                       + h02 * (h01 * h12 - a11 * h02))
                if not math.isfinite(det) or abs(det) <= 1e-12 * abs(a00 * a11 * a22) or det == 0.0:
                    break
                inv = 1.0 / det
                s0 = inv * (g0 * (a11 * a22 - h12 * h12) - h01 * (g1 * a22 - h12 * g2) + h02 * (g1 * h12 - a11 * g2))
                s1 = inv * (a00 * (g1 * a22 - h12 * g2) - g0 * (h01 * a22 - h12 * h02) + h02 * (h01 * g2 - g1 * h02))
                s2 = inv * (a00 * (a11 * g2 - g1 * h12) - h01 * (h01 * g2 - g1 * h02) + g0 * (h01 * h12 - a11 * h02))
            else:
                # constrained direction u = (-wy, wx); unknowns: a (along u) and the rotation
                ux = -wy
                uy = wx
                huu = ux * ux * a00 + 2.0 * ux * uy * h01 + uy * uy * a11
                hut = ux * h02 + uy * h12
                gu = ux * g0 + uy * g1
                det = huu * a22 - hut * hut
                if not math.isfinite(det) or abs(det) <= 1e-12 * abs(huu * a22) or det == 0.0:
                    break
                a = (gu * a22 - hut * g2) / det
                s2 = (huu * g2 - hut * gu) / det
                s0 = a * ux
                s1 = a * uy
            if not (math.isfinite(s0) and math.isfinite(s1) and math.isfinite(s2)):
                break
            s0 = min(max(s0, -max_step_cells), max_step_cells)
            s1 = min(max(s1, -max_step_cells), max_step_cells)
            s2 = min(max(s2, -max_step_rad), max_step_rad)
            pose[0] = x + s0 * res
            pose[1] = y + s1 * res
            t = th + s2
            pose[2] = math.atan2(math.sin(t), math.cos(t))
            steps += 1
            move = math.sqrt(s0 * s0 + s1 * s1) + abs(s2) * r_mean * inv_res
            if k == 0 and not surface and move < surface_switch_cells:
                surface = True
            elif move < tol:
                break  # the stats of this pass describe the final pose to within tol_cells
            fresh = False
        if k == 0 and not fresh:
            # the finest level's stats must describe the returned pose (iteration cap reached,
            # a zero-iteration level, or a failed solve in the plain phase)
            _sums(value, hit_mean, use_surface, ox, oy, inv_res, n_pts, pose[0], pose[1], pose[2], stats, work, ok)
    stats[ST_ITERS] = steps
    _surface_sums(n_pts, work, ok, 1.0 / res0, stats)
    _judge_stats(stats, res0, prior_w_t, prior_w_r)


@njit(cache=True, nogil=True)
def match_support(value, marks, ox, oy, res, pts, n_pts, x, y, th, lx, ly, out):
    """How much of a scan at pose (x, y, th) the map can judge: ``out`` = (endpoints touching
    a cell believed occupied (one of the four bilinear neighbours > 0.5, as ST_MATCHED counts),
    endpoints the map contradicts, endpoints in space never observed or outside the grid (no
    evidence either way: new ground, far walls mapped only where earlier rays hit them)).
    An endpoint is contradicted when its four neighbours include a cell ever observed (mapped
    space the pose says is empty) or when its beam, from the laser at (lx, ly) (base_link
    frame), crosses a cell believed occupied more than two cells before it (the beam would
    have passed through a known wall). The grids are one level's ``value`` and ``marks`` (0:
    never updated)."""
    h, w = value.shape
    c = math.cos(th)
    s = math.sin(th)
    inv = 1.0 / res
    sx = (x + c * lx - s * ly - ox) * inv  # laser origin, cell units
    sy = (y + s * lx + c * ly - oy) * inv
    matched = 0
    against = 0
    unseen = 0
    for i in range(n_pts):
        ex = (x + c * pts[i, 0] - s * pts[i, 1] - ox) * inv
        ey = (y + s * pts[i, 0] + c * pts[i, 1] - oy) * inv
        c0 = int(math.floor(ex - 0.5))
        r0 = int(math.floor(ey - 0.5))
        if c0 < 0 or r0 < 0 or c0 + 1 >= w or r0 + 1 >= h:
            unseen += 1
            continue
        if (value[r0, c0] > 0.5 or value[r0, c0 + 1] > 0.5 or value[r0 + 1, c0] > 0.5
                or value[r0 + 1, c0 + 1] > 0.5):
            matched += 1
            continue
        if marks[r0, c0] > 0 or marks[r0, c0 + 1] > 0 or marks[r0 + 1, c0] > 0 or marks[r0 + 1, c0 + 1] > 0:
            against += 1
            continue
        # the beam, sampled every half cell, up to two cells short of the endpoint
        dx = ex - sx
        dy = ey - sy
        length = math.sqrt(dx * dx + dy * dy)
        steps = int(2.0 * (length - 2.0))
        blocked = False
        for k in range(1, steps):
            f = 0.5 * k / length
            cc = int(math.floor(sx + f * dx))
            rr = int(math.floor(sy + f * dy))
            if cc < 0 or rr < 0 or cc >= w or rr >= h:
                continue
            if value[rr, cc] > 0.5:
                blocked = True
                break
        if blocked:
            against += 1
        else:
            unseen += 1
    out[0] = matched
    out[1] = against
    out[2] = unseen


@njit(cache=True, nogil=True)
def correlative_search(value, ox, oy, res, pts, n_pts, stride, center, lin_window, ang_window,
                       ang_step, distance_penalty, out):
    """Exhaustive search of translations (one-cell steps within +-lin_window) and rotations
    (``ang_step`` within +-ang_window) around ``center``; scores each pose by the sum of the
    cell values under every ``stride``-th endpoint (nearest cell). ``out`` = (x, y, theta, score,
    points used). Rotations are the outer loop: each rotated point set is scored against every
    translation with integer cell offsets, which is the classic branch-free correlative matcher.
    The score is the mean cell value minus ``distance_penalty`` times the squared offset from the
    centre relative to the window, so that in an ambiguous place (a corridor) the candidate
    nearest the prediction wins instead of an arbitrary one along the ambiguity."""
    h, w = value.shape
    inv_res = 1.0 / res
    n_lin = int(math.floor(lin_window * inv_res + 0.5))
    n_ang = int(math.floor(ang_window / ang_step + 0.5)) if ang_step > 0.0 else 0
    m = (n_pts + stride - 1) // stride
    cells = np.empty((m, 2), dtype=np.int64)
    side = 2 * n_lin + 1
    scores = np.empty(side * side)
    best = -1e300
    bx = center[0]
    by = center[1]
    bt = center[2]
    for ia in range(-n_ang, n_ang + 1):
        th = center[2] + ia * ang_step
        c = math.cos(th)
        s = math.sin(th)
        k = 0
        for i in range(0, n_pts, stride):
            qx = pts[i, 0]
            qy = pts[i, 1]
            cells[k, 0] = int(math.floor((center[0] + c * qx - s * qy - ox) * inv_res))
            cells[k, 1] = int(math.floor((center[1] + s * qx + c * qy - oy) * inv_res))
            k += 1
        scores[:] = 0.0
        for k in range(m):
            col0 = cells[k, 0]
            row0 = cells[k, 1]
            for dj in range(-n_lin, n_lin + 1):
                row = row0 + dj
                if row < 0 or row >= h:
                    continue
                base = (dj + n_lin) * side + n_lin
                for di in range(-n_lin, n_lin + 1):
                    col = col0 + di
                    if col < 0 or col >= w:
                        continue
                    scores[base + di] += value[row, col]
        inv_m = 1.0 / max(m, 1)
        lin_den = 1.0 / max(n_lin * n_lin, 1)
        ang_pen = distance_penalty * (ia * ia) / max(n_ang * n_ang, 1)
        for dj in range(-n_lin, n_lin + 1):
            for di in range(-n_lin, n_lin + 1):
                sc = (scores[(dj + n_lin) * side + n_lin + di] * inv_m
                      - distance_penalty * (di * di + dj * dj) * lin_den - ang_pen)
                if sc > best:
                    best = sc
                    bx = center[0] + di * res
                    by = center[1] + dj * res
                    bt = th
    out[0] = bx
    out[1] = by
    out[2] = math.atan2(math.sin(bt), math.cos(bt))
    out[3] = best
    out[4] = m


@njit(cache=True, nogil=True)
def update_map(logodds, value, marks, hit_mean, track_hits, mark_free, mark_occ, ox, oy, res, pose, origin_x, origin_y,
               pts, n_pts, l_free, l_occ, l_min, l_max):
    """Ray-cast one scan into one level (hector's update): every cell from the laser origin to
    the cell before the endpoint gets ``l_free`` once per scan, the endpoint cell ``l_occ`` once
    (an occupied mark replaces a free update of the same scan, so a wall cell crossed by a
    grazing ray stays occupied). ``marks`` holds the scan mark of each cell's last update;
    callers pass ``mark_free`` < ``mark_occ``, increasing per scan. Log-odds are clamped to
    [l_min, l_max] so a cell can still change its mind after a long time. ``value`` is kept in
    step: probability, 0 for cells believed free. ``hit_mean[r, c]`` = (mean dx, mean dy, hits)
    of the endpoints that fell in the cell, relative to its centre in cell units: every endpoint
    counts (not once per scan: they all locate the surface), as a running mean over at most
    ``HIT_MEAN_WINDOW`` hits so it follows a surface that moves. Returns the number of cells
    touched."""
    h, w = logodds.shape
    inv_res = 1.0 / res
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    sx = (pose[0] + c * origin_x - s * origin_y - ox) * inv_res
    sy = (pose[1] + s * origin_x + c * origin_y - oy) * inv_res
    c0 = int(math.floor(sx))
    r0 = int(math.floor(sy))
    if c0 < 0 or r0 < 0 or c0 >= w or r0 >= h:
        return 0
    touched = 0
    for i in range(n_pts):
        qx = pts[i, 0]
        qy = pts[i, 1]
        ex = (pose[0] + c * qx - s * qy - ox) * inv_res
        ey = (pose[1] + s * qx + c * qy - oy) * inv_res
        c1 = int(math.floor(ex))
        r1 = int(math.floor(ey))
        if c1 < 0 or r1 < 0 or c1 >= w or r1 >= h:
            continue  # hector skips rays whose endpoint leaves the map
        # Bresenham from (r0, c0) to (r1, c1), excluding the end cell
        dr, dc, str_, stc, err = line_start(r0, c0, r1, c1)
        col = c0
        row = r0
        while col != c1 or row != r1:
            if marks[row, col] < mark_free:
                marks[row, col] = mark_free
                l = logodds[row, col] + l_free
                if l < l_min:
                    l = l_min
                logodds[row, col] = l
                value[row, col] = 0.0 if l < 0.0 else 1.0 - 1.0 / (1.0 + math.exp(l))
                touched += 1
            row, col, err = line_step(row, col, err, dr, dc, str_, stc)
        if track_hits:
            nh = hit_mean[row, col, 2]
            if nh < HIT_MEAN_WINDOW:
                nh += 1.0
                hit_mean[row, col, 2] = nh
            inv_nh = 1.0 / nh
            hx = hit_mean[row, col, 0]
            hy = hit_mean[row, col, 1]
            hit_mean[row, col, 0] = hx + (ex - col - 0.5 - hx) * inv_nh
            hit_mean[row, col, 1] = hy + (ey - row - 0.5 - hy) * inv_nh
        mk = marks[row, col]
        if mk < mark_occ:
            l = logodds[row, col]
            if mk == mark_free:
                l -= l_free  # undo this scan's free update of the same cell
            l += l_occ
            if l > l_max:
                l = l_max
            logodds[row, col] = l
            value[row, col] = 0.0 if l < 0.0 else 1.0 - 1.0 / (1.0 + math.exp(l))
            marks[row, col] = mark_occ
            touched += 1
    return touched


@njit(cache=True, nogil=True)
def update_levels(logodds, values, marks, hit_means, surface_levels, mark_free, mark_occ, ox, oy, res0, pose,
                  origin_x, origin_y, pts, n_pts, l_free, l_occ, l_min, l_max):
    """``update_map`` on every level (tuples of per-level arrays, cell size ``res0 * 2**k``,
    shared origin) in one call; returns the cells touched on all levels."""
    touched = 0
    for k in range(len(logodds)):
        touched += update_map(logodds[k], values[k], marks[k], hit_means[k], k < surface_levels, mark_free, mark_occ, ox, oy, res0 * (1 << k),
                              pose, origin_x, origin_y, pts, n_pts, l_free, l_occ, l_min, l_max)
    return touched
