"""Exact correlative loop search: branch and bound over a stack of max-pooled grids.

Cartographer's FastCorrelativeScanMatcher (Hess et al. 2016, section V), in two kernels:
``max_pool_stack`` precomputes, for heights h = 0 .. depth-1, the grid whose cell (r, c) holds
the largest value of the 2**h x 2**h block of the submap starting there, and
``branch_and_bound`` finds the pose in a window (whole cells of translation, rotation steps so
that the farthest endpoint moves at most one cell) that maximises the mean cell value under the
scan's endpoints. A node of the search is a rotation and a 2**h x 2**h block of translations;
its score on height h's grid bounds the score of every translation in the block from above,
so a block that cannot beat the best leaf so far is cut, and the result is the one an
exhaustive search of the same window would find. Pure numba, arrays in and out.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import kernels


def stack_padding(depth: int) -> int:
    """Cells of padding before row / column 0 of every grid of a stack of ``depth`` heights."""
    return (1 << (depth - 1)) - 1


@njit(cache=True, nogil=True)
def max_pool_stack(value, depth, out):
    """``out`` (depth, H + pad, W + pad) float32, pad = stack_padding(depth): out[h, R, C] is
    the largest value[r, c] over r in R - pad .. R - pad + 2**h - 1 (and likewise c), cells
    outside ``value`` counting 0."""
    h_, w_ = value.shape
    pad = (1 << (depth - 1)) - 1
    H = out.shape[1]
    W = out.shape[2]
    out[0, :, :] = 0
    for r in range(h_):
        for c in range(w_):
            out[0, r + pad, c + pad] = value[r, c]
    # each height from the one below: the max of rows R and R + s, then of columns C and C + s
    # of that, in place (C + s is read before it is written); branch-free inner loops the
    # compiler vectorises (ACES, uint8: 1.6-1.9 -> 0.8-1.1 ms a stack; three compares a cell
    # with bounds tests in the loop before)
    for h in range(1, depth):
        s = 1 << (h - 1)
        src = out[h - 1]
        dst = out[h]
        for R in range(H):
            a = src[R]
            d = dst[R]
            if R + s < H:
                b = src[R + s]
                for C in range(W):
                    d[C] = max(a[C], b[C])
            else:
                for C in range(W):
                    d[C] = a[C]
            for C in range(W - s):
                d[C] = max(d[C], d[C + s])


@njit(cache=True, nogil=True, inline="always")
def _score_above(stack, h, cells, weight, rest, a, m, total_weight, dc, dr, pad, best, vmax, counter):
    """The weighted mean cell value of ``stack`` level ``h`` under the endpoints of angle ``a``
    shifted by (``dc``, ``dr``) cells, or -1 as soon as the endpoints left (``rest[k]``: the
    weight after endpoint k) cannot lift it above ``best`` even at ``vmax`` each: the search
    drops a node that does not beat ``best``, so this stays exact (the margin keeps a rounding
    of the mean from deciding it). ``counter[0]`` counts the endpoints looked up."""
    H = stack.shape[1]
    W = stack.shape[2]
    need = best * total_weight - 1e-9 * (total_weight * vmax + 1.0)
    total = 0
    for k in range(m):
        R = cells[a, k, 1] + dr + pad
        C = cells[a, k, 0] + dc + pad
        if 0 <= R < H and 0 <= C < W:
            total += weight[k] * stack[h, R, C]
        if (k & 15) == 15 and total + rest[k] * vmax < need:
            counter[0] += k + 1
            return -1.0
    counter[0] += m
    return total / total_weight


@njit(cache=True, nogil=True)
def branch_and_bound(stack, ox, oy, res, pts, weight, n_pts, center, n_lin, n_ang, ang_step, min_score, out):
    """Best pose within +-``n_lin`` cells and +-``n_ang`` steps of ``ang_step`` round
    ``center`` (x, y, theta of the scan's frame in the grid's world frame; ``pts`` (n, 2) the
    endpoints in that frame, ``weight`` (n,) int64 the endpoints each stands for, see
    ``voxel_filter``); ``stack`` from ``max_pool_stack`` of the grid whose cell (0, 0)
    has its lower-left corner at (ox, oy), cells of ``res``. ``out`` = (x, y, theta, score,
    nodes scored[, endpoints looked up]); the score is the weighted mean cell value under the
    endpoints at the finest height, -1 when nothing reached ``min_score``. A node's score stops as soon
    as it cannot beat the best so far (``_score_above``; the largest cell value bounds each
    endpoint left)."""
    depth = stack.shape[0]
    counter = np.zeros(1, dtype=np.int64)
    vmax = 0.0
    top_grid = stack[depth - 1]
    for r in range(top_grid.shape[0]):
        for c in range(top_grid.shape[1]):
            if top_grid[r, c] > vmax:
                vmax = float(top_grid[r, c])
    pad = (1 << (depth - 1)) - 1
    n_rot = 2 * n_ang + 1
    m = n_pts
    cells = np.empty((n_rot, max(m, 1), 2), dtype=np.int64)
    rest = np.zeros(max(m, 1), dtype=np.int64)  # rest[k]: the weight of the endpoints after k
    total_weight = 0
    for k in range(m - 1, -1, -1):
        rest[k] = total_weight
        total_weight += weight[k]
    total_weight = max(total_weight, 1)
    inv_res = 1.0 / res
    for a in range(n_rot):
        th = center[2] + (a - n_ang) * ang_step
        c = math.cos(th)
        s = math.sin(th)
        for k in range(m):
            qx = pts[k, 0]
            qy = pts[k, 1]
            cells[a, k, 0] = int(math.floor((center[0] + c * qx - s * qy - ox) * inv_res))
            cells[a, k, 1] = int(math.floor((center[1] + s * qx + c * qy - oy) * inv_res))
    top = depth - 1
    step = 1 << top
    per_axis = (2 * n_lin) // step + 1
    n_root = n_rot * per_axis * per_axis
    root_a = np.empty(n_root, dtype=np.int64)
    root_c = np.empty(n_root, dtype=np.int64)
    root_r = np.empty(n_root, dtype=np.int64)
    root_s = np.empty(n_root)
    k = 0
    for a in range(n_rot):
        for i in range(per_axis):
            for j in range(per_axis):
                dc = -n_lin + i * step
                dr = -n_lin + j * step
                root_a[k] = a
                root_c[k] = dc
                root_r[k] = dr
                root_s[k] = _score_above(stack, top, cells, weight, rest, a, m, total_weight, dc, dr, pad, min_score, vmax, counter) if m > 0 else 0.0
                k += 1
    order = np.argsort(-root_s)
    best = min_score
    bx = -1e300
    by = 0.0
    bt = 0.0
    found = False
    if m > 0:
        # the first bound: the centre's own leaf (the prediction). Where the drift is small it
        # scores near the best, and every block that cannot beat it is cut from the start
        # instead of after the first descent; still exact: only a strictly better leaf replaces it
        sc0 = _score_above(stack, 0, cells, weight, rest, n_ang, m, total_weight, 0, 0, pad, best, vmax, counter)
        if sc0 > best:
            best = sc0
            bx = center[0]
            by = center[1]
            bt = center[2]
            found = True
    scored = n_root + (1 if m > 0 else 0)
    # depth-first, best child first; each entry (a, dc, dr, h, score)
    cap = 4 * depth + 8
    st_a = np.empty(cap, dtype=np.int64)
    st_c = np.empty(cap, dtype=np.int64)
    st_r = np.empty(cap, dtype=np.int64)
    st_h = np.empty(cap, dtype=np.int64)
    st_s = np.empty(cap)
    ch_c = np.empty(4, dtype=np.int64)
    ch_r = np.empty(4, dtype=np.int64)
    ch_s = np.empty(4)
    for q in range(n_root):
        i = order[q]
        if root_s[i] <= best:
            break  # sorted: no later root can do better
        sp = 0
        st_a[0] = root_a[i]
        st_c[0] = root_c[i]
        st_r[0] = root_r[i]
        st_h[0] = top
        st_s[0] = root_s[i]
        sp = 1
        while sp > 0:
            sp -= 1
            a = st_a[sp]
            dc = st_c[sp]
            dr = st_r[sp]
            h = st_h[sp]
            sc = st_s[sp]
            if sc <= best:
                continue
            if h == 0:
                best = sc
                bx = center[0] + dc * res
                by = center[1] + dr * res
                bt = center[2] + (a - n_ang) * ang_step
                found = True
                continue
            half = 1 << (h - 1)
            nc = 0
            for ii in range(2):
                cc = dc + ii * half
                if cc > n_lin:
                    continue
                for jj in range(2):
                    rr = dr + jj * half
                    if rr > n_lin:
                        continue
                    ch_c[nc] = cc
                    ch_r[nc] = rr
                    ch_s[nc] = _score_above(stack, h - 1, cells, weight, rest, a, m, total_weight, cc, rr, pad, best, vmax, counter)
                    nc += 1
            scored += nc
            # push the worst first, so the best child is popped next
            for _t in range(nc):
                lo = 0
                for u in range(1, nc):
                    if ch_s[u] < ch_s[lo]:
                        lo = u
                if ch_s[lo] > best:
                    st_a[sp] = a
                    st_c[sp] = ch_c[lo]
                    st_r[sp] = ch_r[lo]
                    st_h[sp] = h - 1
                    st_s[sp] = ch_s[lo]
                    sp += 1
                ch_s[lo] = 1e300  # taken
    if found:
        out[0] = bx
        out[1] = by
        out[2] = math.atan2(math.sin(bt), math.cos(bt))
        out[3] = best
    else:
        out[0] = center[0]
        out[1] = center[1]
        out[2] = center[2]
        out[3] = -1.0
    out[4] = scored
    if out.shape[0] > 5:
        out[5] = counter[0]


@njit(cache=True, nogil=True)
def draw_scan(logodds, value, marks, hit_mean, mark_free, mark_occ, ox, oy, res, pose, lx, ly, pts, n_pts, max_range,
              l_free, l_occ, l_min, l_max, near, bbox):
    """One key pose's scan into a submap being drawn: the endpoints within ``max_range`` of the
    laser (at ``lx``, ``ly`` in the base frame) copied to ``near`` and ray-cast
    (``kernels.update_map``, with the hit means); ``bbox`` (row min, row max + 1, column min,
    column max + 1, in cells, clamped to the grid) grown by the box of the laser and those
    endpoints, one cell more each way (what the rays can have touched: the finished submap is
    cropped to it). Returns the endpoints drawn."""
    h = logodds.shape[0]
    w = logodds.shape[1]
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    m = 0
    xmin = xmax = pose[0] + c * lx - s * ly
    ymin = ymax = pose[1] + s * lx + c * ly
    for i in range(n_pts):
        px = pts[i, 0]
        py = pts[i, 1]
        if math.hypot(px - lx, py - ly) <= max_range:
            near[m, 0] = px
            near[m, 1] = py
            m += 1
            x = pose[0] + c * px - s * py
            y = pose[1] + s * px + c * py
            xmin = min(xmin, x)
            xmax = max(xmax, x)
            ymin = min(ymin, y)
            ymax = max(ymax, y)
    bbox[0] = min(bbox[0], max(int((ymin - oy) / res) - 1, 0))
    bbox[1] = max(bbox[1], min(int((ymax - oy) / res) + 2, h))
    bbox[2] = min(bbox[2], max(int((xmin - ox) / res) - 1, 0))
    bbox[3] = max(bbox[3], min(int((xmax - ox) / res) + 2, w))
    kernels.update_map(logodds, value, marks, hit_mean, True, mark_free, mark_occ, ox, oy, res, pose, lx, ly,
                       near, m, l_free, l_occ, l_min, l_max)
    return m


@njit(cache=True, nogil=True)
def pack_submap(logodds, value, marks, hit_mean, r0, r1, c0, c1, value_u8, hit_i8):
    """A finished submap out of the grids it was drawn on: ``value_u8`` (r1 - r0, c1 - c0) =
    rint(value x 255) and ``hit_i8`` (.., 2) = rint(clip(hit mean, -0.5, 0.5) x 254) over rows
    r0 .. r1 - 1 and columns c0 .. c1 - 1 (float32 arithmetic, as numpy does it on these
    arrays), then that box of the log-odds, values and hit means cleared for the next submap,
    row by row. ``marks`` is left as it is: the scan marks only grow (``update_map``), so a
    mark of an older submap never counts as this scan's (ACES: 17.7 -> 13.0 ms for the 26
    submaps, clearing all four grids in the conversion's loop)."""
    f255 = np.float32(255.0)
    f254 = np.float32(254.0)
    lo = np.float32(-0.5)
    hi = np.float32(0.5)
    for r in range(r0, r1):
        vr = value[r]
        hr = hit_mean[r]
        ur = value_u8[r - r0]
        ir = hit_i8[r - r0]
        for c in range(c0, c1):
            ur[c - c0] = np.uint8(np.rint(vr[c] * f255))
            for k in range(2):
                h = hr[c, k]
                if h < lo:
                    h = lo
                elif h > hi:
                    h = hi
                ir[c - c0, k] = np.int8(np.rint(h * f254))
        logodds[r, c0:c1] = 0.0
        vr[c0:c1] = 0.0
        hr[c0:c1, :] = 0.0


