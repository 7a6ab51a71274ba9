"""Loop closure behind the scan matcher: key poses, submaps, loop search, pose graph.

``LoopCloser`` takes what the front end (``ScanMatcher``) produces per scan, its pose,
covariance, status and endpoints, and:
  1. keeps a key pose (a graph node) every ``node_distance_m`` / ``node_angle_rad``, with an
     edge from the previous one: the front end's relative pose, its covariance the match's own
     (large along a corridor, after a loss) plus a floor that grows with the distance
     travelled (a front end's drift is not in its per-scan covariance);
  2. renders the scans of every ``submap_nodes`` key poses into a submap (a log-odds grid, hector's
     update, kept cropped as probabilities), fixed in the frame of its first key pose;
  3. every ``search_every_nodes`` key poses, searches the newest one's scan in the nearest
     older submaps (``loopsearch``: branch and bound, exact over the window) within a window of
     ``window_sigmas`` standard deviations of the drift accumulated since that submap (or the
     last closure, if later); a candidate must reach ``min_score``, and after Gauss-Newton on
     the submap (the front end's kernel, one level) ``min_refined_match_fraction`` of its
     endpoints must lie on occupied cells, and moved by ``ambiguity_distance_m`` in any of
     eight directions it must score below ``max_ambiguity`` of its own (a corridor fits as well
     a metre along); it becomes a loop edge submap anchor -> key pose;
  4. optimises the graph (``posegraph.optimise``) every ``optimise_every_loops`` accepted
     loops and at ``finish``; key poses added later are placed by the front end's motion from
     the newest optimised one. (Moving the newest key pose to where an accepted loop puts it,
     before the optimisation, made ACES worse: 0.0422 -> 0.0530 m.)
``corrected`` maps every scan's front-end pose through the optimised key pose before it, and
``render`` draws the map again from the optimised key poses and the scans kept between them
(one every ``render_distance_m``, as often as the front end draws its own map). Pure numerics, no I/O, no threads:
the service runs ``optimise`` in a worker (see ``services/scan_matcher.py``).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import numpy as np

from ..config.slam import SlamConfig
from ..geometry import between, compose
from ..maps.grid import OccupancyGrid
from . import kernels, loopsearch
from .grid import MultiResolutionMap, logodds
from .matcher import LOST, RECOVERED
from .posegraph import EDGE_LOOP, EDGE_ODOMETRY, OptimiseResult, PoseGraph

T = TypeVar("T")

STACK_CACHE = 8  # submaps whose max-pooled stacks (and, once refined in, unpacked grids) are kept (a loop search revisits the same few)


@dataclasses.dataclass
class Submap:
    index: int
    first_node: int
    anchor: tuple[float, float, float]  # the first key pose, as it was when the submap was drawn
    nodes: int = 0
    drawing: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # while drawn: log-odds, value, marks, hit means
    # while drawn: rows r0..r1, columns c0..c1 the rays reached (loopsearch.draw_scan grows it)
    bbox: np.ndarray = dataclasses.field(default_factory=lambda: np.array([1 << 30, -1, 1 << 30, -1], dtype=np.int64))
    # finished, cropped and packed (3 bytes a cell instead of 16: a building's log holds hundreds
    # of submaps): probability x 255 (0 where free or unknown), and the mean hit position
    # relative to the cell centre (the matcher's sub-cell surface) x 254, in cells
    value_u8: np.ndarray | None = None
    hit_i8: np.ndarray | None = None
    origin: tuple[float, float] = (0.0, 0.0)  # lower-left corner of cell (0, 0) of the grid
    centre: tuple[float, float] = (0.0, 0.0)  # mean of its key poses (anchor frame of the map)
    radius_m: float = 0.0  # farthest key pose from the centre

    @property
    def finished(self) -> bool:
        return self.value_u8 is not None

    @property
    def nbytes(self) -> int:
        return 0 if self.value_u8 is None or self.hit_i8 is None else self.value_u8.nbytes + self.hit_i8.nbytes

    def unpacked(self) -> tuple[np.ndarray, np.ndarray]:
        """(value float32 (H, W), hit_mean float32 (H, W, 3)) as the matcher's kernels read them."""
        assert self.value_u8 is not None and self.hit_i8 is not None
        value = np.empty(self.value_u8.shape, dtype=np.float32)
        hit = np.empty(self.value_u8.shape + (3,), dtype=np.float32)
        loopsearch.unpack_submap(self.value_u8, self.hit_i8, value, hit)
        return value, hit


@dataclasses.dataclass
class LoopEvent:
    node: int
    submap: int
    score: float
    refined_fraction: float
    pose: tuple[float, float, float]  # the key pose in the submap's frame, refined
    accepted: bool  # in the graph (confirmed by a second loop, or strong enough alone)
    search_ms: float
    matched: bool = True  # passed the match tests (min_score, min_refined_match_fraction, max_ambiguity)
    ambiguity: float = 0.0  # best score of the pose moved by ambiguity_distance_m, over the pose's own (1: a flat surface)


