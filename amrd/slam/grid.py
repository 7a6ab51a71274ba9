"""Log-odds occupancy grids for scan matching, and hector's multi-resolution stack.

``LogOddsGrid`` is one level: float32 log-odds, the float32 ``value`` the matcher interpolates
(probability, 0 where the cell is believed free, as hector does), and int32 update marks that let
each scan update a cell at most once. ``MultiResolutionMap`` holds ``levels`` grids with cell
sizes 1x, 2x, 4x, ... of the finest one, all sharing one world origin and updated together with
the same scan, so a coarse level is a real map of its own (not a down-sampled image) and keeps
the wide basin of convergence hector relies on. Pure numpy/numba, no I/O.
"""

from __future__ import annotations

import math

import numpy as np

from ..maps.grid import OccupancyGrid
from . import kernels

# Levels (finest first) whose cells track their mean hit position for the matcher's sub-cell
# surface; coarser levels keep plain cell-centre interpolation (their wide basin of convergence).
SURFACE_LEVELS = 1


def logodds(p: float) -> float:
    """log(p / (1 - p)) for an update probability in (0, 1)."""
    if not (0.0 < p < 1.0):
        raise ValueError(f"an update probability must be in (0, 1), got {p!r}")
    return math.log(p / (1.0 - p))


class LogOddsGrid:
    """One square level: ``size`` x ``size`` cells of ``resolution`` m, lower-left corner at
    ``origin`` (x, y) in the map frame."""

    def __init__(self, size: int, resolution: float, origin: tuple[float, float], *, resident: bool = False,
                 track_hits: bool = True) -> None:
        """``resident``: every page of the arrays is written now (``prefault``) instead of on the
        first scan that reaches it; ``track_hits``: the level keeps mean hit positions (only
        those pages of ``hit_mean`` are made resident)."""
        if size < 2:
            raise ValueError(f"grid size must be >= 2 cells, got {size}")
        if not (resolution > 0 and math.isfinite(resolution)):
            raise ValueError(f"resolution must be a finite number > 0, got {resolution!r}")
        self.size = int(size)
        self.resolution = float(resolution)
        self.origin = (float(origin[0]), float(origin[1]))
        self.logodds = np.zeros((size, size), dtype=np.float32)
        # zeros, not full(0.0): pages of a large window stay unmapped until a scan touches them,
        # so a window's memory is the area seen (unless ``resident``)
        self.value = np.zeros((size, size), dtype=np.float32)  # unknown
        self.marks = np.zeros((size, size), dtype=np.int32)  # 0: never updated
        # per cell: mean hit position relative to the centre (cell units) and hit count, so the
        # matcher's optimum lies on the surface the hits came from, not on cell centres
        self.hit_mean = np.zeros((size, size, 3), dtype=np.float32)
        if resident:
            self.prefault(track_hits)

    def prefault(self, track_hits: bool = True) -> None:
        """Write every page of the arrays (zeros: nothing changes), so no scan pays for mapping
        them. The first write to a page of a fresh allocation is a page fault, and a local map's
        window is reached a little further with every local map: on ACES (8 m local maps, 2048^2
        windows, mapped on first touch) the insertions took about 4700 page faults spread over the
        whole log, and the scans with many of them made the front end's p99 (tens of ms each)."""
        for arr in (self.logodds, self.value, self.marks) + ((self.hit_mean,) if track_hits else ()):
            arr.fill(0)

    def reset(self) -> None:
        self.logodds[:] = 0.0
        self.value[:] = 0.0
        self.marks[:] = 0
        self.hit_mean[:] = 0.0

    def world_to_cell_f(self, x, y):
        """Fractional (gx, gy) = (column, row) cell coordinates of world points."""
        return ((np.asarray(x, dtype=np.float64) - self.origin[0]) / self.resolution,
                (np.asarray(y, dtype=np.float64) - self.origin[1]) / self.resolution)

    def interpolate(self, x, y) -> np.ndarray:
        """(M, dM/dx, dM/dy) per world point (gradient per metre); NaN rows outside the map."""
        return self._interpolate(x, y, False)

    def interpolate_at_surface(self, x, y) -> np.ndarray:
        """What the matcher matches against: ``interpolate`` read where the hits fell (each
        cell's mean hit position, see ``kernels._bilinear_at_surface``)."""
        return self._interpolate(x, y, True)

    def _interpolate(self, x, y, surface: bool) -> np.ndarray:
        gx, gy = self.world_to_cell_f(np.atleast_1d(x), np.atleast_1d(y))
        out = np.empty((gx.shape[0], 3))
        kernels.interpolate(self.value, self.hit_mean, surface, np.ascontiguousarray(gx),
                            np.ascontiguousarray(gy), out)
        out[:, 1:] /= self.resolution
        return out

    def probability(self) -> np.ndarray:
        """Occupancy probability of every cell (0.5 where unknown)."""
        return (1.0 - 1.0 / (1.0 + np.exp(self.logodds.astype(np.float64)))).astype(np.float32)

    def known_mask(self) -> np.ndarray:
        return self.marks > 0

    def to_occupancy_grid(self, crop: bool = True, margin_cells: int = 5) -> OccupancyGrid:
        """ROS-style grid as hector_mapping publishes it: 100 where the log-odds say occupied
        (> 0), 0 where they say free (< 0), -1 unknown; ``crop`` keeps the known bounding box.
        (Probabilities would leave a cell crossed by one ray at 40 %, which map_server's default
        thresholds read as unknown.)"""
        l = self.logodds
        data = np.full(l.shape, -1, dtype=np.int8)
        known = self.known_mask()
        data[known & (l > 0.0)] = 100
        data[known & (l < 0.0)] = 0
        r0, c0 = 0, 0
        if crop and known.any():
            rows = np.flatnonzero(known.any(axis=1))
            cols = np.flatnonzero(known.any(axis=0))
            r0 = max(int(rows[0]) - margin_cells, 0)
            r1 = min(int(rows[-1]) + margin_cells + 1, self.size)
            c0 = max(int(cols[0]) - margin_cells, 0)
            c1 = min(int(cols[-1]) + margin_cells + 1, self.size)
            data = data[r0:r1, c0:c1]
        origin = (self.origin[0] + c0 * self.resolution, self.origin[1] + r0 * self.resolution, 0.0)
        return OccupancyGrid(np.ascontiguousarray(data), self.resolution, origin)


