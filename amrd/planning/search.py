"""Grid search kernels (numba): jump point search, plain A*, the seed's ray neighbours.

All kernels work on a *padded* traversability grid ``free`` (uint8, 1 = traversable) whose
one-cell border is 0, so no neighbour access needs a bounds check; cells are flat indices
``r * W + c`` into that padded grid.

Move model (all kernels): 8-connected, straight steps cost 1, diagonal steps sqrt(2), and no
corner cutting -- a diagonal step needs both orthogonal neighbours free (a disc-shaped robot
cannot squeeze between two diagonally touching obstacles).

* ``jps`` is jump point search (Harabor & Grastien 2011) with the pruning rules for this
  no-corner-cutting move model (Harabor & Grastien 2014). It returns exactly the cost an
  8-connected A* returns; it only skips the symmetric equal-cost alternatives, so it touches far
  fewer cells. Tests compare it against an independent brute-force Dijkstra on random grids.
* ``astar`` is textbook A* (seed Appendix A) over either the 8 neighbours or the seed's "ray
  neighbours" (§2.4): rays cast radially from the current cell, whose end is the farthest
  collision-free lattice point along the ray before an obstacle.

Heuristic: 0 = Euclidean (the seed's eq. 2.12), 1 = octile (exact on an empty 8-connected grid,
still admissible and consistent, so it expands fewer nodes). Both give optimal paths.

Per-query scratch arrays (``stamp``, ``g``, ``parent``) are reused between queries: ``stamp``
holds ``2 * query`` for a seen node and ``2 * query + 1`` for a closed one, so nothing is
cleared between queries (a 2048 x 2048 memset alone would cost milliseconds).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

SQRT2 = math.sqrt(2.0)
H_EUCLIDEAN = 0
H_OCTILE = 1


# --- binary heap over (f, h, node): ties on f broken towards the goal (smaller h) ------------------
@njit(cache=True, nogil=True)
def _less(hf, hh, i, j):  # pragma: no cover - numba
    return hf[i] < hf[j] or (hf[i] == hf[j] and hh[i] < hh[j])


@njit(cache=True, nogil=True, inline="always")
def _heap_swap(hf, hh, hn, i, j):  # pragma: no cover - numba
    hf[i], hf[j] = hf[j], hf[i]
    hh[i], hh[j] = hh[j], hh[i]
    hn[i], hn[j] = hn[j], hn[i]


@njit(cache=True, nogil=True)
def _heap_push(hf, hh, hn, size, f, h, node):  # pragma: no cover - numba
    i = size
    hf[i] = f
    hh[i] = h
    hn[i] = node
    while i > 0:
        p = (i - 1) >> 1
        if _less(hf, hh, i, p):
            _heap_swap(hf, hh, hn, i, p)
            i = p
        else:
            break
    return size + 1


@njit(cache=True, nogil=True)
def _heap_grow(hf, hh, hn, need):  # pragma: no cover - numba
    """The heap's arrays copied into ones of at least ``need`` entries (doubling)."""
    n = hf.shape[0]
    m = 2 * n
    while m < need:
        m *= 2
    hf2 = np.empty(m)
    hh2 = np.empty(m)
    hn2 = np.empty(m, dtype=np.int64)
    hf2[:n] = hf
    hh2[:n] = hh
    hn2[:n] = hn
    return hf2, hh2, hn2