@njit(cache=True, nogil=True)
def unpack_submap(value_u8, hit_i8, value, hit_mean):
    """A packed submap as the matcher's kernels read it, in one pass: ``value`` (H, W) float32
    = value_u8 x (1 / 255), ``hit_mean`` (H, W, 3) float32 = (hit_i8 x (1 / 254), 0), the same
    float32 arithmetic as numpy's astype and multiply (ACES: numpy's five passes took 6.7 ms a
    submap, this one 3.1 ms, on a loaded machine)."""
    s255 = np.float32(1.0 / 255.0)
    s254 = np.float32(1.0 / 254.0)
    h, w = value_u8.shape
    for r in range(h):
        for c in range(w):
            value[r, c] = np.float32(value_u8[r, c]) * s255
            hit_mean[r, c, 0] = np.float32(hit_i8[r, c, 0]) * s254
            hit_mean[r, c, 1] = np.float32(hit_i8[r, c, 1]) * s254
            hit_mean[r, c, 2] = 0.0


def angular_step(pts: np.ndarray, resolution: float, quantile: float = 0.9) -> float:
    """Rotation step that moves an endpoint at the ``quantile`` of the ranges by at most one
    cell (Hess et al. eq. 7 take the farthest; the few beyond then move by a little more than
    a cell, which the Gauss-Newton refinement takes up, and the search costs half as much on
    scans with a few long returns)."""
    r = np.hypot(pts[:, 0], pts[:, 1])
    if r.shape[0]:
        # numpy's linear quantile from the two order statistics round it (a partition: a loop
        # search costs np.quantile's sort and its overheads otherwise)
        pos = quantile * (r.shape[0] - 1)
        lo = int(math.floor(pos))
        hi = min(lo + 1, r.shape[0] - 1)
        part = np.partition(r, (lo, hi))
        d = float(part[lo] + (part[hi] - part[lo]) * (pos - lo))
    else:
        d = 1.0
    d = max(d, resolution)
    return math.acos(max(-1.0, 1.0 - resolution * resolution / (2.0 * d * d)))