class LoopCloser:
    def __init__(self, slam: SlamConfig, laser_pose=(0.0, 0.0, 0.0)) -> None:
        self.slam = slam
        self.cfg = slam.loop_closure
        self.laser_pose = tuple(float(v) for v in laser_pose)
        self._spacing = (float(self.cfg.node_distance_m), float(self.cfg.node_angle_rad), float(self.cfg.render_distance_m),
                         float(self.cfg.render_angle_rad))
        self._graph = PoseGraph()
        # odometry edges not yet in the graph: (i, j, z, match covariance, heading of i, var_t, var_r)
        self._chain: list[tuple[int, int, tuple[float, float, float], np.ndarray, float, float, float]] = []
        self.frontend: list[tuple[float, float, float]] = []  # per node, the front end's pose
        self.estimate: list[tuple[float, float, float]] = []  # per node, the graph's pose
        self.node_stamps: list[float] = []
        self.drawn: list[tuple[float, float, float]] = []  # per node, the pose its scan was drawn into its submap at
        self.points: list[np.ndarray] = []  # per node: endpoints in base_link (float32)
        # scans between key poses kept for ``render`` (every ``render_distance_m``): (the key pose
        # before, the front end's pose, endpoints in base_link: int16 in _render_unit_m, _compact)
        self.render_scans: list[tuple[int, tuple[float, float, float], np.ndarray]] = []
        self._render_last = (0.0, 0.0, 0.0)  # front-end pose of the newest scan kept for render
        # a kept endpoint's unit: 1 mm while every endpoint fits int16 (the laser's range + a metre)
        self._render_unit_m = 1e-3 * max(1, math.ceil((slam.laser_max_range_m + 1.0) / 32.0))
        self._cum_var = [(0.0, 0.0)]  # per node: summed translation / rotation variance of the chain
        self.submaps: list[Submap] = []
        # submap index -> max-pooled stack, and -> (value, hit_mean); the most recently used last
        self._stacks: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._unpacked: collections.OrderedDict[int, tuple[np.ndarray, np.ndarray]] = collections.OrderedDict()
        self._since_node_cov: np.ndarray | None = None
        self._nodes_since_search = 0
        self._last_closure_node = -1  # the newest key pose an optimisation closed a loop at
        self._newest_loop_node = -1
        self._pending_loops = 0
        self.events: list[LoopEvent] = []
        self._candidates: list[LoopEvent] = []  # matched loops of the last confirm_window_nodes key poses
        self.optimisations: list[OptimiseResult] = []
        self.search_s = 0.0
        self.searches = 0
        self.candidates = 0
        self.search_lookups = 0  # endpoints the branch and bound looked up (its work, whatever the machine's load)
        self._l_free = logodds(slam.update_factor_free)
        self._l_occ = logodds(slam.update_factor_occupied)
        self._stats = np.zeros(kernels.ST_LEN)
        self._pose_buf = np.zeros(3)
        self._iters = np.array([20], dtype=np.int64)
        self._mark = 0
        self._refined_condition = 0.0  # of the newest refinement: the Hessian's eigenvalue ratio
        self._buffers: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # the submap being drawn
        self._arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None  # _submap_arrays
        self._near = np.empty((0, 2))  # draw_scan's endpoints within range

    # ------------------------------------------------------------------ figures
    @property
    def graph(self) -> PoseGraph:
        """The pose graph, with every key pose's edge in it."""
        self._flush_chain()
        return self._graph

    def _flush_chain(self) -> None:
        """The pending key poses' edges into the graph: the match's covariance rotated into the
        previous key pose's frame, plus the model (positive definite: the model is), inverted;
        numpy over all of them at once (one edge at a time, numpy's calls on a 3x3 cost more
        than the loop closure's search)."""
        if not self._chain:
            return
        ch = self._chain
        self._chain = []
        cov = np.array([e[3] for e in ch], dtype=np.float64).reshape(-1, 3, 3)
        th = np.array([e[4] for e in ch])
        c, s = np.cos(th), np.sin(th)
        R = np.zeros((len(ch), 3, 3))
        R[:, 0, 0] = c
        R[:, 0, 1] = s
        R[:, 1, 0] = -s
        R[:, 1, 1] = c
        R[:, 2, 2] = 1.0
        edge_cov = R @ cov @ R.transpose(0, 2, 1)
        edge_cov = 0.5 * (edge_cov + edge_cov.transpose(0, 2, 1))
        var = np.array([(e[5], e[5], e[6]) for e in ch])
        edge_cov[:, [0, 1, 2], [0, 1, 2]] += var
        self._graph.add_edges([(e[0], e[1]) for e in ch], np.array([e[2] for e in ch]), np.linalg.inv(edge_cov), EDGE_ODOMETRY)

    @property
    def accepted_loops(self) -> int:
        return sum(1 for e in self.events if e.accepted)

    @property
    def rejected_loops(self) -> int:
        """Accepted loops the optimisation dropped as inconsistent with the rest (the chain's
        pending edges are none of them: they need not be made for this)."""
        return len(self._graph.dropped)

    @property
    def optimise_s(self) -> float:
        return sum(r.seconds for r in self.optimisations)

    def warm_up(self) -> None:
        """Compile (or load) the loop search's and the refinement's kernels and import the
        solver now, not on the first loop (cold, the refinement's compilation took 25 s, the
        solver's import about 1 s)."""
        import gtsam  # noqa: F401  (the solver of posegraph.optimise)

        loopsearch.warm_up()
        sm = Submap(-1, 0, (0.0, 0.0, 0.0), value_u8=np.zeros((16, 16), np.uint8), hit_i8=np.zeros((16, 16, 2), np.int8))
        value, hit = sm.unpacked()
        value[8, :] = 1.0
        self._refine(sm, value, hit, (0.4, 0.3, 0.0), np.array([[0.0, 0.1], [0.1, 0.1], [0.2, 0.1]]))

    # ------------------------------------------------------------------ per scan
    def add(self, stamp: float, pose, covariance, points: np.ndarray, status: str) -> bool:
        """One front-end result; True when it became a key pose."""
        if status in (LOST, RECOVERED):
            # no key pose from a lost scan; what the loss cost goes into the next edge
            cov = np.asarray(covariance, dtype=np.float64).reshape(3, 3)
            c = cov if self._since_node_cov is None else np.maximum(self._since_node_cov, cov)
            self._since_node_cov = c
            if status == LOST:
                return False
        x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
        if self.frontend:
            # (the distance and turn from the last key pose, without composing poses: this runs
            # for every scan, so nothing else is converted before it; the thresholds are plain
            # floats of __init__, the model's attributes cost more than the arithmetic)
            last = self.frontend[-1]
            node_d, node_a, render_d, render_a = self._spacing
            if math.hypot(x - last[0], y - last[1]) < node_d and abs(math.remainder(th - last[2], math.tau)) < node_a:
                # a scan between key poses: kept for ``render`` once the front end has moved
                # render_distance_m / render_angle_rad since the last scan kept (key pose or not)
                kept = self._render_last
                if render_d > 0.0 and (math.hypot(x - kept[0], y - kept[1]) >= render_d
                                       or abs(math.remainder(th - kept[2], math.tau)) >= render_a):
                    self._render_last = (x, y, th)
                    self.render_scans.append((len(self.frontend) - 1, self._render_last, self._compact(points)))
                return False
        self._add_node(float(stamp), (x, y, th), np.asarray(covariance, dtype=np.float64).reshape(3, 3), points)
        self._render_last = (x, y, th)
        return True

    def _compact(self, points: np.ndarray) -> np.ndarray:
        """A kept scan's endpoints as the map needs them: one per ``render_voxel_m`` square (the
        first in scan order; Cartographer's voxel filter before insertion: at 720 beams a wall
        a metre away has a dozen endpoints per 5 cm cell), in int16 units of ``_render_unit_m``
        (1 mm up to 32 m): 4 bytes a point instead of 8."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        voxel = self.cfg.render_voxel_m
        if voxel > 0.0 and len(p) > 1:
            key = np.floor(p / voxel).astype(np.int64)
            _, first = np.unique(key[:, 0] * 4_000_003 + key[:, 1], return_index=True)
            p = p[np.sort(first)]
        return np.clip(np.rint(p / self._render_unit_m), -32767, 32767).astype(np.int16)

    def kept_points(self, j: int) -> np.ndarray:
        """The endpoints (base_link, float64 metres) of kept scan ``j`` (``render_scans``)."""
        return self.render_scans[j][2].astype(np.float64) * self._render_unit_m

    def _add_node(self, stamp, pose, cov, points) -> None:
        c = self.cfg
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        k = len(self.frontend)
        if k == 0:
            est = pose
        else:
            prev = self.frontend[-1]
            z = between(prev, pose)
            dist = math.hypot(z[0], z[1])
            st = c.odometry_sigma_m + c.odometry_sigma_per_m * dist
            sr = c.odometry_sigma_rad + c.odometry_sigma_rad_per_m * dist
            match = cov if self._since_node_cov is None else np.maximum(cov, self._since_node_cov)
            est = compose(self.estimate[-1], z)
            self._graph.add_node(est)
            # the edge's information is made when the graph is next read (_flush_chain), for
            # all pending key poses in one vectorised pass
            self._chain.append((k - 1, k, z, np.array(match, dtype=np.float64), prev[2], st * st, sr * sr))
            # the drift variance along the chain: the translation block's trace is the same in
            # every frame, so it needs no rotation
            vt, vr = self._cum_var[-1]
            self._cum_var.append((vt + 0.5 * float(match[0, 0] + match[1, 1]) + st * st, vr + float(match[2, 2]) + sr * sr))
        if k == 0:
            self._graph.add_node(est)
        self._since_node_cov = None
        self.frontend.append(pose)
        self.estimate.append(est)
        self.drawn.append(est)
        self.node_stamps.append(stamp)
        self.points.append(pts.astype(np.float32))
        self._insert(k, est, pts)
        self._nodes_since_search += 1
        if self._nodes_since_search >= c.search_every_nodes:
            self._nodes_since_search = 0
            self._search(k)
        if self._pending_loops >= c.optimise_every_loops:
            self.optimise()

    # ------------------------------------------------------------------ submaps
    def _insert(self, k: int, est, pts: np.ndarray) -> None:
        c = self.cfg
        sm = self.submaps[-1] if self.submaps and not self.submaps[-1].finished else None
        res = self.slam.resolution_m
        if sm is None:
            sm = Submap(len(self.submaps), k, est)
            half = 0.5 * c.submap_size_cells * res
            if self._buffers is None:
                n = c.submap_size_cells
                self._buffers = (np.zeros((n, n), np.float32), np.zeros((n, n), np.float32), np.zeros((n, n), np.int32),
                                 np.zeros((n, n, 3), np.float32))
            sm.drawing = self._buffers
            sm.origin = (est[0] - half, est[1] - half)
            self.submaps.append(sm)
        assert sm.drawing is not None
        lo, value, marks, hit_mean = sm.drawing
        if self._near.shape[0] < pts.shape[0]:
            self._near = np.empty((pts.shape[0], 2))
        self._mark += 2
        # hector's update with the per-cell hit means (the refinement matches the sub-cell
        # surface as the front end does: on cell centres a loop is up to half a cell off); the
        # box the rays reached grows with it, so the crop at the end needs no pass over the grid
        loopsearch.draw_scan(lo, value, marks, hit_mean, self._mark - 1, self._mark, sm.origin[0], sm.origin[1], res,
                             np.asarray(est, dtype=np.float64), self.laser_pose[0], self.laser_pose[1], pts, pts.shape[0],
                             c.submap_max_range_m, self._l_free, self._l_occ, -self.slam.logodds_limit,
                             self.slam.logodds_limit, self._near, sm.bbox)
        sm.nodes += 1
        if sm.nodes >= c.submap_nodes:
            self._finish_submap(sm)

    def _finish_submap(self, sm: Submap) -> None:
        assert sm.drawing is not None
        lo, value, marks, hit_mean = sm.drawing
        res = self.slam.resolution_m
        r0, r1, c0, c1 = (int(v) for v in sm.bbox)
        if r1 <= r0 or c1 <= c0:
            r0, r1, c0, c1 = 0, 1, 0, 1
        sm.value_u8 = np.empty((r1 - r0, c1 - c0), np.uint8)
        sm.hit_i8 = np.empty((r1 - r0, c1 - c0, 2), np.int8)
        # one submap is drawn at a time: the next one draws on the same grids, cleared where
        # this one's rays reached (a fresh 1024^2 set per submap cost more than drawing into it)
        loopsearch.pack_submap(lo, value, marks, hit_mean, r0, r1, c0, c1, sm.value_u8, sm.hit_i8)
        sm.origin = (sm.origin[0] + c0 * res, sm.origin[1] + r0 * res)
        xy = np.array([self.estimate[i][:2] for i in range(sm.first_node, sm.first_node + sm.nodes)])
        ctr = xy.mean(axis=0)
        sm.centre = (float(ctr[0]), float(ctr[1]))
        sm.radius_m = float(np.max(np.hypot(xy[:, 0] - ctr[0], xy[:, 1] - ctr[1])))
        sm.drawing = None

    def _submap_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(first key pose, anchor, centre, radius) of every finished submap, as arrays (made
        again only when a submap has finished since)."""
        n = len(self.submaps) - (0 if self.submaps and self.submaps[-1].finished else 1)
        if self._arrays is None or self._arrays[0].shape[0] != n:
            done = self.submaps[:n]
            self._arrays = (np.array([sm.first_node for sm in done], dtype=np.int64).reshape(-1),
                            np.array([sm.anchor for sm in done], dtype=np.float64).reshape(-1, 3),
                            np.array([sm.centre for sm in done], dtype=np.float64).reshape(-1, 2),
                            np.array([sm.radius_m for sm in done], dtype=np.float64).reshape(-1))
        return self._arrays

    def _stack(self, sm: Submap) -> np.ndarray:
        """The submap's max-pooled stack (kept for the last ``STACK_CACHE`` submaps searched)."""
        def build() -> np.ndarray:
            assert sm.value_u8 is not None
            return loopsearch.build_stack(sm.value_u8, self.cfg.branch_depth)
        return _cached(self._stacks, sm.index, build)

    def _grids(self, sm: Submap) -> tuple[np.ndarray, np.ndarray]:
        """(value, hit mean) as the refinement's kernel reads them; unpacked only for a
        candidate that reached ``min_score`` (half of ACES's do not), kept like the stacks."""
        return _cached(self._unpacked, sm.index, sm.unpacked)

    # ------------------------------------------------------------------ loop search
    def _search(self, q: int) -> None:
        c = self.cfg
        # the submaps searched: all but the newest min_separation_submaps (every one before the
        # submap being drawn is finished)
        newest = len(self.submaps) - (0 if self.submaps and self.submaps[-1].finished else 1)
        n_old = max(0, newest - c.min_separation_submaps + 1)
        if n_old == 0:
            return
        pts = self.points[q]
        lx, ly = self.laser_pose[0], self.laser_pose[1]
        r = np.hypot(pts[:, 0] - lx, pts[:, 1] - ly)
        pts = np.ascontiguousarray(pts[r <= c.submap_max_range_m], dtype=np.float64)
        if pts.shape[0] < c.min_points:
            return
        older = self.submaps[:n_old]
        # every older submap at once (this runs every few key poses against all of them): the
        # key pose in the submap's frame by the graph's current estimate, compose(anchor,
        # between(first key pose, key pose)), and the window from the drift since then; the
        # finished submaps' fixed figures are kept as arrays (_submap_arrays)
        first, anchor, centre, radius = (a[:n_old] for a in self._submap_arrays())
        est_first = np.array([self.estimate[i] for i in first])
        ex, ey, et = self.estimate[q]
        cf, sf = np.cos(est_first[:, 2]), np.sin(est_first[:, 2])
        dx, dy = ex - est_first[:, 0], ey - est_first[:, 1]
        bx, by, bt = cf * dx + sf * dy, -sf * dx + cf * dy, et - est_first[:, 2]
        ca, sa = np.cos(anchor[:, 2]), np.sin(anchor[:, 2])
        px, py = anchor[:, 0] + ca * bx - sa * by, anchor[:, 1] + sa * bx + ca * by
        pt = np.mod(anchor[:, 2] + bt + math.pi, math.tau) - math.pi
        cum = np.asarray(self._cum_var[q]) - np.asarray([self._cum_var[max(int(i), self._last_closure_node, 0)] for i in first])
        lin = np.minimum(np.maximum(c.window_sigmas * np.sqrt(np.maximum(cum[:, 0], 0.0)), c.window_min_m), c.window_max_m)
        ang = np.minimum(np.maximum(c.window_sigmas * np.sqrt(np.maximum(cum[:, 1], 0.0)), c.window_min_rad), c.window_max_rad)
        dist = np.hypot(px - centre[:, 0], py - centre[:, 1])
        near = np.flatnonzero(dist <= radius + lin)
        if near.size == 0:
            return
        near = near[np.argsort(dist[near], kind="stable")]
        self.searches += 1
        # branch and bound scores a thinned scan (one endpoint per search_voxel_m square, weighted
        # by the endpoints it stands for), the refinement and the ambiguity test every endpoint
        coarse, weight = loopsearch.voxel_filter(pts, c.search_voxel_m)
        for i in near[: c.search_max_submaps]:
            sm = older[int(i)]
            pred = (float(px[i]), float(py[i]), float(pt[i]))
            lin_i, ang_i = float(lin[i]), float(ang[i])
            t0 = time.perf_counter()
            self.candidates += 1
            found, score, _nodes, lookups = loopsearch.search(self._stack(sm), sm.origin, self.slam.resolution_m, coarse, pred, lin_i,
                                                              ang_i, c.min_score, weight)
            self.search_lookups += lookups
            matched = False
            frac = ambiguity = 0.0
            refined = found
            if score >= c.min_score:
                value, hit = self._grids(sm)
                refined, frac = self._refine(sm, value, hit, found, pts)
                # a scan in a corridor fits the submap anywhere along it: such a loop says nothing
                # there, and its best fit is wherever the noise put it
                matched = (frac >= c.min_refined_match_fraction and self._refined_condition >= c.min_condition
                           and math.hypot(refined[0] - found[0], refined[1] - found[1]) <= 2.0 * self.slam.resolution_m * (1 << (c.branch_depth - 1)))
                if matched:
                    # a corridor with a few doors passes the Hessian's test (the doors' edges
                    # constrain the fit locally) and still scores about as well a metre along
                    # it (the hospital route: three loops 1.0-1.6 m off, scores 0.93-0.95, the
                    # score within 3 % over +-1.5 m): the pose must stand out from its ring
                    ambiguity = self._ambiguity(value, sm.origin, pts, refined)
                    matched = ambiguity <= c.max_ambiguity
            dt = time.perf_counter() - t0
            self.search_s += dt
            event = LoopEvent(q, sm.index, score, frac, refined, False, dt * 1e3, matched, ambiguity)
            self.events.append(event)
            if matched:
                self.propose(event)
                break

    def propose(self, event: LoopEvent) -> bool:
        """A loop that passed the match tests (``event.matched``): into the graph when a second
        loop from the last ``confirm_window_nodes`` key poses agrees with it (the two loops and
        the chains between their key poses and between their submaps close a cycle within
        ``confirm_chi2``), or alone when its score reaches ``lone_loop_min_score``; otherwise it
        waits for such a second loop, and is forgotten once it is that many key poses old.
        One false loop then cannot enter the graph on its own: the optimisation's chi-square
        test drops a loop the others contradict, but a graph with one true loop cannot say
        which of two is false. True if the loop entered the graph now."""
        c = self.cfg
        q = event.node
        self._candidates = [e for e in self._candidates if q - e.node <= c.confirm_window_nodes]
        agree = [e for e in self._candidates if e.node != q and self._consistent(e, event)]
        self._candidates.append(event)
        if not agree and event.score < c.lone_loop_min_score:
            return False
        for e in agree + [event]:
            if not e.accepted:
                self._add_loop(e)
        return True

    def _add_loop(self, e: LoopEvent) -> None:
        c = self.cfg
        sm = self.submaps[e.submap]
        info = np.diag([1.0 / c.loop_sigma_m ** 2, 1.0 / c.loop_sigma_m ** 2, 1.0 / c.loop_sigma_rad ** 2])
        m = self._loop_anchor(sm, e.pose)
        self.graph.add_edge(m, e.node, between(self.drawn[m], e.pose), info, EDGE_LOOP)
        e.accepted = True
        self._pending_loops += 1
        self._newest_loop_node = max(self._newest_loop_node, e.node)

    def _loop_anchor(self, sm: Submap, pose) -> int:
        """The key pose a loop into ``sm`` at ``pose`` (the submap's frame) is measured from:
        with ``loop_anchor`` ``nearest``, the submap's key pose drawn nearest to it, so the
        edge holds only what the scan matched, the walls seen from there (from the first key
        pose it also claims, at ``loop_sigma_m``, the front end's drift inside the submap
        between its first key pose and the place matched: up to ``submap_nodes`` x
        ``node_distance_m`` of travel); ``first``: the submap's first key pose."""
        if self.cfg.loop_anchor == "first" or sm.nodes <= 1:
            return sm.first_node
        xy = np.asarray(self.drawn[sm.first_node:sm.first_node + sm.nodes])[:, :2]
        return sm.first_node + int(np.argmin(np.hypot(xy[:, 0] - pose[0], xy[:, 1] - pose[1])))

    def _consistent(self, a: LoopEvent, b: LoopEvent) -> bool:
        """Whether loops ``a`` and ``b`` agree: where they put b's key pose relative to a's
        against where the graph has it, whitened by the drift variance of the chain between
        the two key poses, of the chain between the two submaps' first key poses and of the
        two loops."""
        c = self.cfg
        sa, sb = self.submaps[a.submap], self.submaps[b.submap]
        # each loop puts its key pose at first key pose (graph) o (anchor -> key pose (loop))
        pa = compose(self.estimate[sa.first_node], between(sa.anchor, a.pose))
        pb = compose(self.estimate[sb.first_node], between(sb.anchor, b.pose))
        by_loops = between(pa, pb)
        by_graph = between(self.estimate[a.node], self.estimate[b.node])
        ex, ey = by_loops[0] - by_graph[0], by_loops[1] - by_graph[1]
        er = math.remainder(by_loops[2] - by_graph[2], math.tau)
        cum = self._cum_var
        vt = (abs(cum[b.node][0] - cum[a.node][0]) + abs(cum[sb.first_node][0] - cum[sa.first_node][0])
              + 2.0 * c.loop_sigma_m ** 2)
        vr = (abs(cum[b.node][1] - cum[a.node][1]) + abs(cum[sb.first_node][1] - cum[sa.first_node][1])
              + 2.0 * c.loop_sigma_rad ** 2)
        return (ex * ex + ey * ey) / vt + er * er / vr <= c.confirm_chi2

    def _ambiguity(self, value: np.ndarray, origin, pts: np.ndarray, pose) -> float:
        """The best mean cell value under the endpoints with the pose moved by
        ``ambiguity_distance_m`` in one of eight directions, over the pose's own: near 1 where
        the submap fits the scan as well elsewhere (along a corridor), low at a unique fit."""
        res = self.slam.resolution_m
        d = self.cfg.ambiguity_distance_m
        c, s = math.cos(pose[2]), math.sin(pose[2])
        x = pose[0] + c * pts[:, 0] - s * pts[:, 1] - origin[0]
        y = pose[1] + s * pts[:, 0] + c * pts[:, 1] - origin[1]
        a = np.arange(9) * (math.tau / 8.0)
        sx = np.where(np.arange(9) == 0, 0.0, d * np.cos(a - a[1]))  # row 0: the pose itself
        sy = np.where(np.arange(9) == 0, 0.0, d * np.sin(a - a[1]))
        col = np.floor((x[None, :] + sx[:, None]) / res).astype(np.int64)
        row = np.floor((y[None, :] + sy[:, None]) / res).astype(np.int64)
        h, w = value.shape
        ok = (col >= 0) & (row >= 0) & (col < w) & (row < h)
        v = np.where(ok, value[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)], 0.0).sum(axis=1)
        return float(v[1:].max() / v[0]) if v[0] > 0.0 else 1.0

    def _refine(self, sm: Submap, value: np.ndarray, hit: np.ndarray, start, pts):
        """Gauss-Newton on the submap's grid (the front end's kernel, one level, ending on the
        sub-cell surface); (pose, share of the endpoints inside the submap on occupied cells)."""
        p = self.slam
        kernels.match_levels((value,), (hit,), sm.origin[0], sm.origin[1], p.resolution_m, pts, pts.shape[0],
                             np.asarray(start, dtype=np.float64), p.prior_weight_translation, p.prior_weight_rotation, self._iters,
                             0, 3.0, 0.2, p.convergence_tol_cells, p.coarse_convergence_tol_cells, p.degenerate_condition,
                             p.subcell_switch_cells, self._pose_buf, self._stats)
        inside = self._stats[kernels.ST_INSIDE]
        frac = float(self._stats[kernels.ST_MATCHED] / inside) if inside > 0 else 0.0
        self._refined_condition = float(self._stats[kernels.ST_COND])
        x, y, th = self._pose_buf.tolist()
        return (x, y, th), frac

    # ------------------------------------------------------------------ optimisation
    def optimise(self) -> OptimiseResult | None:
        """Optimise the graph now; the key poses' estimates follow."""
        self._pending_loops = 0
        if self.graph.loop_edges == 0:
            return None
        c = self.cfg
        res = self.graph.optimise(loss=c.robust_loss, loss_scale=c.robust_loss_scale, reject_chi2=c.reject_chi2)
        self.estimate = [(float(a), float(b), float(t)) for a, b, t in res.poses]
        self._last_closure_node = self._newest_loop_node
        self.optimisations.append(res)
        return res

    def finish(self) -> OptimiseResult | None:
        """The end of a log: optimise if any loop came since the last optimisation."""
        if self._pending_loops or (self.graph.loop_edges and not self.optimisations):
            return self.optimise()
        return None

    def corrected(self, stamps: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """Every scan's front-end pose moved with the optimised key pose at or before it."""
        out = np.array(poses, dtype=np.float64).reshape(-1, 3)
        if not self.frontend:
            return out
        ns = np.asarray(self.node_stamps)
        k = np.searchsorted(ns, np.asarray(stamps, dtype=np.float64), side="right") - 1
        sel = k >= 0
        fe = np.asarray(self.frontend)[k[sel]]
        est = np.asarray(self.estimate)[k[sel]]
        p = out[sel]
        # between(fe, p), then compose(est, .), vectorised
        c, s = np.cos(fe[:, 2]), np.sin(fe[:, 2])
        dx, dy = p[:, 0] - fe[:, 0], p[:, 1] - fe[:, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
        q = np.empty_like(p)
        q[:, 0] = est[:, 0] + c * lx - s * ly
        q[:, 1] = est[:, 1] + s * lx + c * ly
        q[:, 2] = np.mod(est[:, 2] + p[:, 2] - fe[:, 2] + np.pi, 2.0 * np.pi) - np.pi
        out[sel] = q
        return out

    def render(self) -> MultiResolutionMap:
        """The map drawn again from the optimised key poses (the front end's window and its
        pieces, so it has no size limit)."""
        p = self.slam
        first = self.estimate[0] if self.estimate else (0.0, 0.0, 0.0)
        m = MultiResolutionMap(p.size_cells, p.resolution_m, 1, p_free=p.update_factor_free, p_occupied=p.update_factor_occupied,
                               center=(first[0], first[1]), logodds_limit=p.logodds_limit)
        for est, pts in self.scans_to_draw(0, 0):
            self.draw(m, est, pts)
        return m

    def scans_to_draw(self, key_from: int, kept_from: int) -> Iterator[tuple[tuple[float, float, float], np.ndarray]]:
        """(pose in the optimised frame, endpoints float64) of the key poses from ``key_from``
        and of the scans kept between them (``render_scans``) from ``kept_from``, in the order
        they came; a kept scan is moved with the optimised key pose before it."""
        kept = self.render_scans
        j = kept_from
        for k in range(key_from, len(self.estimate) + 1):
            while j < len(kept) and (k == len(self.estimate) or kept[j][0] < k):
                i, fe, _ = kept[j]
                yield compose(self.estimate[i], between(self.frontend[i], fe)), self.kept_points(j)
                j += 1
            if k < len(self.estimate):
                yield self.estimate[k], np.ascontiguousarray(self.points[k], dtype=np.float64)

    def draw(self, m: MultiResolutionMap, est, pts: np.ndarray) -> None:
        """One key pose's scan into ``m`` at ``est``, its window moved first when the pose comes
        near an edge (as the front end's ``_keep_inside``)."""
        p = self.slam
        half = 0.5 * m.finest.size * m.finest.resolution
        cx, cy = m.center
        if max(abs(est[0] - cx), abs(est[1] - cy)) > half - p.map_recentre_margin_m:
            m.recentre((est[0], est[1]))
        m.update(np.asarray(est, dtype=np.float64), (self.laser_pose[0], self.laser_pose[1]), pts, pts.shape[0])




@dataclasses.dataclass
class _Flush:
    """A request queued behind the results: BackgroundLoopCloser.flush waits for ``done``."""

    done: threading.Event


class BackgroundLoopCloser:
    """A ``LoopCloser`` on its own thread, for the live scan matcher: ``submit`` only queues a
    front-end result (it never waits for a search or an optimisation), the thread feeds them
    to the closer in order, keeps a map drawn from the optimised key poses (drawn again after
    every optimisation, extended by every key pose in between) and the newest correction
    (front end -> optimised map frame). Only the thread touches the closer; readers get
    snapshots it leaves (``correct``, ``grid``, ``figures`` never wait for it, so a publication
    cannot hold the scan path for the length of an optimisation). The kernels and GTSAM
    release the GIL, so the scan path keeps its core."""

    def __init__(self, slam: SlamConfig, laser_pose=(0.0, 0.0, 0.0)) -> None:
        import queue
        import threading

        self.closer = LoopCloser(slam, laser_pose)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._empty = queue.Empty
        self._correction = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # (front-end pose, optimised pose) of one key pose
        self._map: MultiResolutionMap | None = None
        self._drawn = 0  # key poses in _map
        self._drawn_kept = 0  # and scans kept between them (LoopCloser.render_scans)
        self._optimisations = 0
        self._want_grid = threading.Event()
        self._grid: OccupancyGrid | None = None  # the newest grid of _map, made when asked for
        self._figures: dict[str, float] = {}
        self.errors = 0
        self.last_error = ""
        self._snapshot()
        self._thread = threading.Thread(target=self._work, name="loop-closure", daemon=True)
        self._thread.start()

    def warm_up(self) -> None:
        self.closer.warm_up()

    def submit(self, stamp: float, pose, covariance, points: np.ndarray, status: str) -> None:
        self._queue.put((float(stamp), tuple(pose), np.array(covariance), np.array(points, dtype=np.float32), status))

    @property
    def backlog(self) -> int:
        return self._queue.qsize()

    def _work(self) -> None:
        while True:
            try:
                item = self._queue.get(timeout=0.1)
            except self._empty:
                item = ()
            if item is None:
                return
            try:
                if isinstance(item, _Flush):
                    self._flush(item)
                elif item:
                    self._step(item)
                if self._want_grid.is_set() and self._map is not None:
                    self._want_grid.clear()
                    self._grid = self._map.to_occupancy_grid()
            except Exception as exc:  # a bug must not kill the thread silently: counted, reported
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            self._snapshot()

    def _step(self, item) -> None:
        c = self.closer
        if c.add(*item):
            k = len(c.estimate) - 1
            self._correction = (c.frontend[k], c.estimate[k])
        if self._follow_optimisation():
            self._want_grid.set()
        elif self._map is not None:
            for pose, pts in c.scans_to_draw(self._drawn, self._drawn_kept):
                c.draw(self._map, pose, pts)
        self._drawn = len(c.estimate)
        self._drawn_kept = len(c.render_scans)

    def _follow_optimisation(self) -> bool:
        """After an optimisation the map is drawn again from the optimised key poses; True
        when there was one since the last call."""
        c = self.closer
        if len(c.optimisations) == self._optimisations:
            return False
        self._optimisations = len(c.optimisations)
        self._map = c.render()
        return True

    def _flush(self, request: _Flush) -> None:
        """Everything queued before ``request`` is in; optimise the loops found since the last
        optimisation (``LoopCloser.finish``), draw the map again if that moved the key poses,
        and leave a fresh grid."""
        try:
            c = self.closer
            c.finish()
            if self._follow_optimisation():
                self._drawn = len(c.estimate)
                self._drawn_kept = len(c.render_scans)
                k = len(c.estimate) - 1
                self._correction = (c.frontend[k], c.estimate[k])
            if self._map is not None:
                self._grid = self._map.to_occupancy_grid()
        finally:
            request.done.set()

    def flush(self, timeout_s: float = 30.0) -> bool:
        """Wait (blocking: call it off the event loop) until every result submitted so far is in
        the graph, the pending loops are optimised and ``grid`` holds the map drawn from the
        result (``map/save``: the saved map must not miss the last loop). False on timeout."""
        request = _Flush(threading.Event())
        self._queue.put(request)
        return request.done.wait(timeout_s)

    def _snapshot(self) -> None:
        c = self.closer
        self._figures = {"key_poses": len(c.estimate), "loop_searches": c.candidates, "loops_accepted": c.accepted_loops,
                         "loops_dropped": c.rejected_loops, "optimisations": len(c.optimisations),
                         "optimise_ms": round(c.optimisations[-1].seconds * 1e3, 1) if c.optimisations else 0.0,
                         "loop_backlog": self.backlog, "loop_errors": self.errors}

    def correct(self, pose) -> tuple[float, float, float]:
        """A front-end pose in the optimised map's frame."""
        fe, est = self._correction
        return compose(est, between(fe, (float(pose[0]), float(pose[1]), float(pose[2]))))

    def grid(self) -> OccupancyGrid | None:
        """The newest map drawn from the optimised key poses (an ``OccupancyGrid``; None before
        the first optimisation). Asks the thread for a fresh one, which the next call gets."""
        self._want_grid.set()
        return self._grid

    def figures(self) -> dict[str, float]:
        return dict(self._figures)

    def close(self, timeout_s: float = 5.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout_s)


__all__ = ["LoopCloser", "BackgroundLoopCloser", "LoopEvent", "Submap"]


def _cached(cache: collections.OrderedDict[int, T], key: int, make: Callable[[], T]) -> T:
    """``cache[key]``, made by ``make()`` when missing; the least recently used entries beyond
    ``STACK_CACHE`` are dropped."""
    got = cache.get(key)
    if got is None:
        got = make()
        cache[key] = got
        while len(cache) > STACK_CACHE:
            cache.popitem(last=False)
    else:
        cache.move_to_end(key)
    return got