@njit(cache=True, nogil=True)
def _heap_pop(hf, hh, hn, size):  # pragma: no cover - numba
    """Remove the root; returns the new size (the root is read by the caller before)."""
    size -= 1
    hf[0] = hf[size]
    hh[0] = hh[size]
    hn[0] = hn[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        m = left
        right = left + 1
        if right < size and _less(hf, hh, right, left):
            m = right
        if _less(hf, hh, m, i):
            _heap_swap(hf, hh, hn, i, m)
            i = m
        else:
            break
    return size


@njit(cache=True, nogil=True)
def _heuristic(r, c, gr, gc, kind):  # pragma: no cover - numba
    dr = abs(r - gr)
    dc = abs(c - gc)
    if kind == 1:
        if dr < dc:
            return SQRT2 * dr + (dc - dr)
        return SQRT2 * dc + (dr - dc)
    return math.sqrt(dr * dr + dc * dc)


@njit(cache=True, nogil=True)
def _octile(dr, dc):  # pragma: no cover - numba
    dr = abs(dr)
    dc = abs(dc)
    if dr < dc:
        return SQRT2 * dr + (dc - dr)
    return SQRT2 * dc + (dr - dc)


# --- jump point search ------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _jump(free, w, r, c, dr, dc, goal, explored, record, jt):  # pragma: no cover - numba
    """Walk from (r, c) in direction (dr, dc); returns the first jump point's flat index or -1."""
    if dr != 0 and dc != 0:
        while True:
            # a diagonal step needs both orthogonal neighbours free (no corner cutting)
            if free[(r + dr) * w + c] == 0 or free[r * w + c + dc] == 0:
                return -1
            r += dr
            c += dc
            idx = r * w + c
            if free[idx] == 0:
                return -1
            if record:
                explored[idx] = 1
            if idx == goal:
                return idx
            # the diagonal cell is a jump point when a straight jump from it finds one
            if _jump_straight(free, w, r, c, dr, 0, goal, explored, record, jt) >= 0:
                return idx
            if _jump_straight(free, w, r, c, 0, dc, goal, explored, record, jt) >= 0:
                return idx
    return _jump_straight(free, w, r, c, dr, dc, goal, explored, record, jt)


@njit(cache=True, nogil=True)
def _jump_straight(free, w, r, c, dr, dc, goal, explored, record, jt):  # pragma: no cover - numba
    """Straight jump in O(1) from the precomputed table ``jt`` (see ``jump_tables``)."""
    idx = r * w + c
    if dr == 0:
        v = jt[0, idx] if dc > 0 else jt[1, idx]
        step = dc
    else:
        v = jt[2, idx] if dr > 0 else jt[3, idx]
        step = dr * w
    reach = v if v > 0 else -v
    if record:
        for k in range(1, reach + 1):
            explored[idx + k * step] = 1
    gr = goal // w
    gc = goal % w
    if dr == 0:
        if gr == r and 0 < (gc - c) * dc <= reach:
            return goal
    else:
        if gc == c and 0 < (gr - r) * dr <= reach:
            return goal
    if v > 0:
        return idx + v * step
    return -1


@njit(cache=True, nogil=True, inline="always")
def _jump_entry(flat, jt, d, idx, step, side):  # pragma: no cover - numba
    """``jt[d, idx]`` for the straight move ``step`` (flat index offset) from the entry of the
    next cell along it (filled before): 0 when that cell is blocked, 1 when it has a forced
    neighbour (a free cell ``side`` across whose counterpart beside ``idx`` is blocked), else one
    step more of the next cell's distance or free run."""
    n = idx + step
    if flat[n] == 0:
        jt[d, idx] = 0
    elif (flat[n + side] != 0 and flat[n + side - step] == 0) or (flat[n - side] != 0 and flat[n - side - step] == 0):
        jt[d, idx] = 1
    else:
        e = jt[d, n]
        jt[d, idx] = e + 1 if e > 0 else e - 1


@njit(cache=True, nogil=True)
def jump_tables(free):  # pragma: no cover - numba
    """Per cell and straight direction (0: +col, 1: -col, 2: +row, 3: -row) the distance to the
    next jump point (> 0), or minus the free run before a wall (<= 0). A jump point of a straight
    move is a cell with a forced neighbour: a free cell beside it whose counterpart beside the
    previous cell is blocked, so it cannot be reached diagonally around it. This is the
    goal-independent part of JPS (the straight half of JPS+), computed once per map; the goal test
    stays in the query (``_jump_straight``)."""
    h, w = free.shape
    flat = free.ravel()
    jt = np.zeros((4, h * w), dtype=np.int16)
    for r in range(1, h - 1):
        for c in range(w - 2, 0, -1):  # +col: filled from the right to the left
            _jump_entry(flat, jt, 0, r * w + c, 1, w)
        for c in range(1, w - 1):
            _jump_entry(flat, jt, 1, r * w + c, -1, w)
    for c in range(1, w - 1):
        for r in range(h - 2, 0, -1):
            _jump_entry(flat, jt, 2, r * w + c, w, 1)
        for r in range(1, h - 1):
            _jump_entry(flat, jt, 3, r * w + c, -w, 1)
    return jt


@njit(cache=True, nogil=True)
def _sign(x):  # pragma: no cover - numba
    return (x > 0) - (x < 0)


@njit(cache=True, nogil=True, inline="always")
def _add_dir(dirs, nd, dr, dc):  # pragma: no cover - numba
    """Row ``nd`` of ``dirs`` := the direction (dr, dc); returns the new count."""
    dirs[nd, 0] = dr
    dirs[nd, 1] = dc
    return nd + 1


@njit(cache=True, nogil=True)
def _successor_dirs(flat, w, r, c, p, dirs):  # pragma: no cover - numba
    """JPS pruning for the no-corner-cutting move model: the natural and forced successor
    directions of (r, c) reached from parent ``p`` (all 8 for the start, p < 0); returns how many
    were written to ``dirs``."""
    nd = 0
    if p < 0:
        for ddr in range(-1, 2):
            for ddc in range(-1, 2):
                if ddr != 0 or ddc != 0:
                    nd = _add_dir(dirs, nd, ddr, ddc)
    else:
        dr = _sign(r - p // w)
        dc = _sign(c - p % w)
        if dr != 0 and dc != 0:
            walk_r = flat[(r + dr) * w + c] != 0
            walk_c = flat[r * w + c + dc] != 0
            if walk_r:
                nd = _add_dir(dirs, nd, dr, 0)
            if walk_c:
                nd = _add_dir(dirs, nd, 0, dc)
            if walk_r and walk_c:
                nd = _add_dir(dirs, nd, dr, dc)
        elif dr == 0:
            nxt = flat[r * w + c + dc] != 0
            up = flat[(r + 1) * w + c] != 0
            down = flat[(r - 1) * w + c] != 0
            if nxt:
                nd = _add_dir(dirs, nd, 0, dc)
                if up:
                    nd = _add_dir(dirs, nd, 1, dc)
                if down:
                    nd = _add_dir(dirs, nd, -1, dc)
            if up:
                nd = _add_dir(dirs, nd, 1, 0)
            if down:
                nd = _add_dir(dirs, nd, -1, 0)
        else:
            nxt = flat[(r + dr) * w + c] != 0
            right = flat[r * w + c + 1] != 0
            left = flat[r * w + c - 1] != 0
            if nxt:
                nd = _add_dir(dirs, nd, dr, 0)
                if right:
                    nd = _add_dir(dirs, nd, dr, 1)
                if left:
                    nd = _add_dir(dirs, nd, dr, -1)
            if right:
                nd = _add_dir(dirs, nd, 0, 1)
            if left:
                nd = _add_dir(dirs, nd, 0, -1)
    return nd


# --- the best-first core both searches share ---------------------------------------------------------
# The per-node helpers are inlined at numba IR level (inline="always"): as ordinary njit calls the
# plain A*, which runs them millions of times per query, measured 10 % slower.
@njit(cache=True, nogil=True)
def _open_start(start, goal, w, heuristic, stamp, g, parent, query, capacity):  # pragma: no cover - numba
    """A fresh open list (``capacity`` entries, grown by ``_heap_grow``) holding only ``start``,
    which is marked seen with cost 0 and no parent. Returns (hf, hh, hn, size)."""
    hf = np.empty(capacity)
    hh = np.empty(capacity)
    hn = np.empty(capacity, dtype=np.int64)
    stamp[start] = 2 * query
    g[start] = 0.0
    parent[start] = -1
    f0 = _heuristic(start // w, start % w, goal // w, goal % w, heuristic)
    return hf, hh, hn, _heap_push(hf, hh, hn, 0, f0, 0.0, start)


@njit(cache=True, nogil=True, inline="always")
def _pop_open(hf, hh, hn, size, stamp, closed):  # pragma: no cover - numba
    """Pop the best open node that is not closed yet (skipping stale duplicates) and close it.
    Returns (node or -1 when the open list ran empty, new size)."""
    while size > 0:
        node = hn[0]
        size = _heap_pop(hf, hh, hn, size)
        if stamp[node] != closed:
            stamp[node] = closed
            return node, size
    return -1, size


@njit(cache=True, nogil=True, inline="always")
def _improves(stamp, g, parent, seen, node, n, ng):  # pragma: no cover - numba
    """Reach the not closed node ``n`` from ``node`` with cost ``ng``: when ``n`` is new or this is
    cheaper, record it (seen, cost, parent) and return True -- the caller then pushes it with
    ``_push_open``."""
    if stamp[n] != seen or ng < g[n]:
        stamp[n] = seen
        g[n] = ng
        parent[n] = node
        return True
    return False


@njit(cache=True, nogil=True)
def _push_open(hf, hh, hn, size, n, ng, nr, nc, gr, gc, heuristic):  # pragma: no cover - numba
    """Push node ``n`` = (``nr``, ``nc``), reached with cost ``ng``, with its heuristic towards
    (``gr``, ``gc``); returns the new size. The caller has made room (it grows the heap before its
    successor loop) and pushes only what ``_improves`` accepted. An ordinary call, as
    ``_heap_push`` was: inlined, or inlined together with ``_improves``, it passes the heap's
    three arrays through an inlined call per successor, and the plain A* measured 22 % slower
    (``bench_planner_history`` and a same-run A/B of the variants)."""
    hv = _heuristic(nr, nc, gr, gc, heuristic)
    return _heap_push(hf, hh, hn, size, ng + hv, hv, n)


@njit(cache=True, nogil=True)
def jps(free, jt, start, goal, heuristic, stamp, g, parent, query, explored, record):  # pragma: no cover - numba
    """Jump point search from flat ``start`` to flat ``goal`` on the padded grid ``free``, with
    ``jt = jump_tables(free)``.

    Returns (cost in cells or -1.0 when unreachable, jump points popped). ``parent`` then links
    each jump point back to the previous one (``reconstruct`` expands it to cells).
    """
    w = free.shape[1]
    flat = free.ravel()
    gr, gc = goal // w, goal % w
    seen, closed = 2 * query, 2 * query + 1
    hf, hh, hn, size = _open_start(start, goal, w, heuristic, stamp, g, parent, query, 1024)
    popped = 0
    dirs = np.empty((8, 2), dtype=np.int64)
    while True:
        node, size = _pop_open(hf, hh, hn, size, stamp, closed)
        if node < 0:
            break
        popped += 1
        if node == goal:
            return g[node], popped
        r, c = node // w, node % w
        # pruned successor directions, then one jump per direction
        nd = _successor_dirs(flat, w, r, c, parent[node], dirs)
        if size + nd > hf.shape[0]:  # room for every successor's push
            hf, hh, hn = _heap_grow(hf, hh, hn, size + nd)
        for k in range(nd):
            j = _jump(flat, w, r, c, dirs[k, 0], dirs[k, 1], goal, explored, record, jt)
            if j < 0 or stamp[j] == closed:
                continue
            jr, jc = j // w, j % w
            ng = g[node] + _octile(jr - r, jc - c)
            if _improves(stamp, g, parent, seen, node, j, ng):
                size = _push_open(hf, hh, hn, size, j, ng, jr, jc, gr, gc, heuristic)
    return -1.0, popped


# --- plain A*: 8 neighbours or the seed's ray neighbours -------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _neighbours8(flat, w, r, c, cand, nc):  # pragma: no cover - numba
    """Append the free 8-neighbours of (r, c) a step may reach (no corner cutting) to cand[nc:];
    returns the new count."""
    for ddr in range(-1, 2):
        for ddc in range(-1, 2):
            if ddr == 0 and ddc == 0:
                continue
            n = (r + ddr) * w + c + ddc
            if flat[n] == 0:
                continue
            if ddr != 0 and ddc != 0 and (flat[(r + ddr) * w + c] == 0 or flat[r * w + c + ddc] == 0):
                continue
            cand[nc] = n
            nc += 1
    return nc


@njit(cache=True, nogil=True)
def astar(free, start, goal, heuristic, stamp, g, parent, query, explored, record,
          ray_dirs, ray_cells, ray_len, ray_mark):  # pragma: no cover - numba
    """A* (seed Appendix A). ``ray_dirs`` empty: the 8 neighbours; otherwise ray neighbours.

    Rays: for ray k, ``ray_cells[k, :ray_len[k]]`` are the (dr, dc) offsets of every cell the ray's
    centre line crosses, in order; ``ray_mark[k, i]`` is the lattice multiple ending at cell i (0 if
    the cell is not a lattice point of the ray). The neighbour is the farthest lattice point before
    the first blocked cell. The goal ends a ray when it is one of the ray's lattice points; the 8
    adjacent cells are neighbours too, so narrow passages and the goal stay reachable.
    """
    h, w = free.shape
    flat = free.ravel()
    gr, gc = goal // w, goal % w
    seen, closed = 2 * query, 2 * query + 1
    hf, hh, hn, size = _open_start(start, goal, w, heuristic, stamp, g, parent, query, 4096)
    popped = 0
    nrays = ray_dirs.shape[0]
    cand = np.empty(max(8, nrays * 2 + 8), dtype=np.int64)
    while True:
        node, size = _pop_open(hf, hh, hn, size, stamp, closed)
        if node < 0:
            break
        popped += 1
        if record:
            explored[node] = 1
        if node == goal:
            return g[node], popped
        r, c = node // w, node % w
        nc = 0
        for k in range(nrays):
            best = -1
            for i in range(ray_len[k]):
                rr = r + ray_cells[k, i, 0]
                cc = c + ray_cells[k, i, 1]
                if rr < 0 or rr >= h or cc < 0 or cc >= w:
                    break
                idx = rr * w + cc
                if flat[idx] == 0:
                    break
                if record:
                    explored[idx] = 1
                if ray_mark[k, i] > 0:
                    best = idx
                    if idx == goal:
                        break  # the goal is a ray end: stop the ray there
            if best >= 0:
                cand[nc] = best
                nc += 1
        # with rays, the 8 adjacent cells keep narrow passages and the goal's neighbourhood reachable
        nc = _neighbours8(flat, w, r, c, cand, nc)
        if size + nc > hf.shape[0]:  # room for every candidate's push
            hf, hh, hn = _heap_grow(hf, hh, hn, size + nc)
        for k in range(nc):
            n = cand[k]
            if stamp[n] == closed:
                continue
            nr, ncol = n // w, n % w
            dr = nr - r
            dc = ncol - c
            ng = g[node] + math.sqrt(dr * dr + dc * dc)
            if _improves(stamp, g, parent, seen, node, n, ng):
                size = _push_open(hf, hh, hn, size, n, ng, nr, ncol, gr, gc, heuristic)
    return -1.0, popped


# --- path reconstruction and line of sight ---------------------------------------------------------
@njit(cache=True, nogil=True)
def reconstruct(parent, goal, w):  # pragma: no cover - numba
    """Cells (row, col) in the padded grid from the start to ``goal``. Straight or diagonal runs
    between consecutive parents (jump points) are expanded cell by cell; a ray in another
    lattice direction stays one segment (its end points are listed, the segment is free)."""
    node = goal
    total = 1
    while parent[node] >= 0:
        p = parent[node]
        adr = abs(node // w - p // w)
        adc = abs(node % w - p % w)
        total += max(adr, adc) if (adr == 0 or adc == 0 or adr == adc) else 1
        node = p
    out = np.empty((total, 2), dtype=np.int64)
    k = total - 1
    node = goal
    out[k, 0] = node // w
    out[k, 1] = node % w
    while parent[node] >= 0:
        p = parent[node]
        r, c = node // w, node % w
        pr, pc = p // w, p % w
        adr = abs(r - pr)
        adc = abs(c - pc)
        if adr == 0 or adc == 0 or adr == adc:
            # a straight or diagonal run (JPS): every intermediate cell is on the path
            sr = _sign(r - pr)
            sc = _sign(c - pc)
            for s in range(1, max(adr, adc)):
                k -= 1
                out[k, 0] = r - sr * s
                out[k, 1] = c - sc * s
        # a ray in a general lattice direction is one straight segment: only its end is listed
        k -= 1
        out[k, 0] = pr
        out[k, 1] = pc
        node = p
    return out


@njit(cache=True, nogil=True, inline="always")
def _line_step(r, c, ix, iy, nx, ny, sx, sy):  # pragma: no cover - numba
    """One step of the centre line from a cell centre to another ``nx`` columns and ``ny`` rows
    away (directions ``sx``, ``sy``; ``ix``, ``iy`` steps taken): the next cell, the new step
    counts, and whether the line passes exactly through a corner (a diagonal step)."""
    d = (1 + 2 * ix) * ny - (1 + 2 * iy) * nx
    if d == 0:
        return r + sy, c + sx, ix + 1, iy + 1, True
    if d < 0:
        return r, c + sx, ix + 1, iy, False
    return r + sy, c, ix, iy + 1, False


@njit(cache=True, nogil=True)
def segment_free(free, r0, c0, r1, c1):  # pragma: no cover - numba
    """True when every cell the segment between the centres of (r0, c0) and (r1, c1) touches is
    free; through an exact corner both side cells must be free (no corner cutting)."""
    h, w = free.shape
    nx = abs(c1 - c0)
    ny = abs(r1 - r0)
    sx = 1 if c1 > c0 else -1
    sy = 1 if r1 > r0 else -1
    r, c = r0, c0
    if r < 0 or r >= h or c < 0 or c >= w or free[r, c] == 0:
        return False
    ix = 0
    iy = 0
    while ix < nx or iy < ny:
        r_next, c_next, ix, iy, corner = _line_step(r, c, ix, iy, nx, ny, sx, sy)
        if corner and (free[r, c + sx] == 0 or free[r + sy, c] == 0):
            return False
        r, c = r_next, c_next
        if r < 0 or r >= h or c < 0 or c >= w or free[r, c] == 0:
            return False
    return True


@njit(cache=True, nogil=True)
def shortcut(free, cells):  # pragma: no cover - numba
    """Line-of-sight smoothing: from each kept vertex jump to a far following cell still in sight
    (``segment_free``). The far cell is found by galloping (i+1, i+2, i+4, ...) and then bisecting
    between the last visible and the first hidden one, so a path of n cells costs O(n log n)
    segment checks instead of the O(n^2) of a cell-by-cell scan. Visibility along a path is not
    monotone, so this may keep a vertex a full scan would drop; it never keeps a hidden segment.
    Never longer than the input, never leaves free cells."""
    n = cells.shape[0]
    keep = np.empty(n, dtype=np.int64)
    m = 0
    keep[m] = 0
    m += 1
    i = 0
    while i < n - 1:
        good = i + 1  # the next cell is always in sight (a grid move)
        step = 1
        bad = -1
        while True:
            j = i + 2 * step
            if j >= n:
                j = n - 1
            if j <= good:
                break
            if segment_free(free, cells[i, 0], cells[i, 1], cells[j, 0], cells[j, 1]):
                good = j
                if j == n - 1:
                    break
                step *= 2
            else:
                bad = j
                break
        if bad > 0:
            while bad - good > 1:
                mid = (good + bad) // 2
                if segment_free(free, cells[i, 0], cells[i, 1], cells[mid, 0], cells[mid, 1]):
                    good = mid
                else:
                    bad = mid
        keep[m] = good
        m += 1
        i = good
    out = np.empty((m, 2), dtype=np.int64)
    for k in range(m):
        out[k, 0] = cells[keep[k], 0]
        out[k, 1] = cells[keep[k], 1]
    return out


def ray_tables(ray_count: int, ray_length_cells: int):
    """The seed's radial rays as lattice directions: for each of ``ray_count`` angles the smallest
    primitive integer step (|dr|, |dc| <= 6) within a few degrees, its centre-line cells up to
    ``ray_length_cells`` and which of them are lattice points (possible ray ends)."""
    if ray_count < 4:
        raise ValueError(f"ray_count must be >= 4, got {ray_count}")
    if ray_length_cells < 1:
        raise ValueError(f"ray_length_cells must be >= 1, got {ray_length_cells}")
    cands = [(a, b) for a in range(-6, 7) for b in range(-6, 7) if (a, b) != (0, 0) and math.gcd(abs(a), abs(b)) == 1]
    dirs: list[tuple[int, int]] = []
    for k in range(ray_count):
        ang = 2.0 * math.pi * k / ray_count
        best = min(cands, key=lambda d: (round(abs(math.remainder(math.atan2(d[0], d[1]) - ang, 2 * math.pi)), 2), d[0] * d[0] + d[1] * d[1]))
        if best not in dirs:
            dirs.append(best)
    lists = []
    marks = []
    for dr, dc in dirs:
        step = math.hypot(dr, dc)
        mult = max(1, int(ray_length_cells / step))
        r1, c1 = dr * mult, dc * mult
        cells, mk = _centre_line_cells(r1, c1, dr, dc)
        lists.append(cells)
        marks.append(mk)
    lmax = max(len(x) for x in lists)
    rc = np.zeros((len(dirs), lmax, 2), dtype=np.int64)
    rm = np.zeros((len(dirs), lmax), dtype=np.int64)
    rl = np.zeros(len(dirs), dtype=np.int64)
    for k, (cells, mk) in enumerate(zip(lists, marks)):
        rl[k] = len(cells)
        rc[k, : len(cells)] = cells
        rm[k, : len(cells)] = mk
    return np.array(dirs, dtype=np.int64), rc, rl, rm


def _centre_line_cells(r1: int, c1: int, dr: int, dc: int):
    """Same walk as ``segment_free`` from (0, 0) to (r1, c1); corner passes add both side cells
    first (so a blocked side cell stops the ray) and then the diagonal cell."""
    nx, ny = abs(c1), abs(r1)
    sx = 1 if c1 > 0 else -1
    sy = 1 if r1 > 0 else -1
    r = c = ix = iy = 0
    cells: list[tuple[int, int]] = []
    marks: list[int] = []
    step = _line_step.py_func  # a table built once: plain Python, no dispatch per cell
    while ix < nx or iy < ny:
        r_next, c_next, ix, iy, corner = step(r, c, ix, iy, nx, ny, sx, sy)
        if corner:
            cells += [(r, c + sx), (r + sy, c)]
            marks += [0, 0]
        r, c = r_next, c_next
        cells.append((r, c))
        marks.append(1 if _is_lattice_point(r, c, dr, dc) else 0)
    return cells, marks


def _is_lattice_point(r: int, c: int, dr: int, dc: int) -> bool:
    """(r, c) == m * (dr, dc) for an integer m > 0 ((dr, dc) is primitive)."""
    if dr != 0:
        if r % dr != 0:
            return False
        m = r // dr
    else:
        if r != 0 or c % dc != 0:
            return False
        m = c // dc
    return m > 0 and r == m * dr and c == m * dc