class MultiResolutionMap:
    """``levels`` grids, index 0 the finest. The finest level has ``size`` cells of
    ``resolution``; level k has ``size / 2**k`` cells of ``resolution * 2**k``. The map is
    centred on ``center`` (the start pose, usually)."""

    def __init__(self, size: int, resolution: float, levels: int, *, p_free: float, p_occupied: float,
                 logodds_limit: float, center: tuple[float, float] = (0.0, 0.0), keep_left: bool = True,
                 resident: bool = False) -> None:
        """``resident``: every level's pages are written now (``LogOddsGrid.prefault``), not on
        the first scan that reaches them."""
        if levels < 1:
            raise ValueError(f"levels must be >= 1, got {levels}")
        if size % (1 << (levels - 1)):
            raise ValueError(f"size {size} must be divisible by 2**(levels-1) = {1 << (levels - 1)}")
        if not (p_free < 0.5 < p_occupied):
            raise ValueError(f"need p_free < 0.5 < p_occupied, got {p_free}, {p_occupied}")
        half = 0.5 * size * resolution
        self.origin = (float(center[0]) - half, float(center[1]) - half)
        self.levels = [LogOddsGrid(size >> k, resolution * (1 << k), self.origin, resident=resident,
                                   track_hits=k < SURFACE_LEVELS) for k in range(levels)]
        self.l_free = logodds(p_free)
        self.l_occ = logodds(p_occupied)
        self.l_min = -float(logodds_limit)
        self.l_max = float(logodds_limit)
        self._scan_mark = 0
        self.updates = 0
        # the per-level arrays as tuples, for the kernels that run on every level in one call
        self.values = tuple(g.value for g in self.levels)
        self._logodds = tuple(g.logodds for g in self.levels)
        self._marks = tuple(g.marks for g in self.levels)
        self.hit_means = tuple(g.hit_mean for g in self.levels)
        self.surface_levels = SURFACE_LEVELS
        self.pieces: list[MapPiece] = []  # what the window left behind (``recentre``)
        self.keep_left = keep_left  # False: what the window leaves is forgotten (a local map)
        self._to_clear: list[list[int]] | None = None  # being emptied (begin_clear): [level, next row, end row, c0, c1]

    @property
    def finest(self) -> LogOddsGrid:
        return self.levels[0]

    def update(self, pose: np.ndarray, laser_origin: tuple[float, float], pts: np.ndarray, n: int) -> int:
        """Insert one scan (endpoints ``pts[:n]`` in base_link, robot at ``pose``) into every level."""
        self._scan_mark += 2
        mark_free = self._scan_mark - 1
        mark_occ = self._scan_mark
        p = np.ascontiguousarray(pose, dtype=np.float64)
        touched = kernels.update_levels(self._logodds, self.values, self._marks, self.hit_means, self.surface_levels, mark_free, mark_occ,
                                        self.origin[0], self.origin[1], self.finest.resolution, p,
                                        float(laser_origin[0]), float(laser_origin[1]), pts, int(n),
                                        self.l_free, self.l_occ, self.l_min, self.l_max)
        self.updates += 1
        return touched

    def reset(self) -> None:
        for g in self.levels:
            g.reset()
        self._scan_mark = 0
        self.updates = 0
        self.pieces = []

    def begin_clear(self) -> None:
        """Start emptying the map (``clear_step``): the rows and columns any scan reached, from
        the coarsest level's marks (small), widened by one of its cells; every level's rays run
        between the same laser origin and endpoint as the coarsest level's, so what they marked
        lies inside that box."""
        top = self.levels[-1]
        touched = top.marks != 0
        rows = np.flatnonzero(touched.any(axis=1))
        self._to_clear = []
        if rows.size == 0:
            return
        cols = np.flatnonzero(touched.any(axis=0))
        n = len(self.levels)
        for k, g in enumerate(self.levels):
            f = 1 << (n - 1 - k)  # coarsest cells -> this level's
            r0, r1 = max((int(rows[0]) - 1) * f, 0), min((int(rows[-1]) + 2) * f, g.size)
            c0, c1 = max((int(cols[0]) - 1) * f, 0), min((int(cols[-1]) + 2) * f, g.size)
            self._to_clear.append([k, r0, r1, c0, c1])

    def clear_step(self, max_cells: int) -> bool:
        """Clear about ``max_cells`` more cells of what ``begin_clear`` found; True once empty."""
        if self._to_clear is None:
            self.begin_clear()
        todo = self._to_clear
        assert todo is not None
        while todo and max_cells > 0:
            k, r, r1, c0, c1 = todo[0]
            g = self.levels[k]
            n = max(1, min(r1 - r, max_cells // max(c1 - c0, 1)))
            sl = (slice(r, r + n), slice(c0, c1))
            g.logodds[sl] = 0.0
            g.value[sl] = 0.0
            g.marks[sl] = 0
            if k < self.surface_levels:  # (coarser levels keep no hit means)
                g.hit_mean[sl] = 0.0
            max_cells -= n * (c1 - c0)
            todo[0][1] = r + n
            if r + n >= r1:
                todo.pop(0)
        return not todo

    def restart(self, center: tuple[float, float]) -> None:
        """Empty again (the rest of ``clear_step``), centred on ``center``, on the same arrays: a
        new local map costs no allocation (freeing and allocating windows of 16-48 MB every few
        metres fragments the heap), and a window's memory stays the area it saw."""
        while not self.clear_step(1 << 30):
            pass
        self._to_clear = None
        half = 0.5 * self.finest.size * self.finest.resolution
        self.origin = (float(center[0]) - half, float(center[1]) - half)
        for g in self.levels:
            g.origin = self.origin
        self._scan_mark = 0
        self.updates = 0
        self.pieces = []

    @property
    def center(self) -> tuple[float, float]:
        half = 0.5 * self.finest.size * self.finest.resolution
        return (self.origin[0] + half, self.origin[1] + half)

    def recentre(self, center: tuple[float, float]) -> None:
        """Move the window of the grids so it is centred near ``center``: what lies in both the
        old and the new window is kept in place (every level, every array, the same objects),
        the rest of the finest level's log-odds is kept as a ``MapPiece`` in ``pieces`` (for the
        whole map, ``to_occupancy_grid``) and the window's new part starts unknown. The shift is
        a whole number of the coarsest level's cells, so no level is resampled: the matcher
        sees the same local map. Memory: the window plus the pieces, each cropped to the cells
        it knows (proportional to the area seen)."""
        top = self.levels[-1].resolution
        sx = int(round((center[0] - self.center[0]) / top))
        sy = int(round((center[1] - self.center[1]) / top))
        if sx == 0 and sy == 0:
            return
        f = self.finest
        k = 1 << (len(self.levels) - 1)
        piece = MapPiece.outside(f, sx * k, sy * k) if self.keep_left else None
        if piece is not None:
            self.pieces.append(piece)
        for i, g in enumerate(self.levels):
            c = (sx * k) >> i  # the shift in this level's cells
            r = (sy * k) >> i
            for arr in (g.logodds, g.value, g.marks, g.hit_mean):
                _shift(arr, r, c)
        self.origin = (self.origin[0] + sx * top, self.origin[1] + sy * top)
        for g in self.levels:
            g.origin = self.origin

    def to_occupancy_grid(self, crop: bool = True) -> OccupancyGrid:
        """The whole map: the window and every piece it left behind, one grid (log-odds summed
        where they overlap, then as ``LogOddsGrid.to_occupancy_grid``)."""
        if not self.pieces:
            return self.finest.to_occupancy_grid(crop=crop)
        f = self.finest
        here = MapPiece.outside(f, f.size, f.size)  # the whole window, cropped
        pieces = self.pieces + ([here] if here is not None else [])
        res = f.resolution
        x0 = min(pc.origin[0] for pc in pieces)
        y0 = min(pc.origin[1] for pc in pieces)
        cols = max(int(round((pc.origin[0] - x0) / res)) + pc.logodds.shape[1] for pc in pieces)
        rows = max(int(round((pc.origin[1] - y0) / res)) + pc.logodds.shape[0] for pc in pieces)
        data = np.full((rows, cols), -1, dtype=np.int8)
        band = 1024  # rows summed at a time: memory for the sum stays one band, not the building
        for r0 in range(0, rows, band):
            r1 = min(r0 + band, rows)
            acc = np.zeros((r1 - r0, cols), dtype=np.float32)
            known = np.zeros((r1 - r0, cols), dtype=bool)
            for pc in pieces:
                pr = int(round((pc.origin[1] - y0) / res))
                pcol = int(round((pc.origin[0] - x0) / res))
                a, b = max(r0, pr), min(r1, pr + pc.logodds.shape[0])
                if a >= b:
                    continue
                sl = (slice(a - r0, b - r0), slice(pcol, pcol + pc.logodds.shape[1]))
                acc[sl] += pc.logodds[a - pr:b - pr]
                known[sl] |= pc.known[a - pr:b - pr]
            out = data[r0:r1]
            out[known & (acc > 0.0)] = 100
            out[known & (acc <= 0.0)] = 0
        return OccupancyGrid(data, res, (x0, y0, 0.0))


CLEAR_CELLS_PER_INSERT = 1 << 16  # cells of a dropped local map emptied per insertion (about 1.5 MB)


class ActiveSubmaps:
    """The space the front end matches against: Cartographer's active submaps (its local SLAM).

    Every inserted scan goes into the (at most two) active local maps, each a
    ``MultiResolutionMap`` of its own. A new one begins when the newest has taken in half of
    ``length_m`` of travel, and the oldest is then dropped: the matched one (``matched``, the
    oldest) always holds between half of ``length_m`` and ``length_m`` of the latest travel,
    never less than half (a map just begun holds too little to match against). Space mapped
    earlier is not in it, so it cannot pull a match however well it fits (the first pass of a
    place, drifted since): it re-enters only through a verified loop closure. The whole map is
    kept apart (``ScanMatcher.map``). Travel, not scans nor turns, ages a local map: the drift
    it guards against grows with the distance travelled (the loop closure's model of the front
    end's error, ``slam.loop_closure.odometry_sigma_per_m``); a turn in place sees the same space.

    The windows move with the robot (``recentre``) and forget what they leave.

    Memory: three map buffers (two active, one being emptied), allocated and made resident here
    (``LogOddsGrid.prefault``), before the first scan: a dropped map's arrays begin the next one,
    so the scan path never allocates nor maps a page (it did, on first touch, and those scans
    were the front end's p99)."""

    BUFFERS = 3  # two active local maps and the one being emptied

    def __init__(self, size: int, resolution: float, levels: int, *, p_free: float, p_occupied: float,
                 logodds_limit: float, length_m: float) -> None:
        if not (length_m > 0.0 and math.isfinite(length_m)):
            raise ValueError(f"a local map's length must be a finite number > 0 (m), got {length_m!r}")
        self.length_m = float(length_m)
        self.maps: list[MultiResolutionMap] = []  # oldest (matched) first
        self.travel_m: list[float] = []  # per active map: the travel inserted into it (m)
        self.begun = 0  # local maps begun since the reset
        # the dropped map is emptied a little at every insertion (clearing all it saw at once,
        # 30-40 MB on ACES, was one scan of 50 ms) and then begins the next local map
        self._retired: MultiResolutionMap | None = None
        self._buffers = [MultiResolutionMap(size, resolution, levels, p_free=p_free, p_occupied=p_occupied,
                                            logodds_limit=logodds_limit, keep_left=False, resident=True)
                         for _ in range(self.BUFFERS)]
        self._spare: list[MultiResolutionMap] = list(self._buffers)  # emptied, ready to begin a local map

    def reset(self) -> None:
        for m in self.maps + ([self._retired] if self._retired is not None else []):
            m.restart(m.center)
        self.maps = []
        self.travel_m = []
        self.begun = 0
        self._retired = None
        self._spare = list(self._buffers)

    @property
    def matched(self) -> MultiResolutionMap | None:
        """The map the front end matches against (None before the first scan)."""
        return self.maps[0] if self.maps else None

    def insert(self, pose, laser_origin: tuple[float, float], pts: np.ndarray, n: int, travel_m: float,
               recentre_margin_m: float) -> None:
        """One scan into every active map; ``travel_m``: the distance since the previous insertion."""
        if not self.maps:
            self._begin(pose)
        for i in range(len(self.maps)):
            self.travel_m[i] += travel_m
        for m in self.maps:
            half = 0.5 * m.finest.size * m.finest.resolution
            cx, cy = m.center
            if max(abs(pose[0] - cx), abs(pose[1] - cy)) > half - recentre_margin_m:
                m.recentre((pose[0], pose[1]))
            m.update(pose, laser_origin, pts, n)
        if self._retired is not None and self._retired.clear_step(CLEAR_CELLS_PER_INSERT):
            self._spare.append(self._retired)
            self._retired = None
        if self.travel_m[-1] >= 0.5 * self.length_m:
            if len(self.maps) == 2:
                if self._retired is not None:  # not emptied yet (a fast drive): the rest now
                    self._retired.restart(self._retired.center)
                    self._spare.append(self._retired)
                self._retired = self.maps.pop(0)
                self._retired.begin_clear()
                del self.travel_m[0]
            self._begin(pose)

    def _begin(self, pose) -> None:
        """A new (empty) local map round ``pose``, on an emptied buffer's arrays."""
        spare = self._spare.pop()
        spare.restart((float(pose[0]), float(pose[1])))
        self.maps.append(spare)
        self.travel_m.append(0.0)
        self.begun += 1


def local_window_cells(length_m: float, max_range_m: float, recentre_margin_m: float, resolution_m: float,
                       levels: int, size_cells: int) -> int:
    """Side (cells) of a local map's window: every endpoint of every scan it takes must fall
    inside it (an endpoint outside is not inserted), and the robot must not come within
    ``recentre_margin_m`` of its edge (a move copies the window). A local map holds at most
    ``length_m`` of travel from the pose it began at, its centre (plus one insertion's step, the
    1 m added for it and the laser's mount), and an endpoint lies at most ``max_range_m`` from
    the laser: half a side of ``length_m + max(max_range_m, recentre_margin_m) + 1`` m, rounded
    up to whole coarsest cells, at most ``size_cells`` (the whole map's window)."""
    half_m = length_m + max(max_range_m, recentre_margin_m) + 1.0
    unit = 1 << (levels - 1)
    cells = unit * math.ceil(2.0 * half_m / resolution_m / unit)
    return int(min(cells, size_cells))


class MapPiece:
    """A part of the finest level the window has left: log-odds and the known mask, cropped
    to the known cells, lower-left corner at ``origin``."""

    __slots__ = ("origin", "logodds", "known")

    def __init__(self, origin: tuple[float, float], logodds: np.ndarray, known: np.ndarray) -> None:
        self.origin = origin
        self.logodds = logodds
        self.known = known

    @property
    def nbytes(self) -> int:
        return self.logodds.nbytes + self.known.nbytes

    @classmethod
    def outside(cls, g: LogOddsGrid, shift_cols: int, shift_rows: int) -> MapPiece | None:
        """What of ``g`` falls outside its window moved by (shift_cols, shift_rows) cells
        (a shift of the full size or more: all of it), cropped to known cells; None if none."""
        known = g.known_mask()
        n = g.size
        keep = np.zeros_like(known)  # the cells the moved window still covers
        c0, c1 = max(shift_cols, 0), min(n + shift_cols, n)
        r0, r1 = max(shift_rows, 0), min(n + shift_rows, n)
        if c0 < c1 and r0 < r1:
            keep[r0:r1, c0:c1] = True
        left = known & ~keep
        if not left.any():
            return None
        rows = np.flatnonzero(left.any(axis=1))
        cols = np.flatnonzero(left.any(axis=0))
        ra, rb, ca, cb = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        lo = np.where(left[ra:rb, ca:cb], g.logodds[ra:rb, ca:cb], 0.0).astype(np.float32)
        return cls((g.origin[0] + ca * g.resolution, g.origin[1] + ra * g.resolution), lo,
                   np.ascontiguousarray(left[ra:rb, ca:cb]))


def _shift(arr: np.ndarray, rows: int, cols: int) -> None:
    """In place: arr[r, c] <- arr[r + rows, c + cols] (the window moves by +rows, +cols), zeros
    where the old array has nothing."""
    h, w = arr.shape[0], arr.shape[1]
    if abs(rows) >= h or abs(cols) >= w:
        arr[...] = 0
        return
    src = arr[max(rows, 0):h + min(rows, 0), max(cols, 0):w + min(cols, 0)].copy()
    arr[...] = 0
    arr[max(-rows, 0):h + min(-rows, 0), max(-cols, 0):w + min(-cols, 0)] = src