def voxel_filter(pts: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """(endpoints, weights): the first of ``pts`` (n, 2) in every ``size`` x ``size`` square, in
    their order, and how many endpoints of the square each stands for (int64). Near the laser a
    scan samples a wall many times per cell, and each endpoint costs the branch and bound one
    lookup per node; weighted by its square's count, the thinned scan's mean stays close to the
    whole scan's (unweighted, the near endpoints lose their share and a true loop can fall
    under ``min_score``: ACES decimated to every 3rd scan, 7 -> 5 loops, 0.0566 -> 0.122 m).
    ``size`` <= 0: every endpoint, weight 1."""
    p = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 2)
    if size <= 0.0 or p.shape[0] < 2:
        return p, np.ones(p.shape[0], dtype=np.int64)
    key = np.floor(p * (1.0 / size)).astype(np.int64)
    key -= key.min(axis=0)
    _u, first, count = np.unique(key[:, 0] * (int(key[:, 1].max()) + 1) + key[:, 1], return_index=True, return_counts=True)
    order = np.argsort(first, kind="stable")
    return np.ascontiguousarray(p[first[order]]), count[order].astype(np.int64)


def search(stack: np.ndarray, origin: tuple[float, float], resolution: float, pts: np.ndarray,
           center, lin_window_m: float, ang_window_rad: float, min_score: float, weight: np.ndarray | None = None):
    """(pose, score, nodes scored, endpoints looked up) of ``branch_and_bound`` over a metric
    window (``weight``: per endpoint, default 1); score -1 when no pose reached ``min_score``."""
    p = np.ascontiguousarray(pts, dtype=np.float64)
    w = np.ones(p.shape[0], dtype=np.int64) if weight is None else np.ascontiguousarray(weight, dtype=np.int64)
    step = angular_step(p, resolution)
    n_lin = max(0, int(math.ceil(lin_window_m / resolution)))
    n_ang = max(0, int(math.ceil(ang_window_rad / step)))
    out = np.zeros(6)
    scale = U8_SCALE if stack.dtype == np.uint8 else 1.0  # the kernel scores in the stack's units
    branch_and_bound(stack, float(origin[0]), float(origin[1]), float(resolution), p, w, p.shape[0],
                     np.asarray(center, dtype=np.float64), n_lin, n_ang, step, float(min_score) * scale, out)
    score = float(out[3]) / scale if out[3] >= 0.0 else -1.0
    return (float(out[0]), float(out[1]), float(out[2])), score, int(out[4]), int(out[5])


U8_SCALE = 255.0  # a uint8 grid holds probability x 255 (the packed submaps of loopclosure.py)


def build_stack(value: np.ndarray, depth: int) -> np.ndarray:
    """The max-pooled stack of ``value``: uint8 (probability x ``U8_SCALE``) stays uint8, a
    quarter of float32's memory (ACES: the 15 stacks built in 0.05 s of CPU instead of 0.12 s;
    the search's own time unchanged), else float32."""
    pad = stack_padding(depth)
    dtype = np.uint8 if value.dtype == np.uint8 else np.float32
    v = np.ascontiguousarray(value, dtype=dtype)
    out = np.empty((depth, v.shape[0] + pad, v.shape[1] + pad), dtype=dtype)
    max_pool_stack(v, depth, out)
    return out


def warm_up() -> None:
    for dtype, one in ((np.float32, 1.0), (np.uint8, 255)):
        v = np.zeros((16, 16), dtype=dtype)
        v[4, :] = one
        st = build_stack(v, 3)
        search(st, (0.0, 0.0), 0.1, np.array([[0.5, 0.0], [0.0, 0.5]]), (0.3, 0.3, 0.0), 0.2, 0.05, 0.1)
    g = np.zeros((4, 4), np.float32)
    draw_scan(g, g.copy(), np.zeros((4, 4), np.int32), np.zeros((4, 4, 3), np.float32), 1, 2, 0.0, 0.0, 0.1,
              np.array([0.2, 0.2, 0.0]), 0.0, 0.0, np.array([[0.1, 0.0]]), 1, 1.0, -0.4, 0.8, -5.0, 5.0,
              np.empty((1, 2)), np.array([1 << 30, -1, 1 << 30, -1], dtype=np.int64))
    pack_submap(g, g.copy(), np.zeros((4, 4), np.int32), np.zeros((4, 4, 3), np.float32), 0, 2, 0, 2,
                np.empty((2, 2), np.uint8), np.empty((2, 2, 2), np.int8))
    unpack_submap(np.zeros((2, 2), np.uint8), np.zeros((2, 2, 2), np.int8), np.empty((2, 2), np.float32),
                  np.empty((2, 2, 3), np.float32))


__all__ = ["max_pool_stack", "branch_and_bound", "voxel_filter", "draw_scan", "pack_submap", "unpack_submap", "build_stack", "search", "angular_step", "stack_padding"]
