"""A 2-D pose graph and its robust optimisation (arrays in, arrays out; no I/O).

Nodes are poses (x, y, theta) in the map frame. An edge (i, j, z, Omega) says: the pose of
node j seen from node i is z = (dx, dy, dtheta), with information Omega (3x3, the inverse of
the covariance of z, in node i's frame). The residual of an edge is
``L^T (between(x_i, x_j) - z)`` (theta wrapped), with ``L L^T = Omega``, so a residual of 1
is one standard deviation.

``optimise`` minimises the sum over edges with GTSAM's Levenberg-Marquardt (``BetweenFactorPose2``,
sparse Cholesky) or SciPy's ``least_squares`` (``backend``). GTSAM is the default by measurement
(``python -m bench slam_loop``: a 3001-node graph with 83 loops, both reach the same optimum,
GTSAM in 0.37 s plus 0.18 s to build the factors, SciPy's trust-region solver with LSMR on the
sparse analytic Jacobian in 7.8 s); both have cp311 aarch64 wheels. Node 0 is held fixed (the
gauge), and the solve runs in three stages:
1. plain least squares from the front end's poses. A robust loss cannot come first: after a
   long drift a true loop's residual is tens of standard deviations (its match is precise, the
   drift is large), and Huber or Cauchy would discount it as an outlier and leave the loop open;
2. the consistency check: a loop edge whose squared whitened residual after the solve exceeds
   ``reject_chi2`` (a chi-square bound over 3 degrees of freedom) disagrees with the rest of
   the graph; the worst one is dropped and the graph solved again, until none is left over the
   bound (Olson's RRR and switchable constraints make the same test). A false loop pulls the
   chain far from what its odometry says, so its own residual stays large and it is found;
3. a final solve with a robust loss (Cauchy by default, scale in standard deviations) on the
   loop edges that are left, from the consistent solution: where loops agree, one that does
   not is discounted (Cauchy's influence falls with the error; Huber's only stops growing, so
   it leaves a bounded bend), and the loops that closed are not blocked. (On the odometry edges too it would let a
   loop that survived the check bend the chain further: the chain's resistance is what
   discounting large residuals discounts.)
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

EDGE_ODOMETRY = 0  # consecutive nodes, from the front end
EDGE_LOOP = 1  # a loop closure (may be wrong: subject to the consistency check)


@dataclasses.dataclass
class OptimiseResult:
    poses: np.ndarray  # (N, 3) optimised
    cost_before: float  # 0.5 * sum of squared whitened residuals (no loss), at the start
    cost_after: float  # the same at the result, over the kept edges
    rejected: np.ndarray  # indices of loop edges dropped as inconsistent
    solves: int  # least_squares calls (1 + one per rejection round)
    evaluations: int  # over all solves: GTSAM's iterations, or SciPy's residual evaluations
    seconds: float


class PoseGraph:
    """Nodes and edges, grown one at a time; ``optimise`` works on copies of the arrays."""

    def __init__(self) -> None:
        self._poses: list[tuple[float, float, float]] = []
        self._ij: list[tuple[int, int]] = []
        self._z: list[tuple[float, float, float]] = []
        self._sqrt_info: list[list[list[float]]] = []  # per edge L^T, upper triangular
        self._kind: list[int] = []
        self._dropped: set[int] = set()  # loop edges an optimisation found inconsistent

    @property
    def nodes(self) -> int:
        return len(self._poses)

    @property
    def edges(self) -> int:
        return len(self._ij)

    @property
    def loop_edges(self) -> int:
        """Loop edges in use (not dropped)."""
        return sum(1 for k in self._kind if k == EDGE_LOOP) - len(self._dropped)

    @property
    def dropped(self) -> list[int]:
        """Loop edges dropped as inconsistent by earlier optimisations (they stay out)."""
        return sorted(self._dropped)

    def add_node(self, pose) -> int:
        p = tuple(float(v) for v in pose)
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"a node pose must be three finite numbers (x, y, theta), got {pose!r}")
        self._poses.append((p[0], p[1], p[2]))
        return len(self._poses) - 1

    def add_edge(self, i: int, j: int, z, information, kind: int = EDGE_ODOMETRY) -> int:
        """Edge i -> j measuring ``z`` with 3x3 ``information`` (symmetric positive definite)."""
        try:
            info = np.asarray(information, dtype=np.float64)
        except (TypeError, ValueError):
            info = np.zeros(0)
        if info.shape != (3, 3):
            raise ValueError(f"an edge information matrix must be 3x3 and finite, got {information!r}")
        try:
            zz = np.asarray(z, dtype=np.float64).reshape(1, -1)
        except (TypeError, ValueError):
            zz = np.zeros((1, 0))
        if zz.shape != (1, 3):
            raise ValueError(f"an edge measurement must be three finite numbers, got {z!r}")
        self.add_edges([(i, j)], zz, info[None], kind)
        return len(self._ij) - 1

    def add_edges(self, ij, z, information, kind: int = EDGE_ODOMETRY) -> None:
        """Edges ``ij`` (M, 2) measuring ``z`` (M, 3) with ``information`` (M, 3, 3), each
        symmetric positive definite, all of one ``kind``: one vectorised check and Cholesky
        factor for many edges (the loop closer's chain of key poses)."""
        n = len(self._poses)
        ij = np.asarray(ij, dtype=np.int64).reshape(-1, 2)
        z = np.asarray(z, dtype=np.float64)
        info = np.asarray(information, dtype=np.float64)
        m = ij.shape[0]
        if z.shape != (m, 3):
            raise ValueError(f"edge measurements must be three numbers per edge, got shape {z.shape} for {m} edges")
        if info.shape != (m, 3, 3):
            raise ValueError(f"edge information matrices must be 3x3 per edge, got shape {info.shape} for {m} edges")
        bad = np.flatnonzero((ij[:, 0] < 0) | (ij[:, 0] >= n) | (ij[:, 1] < 0) | (ij[:, 1] >= n) | (ij[:, 0] == ij[:, 1]))
        if bad.size:
            i, j = (int(v) for v in ij[bad[0]])
            raise ValueError(f"an edge joins two different existing nodes, got {i} -> {j} with {n} nodes")
        bad = np.flatnonzero(~np.isfinite(z).all(axis=1))
        if bad.size:
            raise ValueError(f"an edge measurement must be three finite numbers, got {z[bad[0]].tolist()!r}")
        bad = np.flatnonzero(~np.isfinite(info).all(axis=(1, 2)))
        if bad.size:
            raise ValueError(f"an edge information matrix must be 3x3 and finite, got {info[bad[0]].tolist()!r}")
        if kind not in (EDGE_ODOMETRY, EDGE_LOOP):
            raise ValueError(f"unknown edge kind {kind!r}")
        info = 0.5 * (info + info.transpose(0, 2, 1))
        try:
            chol = np.linalg.cholesky(info)  # info = L L^T, per edge
        except np.linalg.LinAlgError:
            chol = None
        if chol is None or not np.isfinite(chol).all():
            pd = np.array([np.all(np.linalg.eigvalsh(a) > 0.0) for a in info])
            raise ValueError(f"an edge information matrix must be positive definite, got {info[int(np.argmin(pd))].tolist()}")
        self._ij.extend((int(a), int(b)) for a, b in ij.tolist())
        self._z.extend((a, b, c) for a, b, c in z.tolist())
        # residual = L^T e, so |r|^2 = e^T info e
        self._sqrt_info.extend(chol.transpose(0, 2, 1).tolist())
        self._kind.extend([int(kind)] * m)

    def set_poses(self, poses) -> None:
        p = np.asarray(poses, dtype=np.float64)
        if p.shape != (len(self._poses), 3) or not np.all(np.isfinite(p)):
            raise ValueError(f"expected ({len(self._poses)}, 3) finite poses, got shape {p.shape}")
        self._poses = [(float(a), float(b), float(c)) for a, b, c in p]

    def arrays(self):
        """(poses (N, 3), ij (M, 2), z (M, 3), sqrt_info (M, 3, 3), kind (M,))."""
        return (np.asarray(self._poses, dtype=np.float64).reshape(-1, 3),
                np.asarray(self._ij, dtype=np.int64).reshape(-1, 2),
                np.asarray(self._z, dtype=np.float64).reshape(-1, 3),
                np.asarray(self._sqrt_info, dtype=np.float64).reshape(-1, 3, 3),
                np.asarray(self._kind, dtype=np.int64))

    def optimise(self, **kw) -> OptimiseResult:
        """``optimise`` over the edges in use; the poses become the result, and loop edges it
        drops stay out of later optimisations (``OptimiseResult.rejected`` holds edge indices
        of this graph)."""
        poses, ij, z, sqrt_info, kind = self.arrays()
        keep = np.ones(ij.shape[0], dtype=bool)
        keep[list(self._dropped)] = False
        idx = np.flatnonzero(keep)
        res = optimise(poses, ij[idx], z[idx], sqrt_info[idx], kind[idx], **kw)
        res.rejected = idx[res.rejected]
        self._dropped.update(int(i) for i in res.rejected)
        self.set_poses(res.poses)
        return res


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _edge_errors(x: np.ndarray, ij: np.ndarray, z: np.ndarray):
    """between(x_i, x_j) - z per edge, and the pieces of its Jacobian."""
    pi = x[ij[:, 0]]
    pj = x[ij[:, 1]]
    c = np.cos(pi[:, 2])
    s = np.sin(pi[:, 2])
    dx = pj[:, 0] - pi[:, 0]
    dy = pj[:, 1] - pi[:, 1]
    e = np.empty_like(z)
    e[:, 0] = c * dx + s * dy - z[:, 0]
    e[:, 1] = -s * dx + c * dy - z[:, 1]
    e[:, 2] = _wrap(pj[:, 2] - pi[:, 2] - z[:, 2])
    return e, c, s, dx, dy


def _sparsity(ij: np.ndarray, free: np.ndarray):
    """Where the whitened Jacobian's non-zeros go: rows, full-variable columns, which of them
    are free, and the free-variable index of every full variable."""
    m = ij.shape[0]
    rows = np.repeat(np.arange(3 * m), 6)
    block = np.empty((m, 3, 6), dtype=np.int64)
    for r in range(3):
        block[:, r, 0:3] = 3 * ij[:, 0:1] + np.arange(3)
        block[:, r, 3:6] = 3 * ij[:, 1:2] + np.arange(3)
    cols = block.reshape(-1)
    keep = free[cols]
    col_index = np.cumsum(free) - 1  # full variable -> free variable
    return rows, cols, keep, col_index


def optimise(poses, ij, z, sqrt_info, kind=None, *, loss: str = "cauchy", loss_scale: float = 3.0,
             reject_chi2: float = 16.27, max_rejections: int = 10, max_evaluations: int = 50,
             fixed=(0,), backend: str = "gtsam") -> OptimiseResult:
    """Optimise the graph (the three stages of the module doc). ``loss`` is the SciPy loss of
    the final stage (``linear``, ``huber``, ``soft_l1``, ``cauchy``, ``arctan``) over every
    whitened residual with ``loss_scale`` (standard deviations: below it an error counts in
    full); ``reject_chi2`` the squared whitened error beyond which a loop edge is dropped
    (16.27: the 99.9 % point of chi-square with 3 degrees of freedom; 0 or less: never);
    ``max_evaluations`` caps each solve; ``fixed`` the nodes held in place; ``backend`` the
    solver (``gtsam``: Levenberg-Marquardt on GTSAM's sparse Cholesky, the robust loss over each
    edge's whitened norm; ``scipy``: ``least_squares``, trust-region reflective with LSMR on the
    sparse analytic Jacobian, the loss over each residual component; see the module doc for why
    GTSAM is the default)."""
    if backend not in _BACKENDS:
        raise ValueError(f"unknown pose graph backend {backend!r}; known: {', '.join(_BACKENDS)}")
    if loss not in _LOSSES:
        raise ValueError(f"unknown robust loss {loss!r}; known: {', '.join(_LOSSES)}")
    make_solver = _BACKENDS[backend]
    t0 = time.perf_counter()
    x0 = np.array(poses, dtype=np.float64).reshape(-1, 3)
    n = x0.shape[0]
    ij = np.asarray(ij, dtype=np.int64).reshape(-1, 2)
    z = np.asarray(z, dtype=np.float64).reshape(-1, 3)
    L = np.asarray(sqrt_info, dtype=np.float64).reshape(-1, 3, 3)
    kind = np.zeros(ij.shape[0], dtype=np.int64) if kind is None else np.asarray(kind, dtype=np.int64)
    if not (z.shape[0] == ij.shape[0] == L.shape[0] == kind.shape[0]):
        raise ValueError("ij, z, sqrt_info and kind must have one row per edge")
    if ij.size and (ij.min() < 0 or ij.max() >= n):
        raise ValueError(f"an edge refers to a node outside 0..{n - 1}")
    if not (np.all(np.isfinite(x0)) and np.all(np.isfinite(z)) and np.all(np.isfinite(L))):
        raise ValueError("poses, measurements and information must be finite")
    free = np.ones(3 * n, dtype=bool)
    for f in fixed:
        if not 0 <= int(f) < n:
            raise ValueError(f"fixed node {f} is not in the graph of {n} nodes")
        free[3 * int(f):3 * int(f) + 3] = False

    active = np.ones(ij.shape[0], dtype=bool)
    cost_before = _cost(x0, ij, z, L, active)[0]
    rejected: list[int] = []
    x = x0.copy()
    solves = evaluations = 0
    if ij.size and free.any():
        solve = make_solver(ij, z, L, free)
        while True:
            x, nfev = solve(x, active, None, "linear", 1.0, max_evaluations)
            solves += 1
            evaluations += nfev
            if reject_chi2 <= 0.0 or len(rejected) >= max_rejections:
                break
            _c, r = _cost(x, ij, z, L, active)
            chi2 = np.full(ij.shape[0], -1.0)
            chi2[active] = np.sum(r * r, axis=1)
            chi2[kind != EDGE_LOOP] = -1.0
            worst = int(np.argmax(chi2))
            if chi2[worst] <= reject_chi2:
                break
            active[worst] = False
            rejected.append(worst)
        _c, r = _cost(x, ij, z, L, active)
        loop_r2 = np.sum(r * r, axis=1)[kind[active] == EDGE_LOOP]
        # every loop within the loss's quadratic zone: the robust solve would return this one
        if loss != "linear" and loop_r2.size and float(loop_r2.max()) > loss_scale * loss_scale:
            x, nfev = solve(x, active, kind == EDGE_LOOP, loss, loss_scale, max_evaluations)
            solves += 1
            evaluations += nfev
    return OptimiseResult(x, cost_before, _cost(x, ij, z, L, active)[0], np.asarray(rejected, dtype=np.int64),
                          solves, evaluations, time.perf_counter() - t0)


def _cost(x, ij, z, L, active):
    """(0.5 * sum of squared whitened residuals over the active edges, their residuals)."""
    e, *_ = _edge_errors(x, ij[active], z[active])
    r = np.einsum("mab,mb->ma", L[active], e)
    return 0.5 * float(np.sum(r * r)), r


def _solve_scipy(x, ij, z, L, robust, free, loss, loss_scale, max_evaluations):
    """One ``least_squares`` solve over the free variables; (poses, residual evaluations).
    ``robust`` (per edge, or None) selects the edges the loss applies to: SciPy applies one loss
    to every residual, so the others are scaled to stay quadratic (rho(s) = s) by a loss that
    is the given one on the selected rows and linear elsewhere."""
    from scipy.optimize import least_squares
    from scipy.sparse import csr_matrix

    rows, cols, keep, col_index = _sparsity(ij, free)
    m = ij.shape[0]
    shape = (3 * m, int(free.sum()))
    flat0 = x.reshape(-1).copy()

    def full(v):
        xx = flat0.copy()
        xx[free] = v
        return xx.reshape(-1, 3)

    def fun(v):
        e, *_ = _edge_errors(full(v), ij, z)
        return np.einsum("mab,mb->ma", L, e).reshape(-1)

    def jac(v):
        _e, c, s, dx, dy = _edge_errors(full(v), ij, z)
        J = np.zeros((m, 3, 6))  # d e / d (x_i, x_j), before whitening
        J[:, 0, 0] = -c
        J[:, 0, 1] = -s
        J[:, 0, 2] = -s * dx + c * dy
        J[:, 1, 0] = s
        J[:, 1, 1] = -c
        J[:, 1, 2] = -c * dx - s * dy
        J[:, 2, 2] = -1.0
        J[:, 0, 3] = c
        J[:, 0, 4] = s
        J[:, 1, 3] = -s
        J[:, 1, 4] = c
        J[:, 2, 5] = 1.0
        W = np.einsum("mab,mbk->mak", L, J).reshape(-1)
        return csr_matrix((W[keep], (rows[keep], col_index[cols[keep]])), shape=shape)

    loss_fn = loss
    if loss != "linear" and robust is not None:
        sel = np.repeat(np.asarray(robust, dtype=bool), 3)
        k2 = loss_scale * loss_scale

        def loss_fn(f2):  # rho and its derivatives of f^2, as least_squares takes them (unscaled)
            out = np.empty((3, f2.shape[0]))
            out[0] = f2
            out[1] = 1.0
            out[2] = 0.0
            s = f2[sel] / k2
            if loss == "huber":
                big = s > 1.0
                rho = np.where(big, 2.0 * np.sqrt(np.maximum(s, 1e-300)) - 1.0, s)
                d1 = np.where(big, 1.0 / np.sqrt(np.maximum(s, 1e-300)), 1.0)
                d2 = np.where(big, -0.5 / np.maximum(s, 1e-300) ** 1.5, 0.0)
            else:  # cauchy
                rho = np.log1p(s)
                d1 = 1.0 / (1.0 + s)
                d2 = -1.0 / (1.0 + s) ** 2
            out[0, sel] = k2 * rho
            out[1, sel] = d1
            out[2, sel] = d2 / k2
            return out

    sol = least_squares(fun, flat0[free], jac=jac, method="trf", loss=loss_fn, x_scale="jac",
                        max_nfev=max_evaluations, tr_solver="lsmr", xtol=1e-8, ftol=1e-8, gtol=1e-8)
    out = full(sol.x)
    out[:, 2] = _wrap(out[:, 2])
    return out, int(sol.nfev)


class _GtsamSolver:
    """Levenberg-Marquardt in GTSAM over one graph built once (``BetweenFactorPose2`` per edge,
    a tight prior on every node that is not free); each solve only removes the edges no longer
    active and swaps the noise model of those whose robust loss changed, so the stages of
    ``optimise`` do not pay for building the factors again."""

    def __init__(self, ij, z, L, free) -> None:
        import gtsam

        self._gtsam = gtsam
        self.ij, self.z = ij.tolist(), z.tolist()
        self.noise = [gtsam.noiseModel.Gaussian.SqrtInformation(np.ascontiguousarray(LL)) for LL in L]
        self.free = free
        self.graph = gtsam.NonlinearFactorGraph()
        self.first = 0
        self.held = np.flatnonzero(~free.reshape(-1, 3).any(axis=1))
        for _k in self.held:
            self.graph.add(gtsam.PriorFactorPose2(int(_k), gtsam.Pose2(), gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)))
            self.first += 1
        for e in range(len(self.ij)):
            self.graph.add(self._factor(e, None))
        self.active = np.ones(len(self.ij), dtype=bool)
        self.robust = np.zeros(len(self.ij), dtype=bool)
        self.loss = ("linear", 0.0)
        self._last = None  # (poses, Values) of the newest solve

    def _factor(self, e, m_est):
        g = self._gtsam
        i, j = self.ij[e]
        zz = self.z[e]
        noise = self.noise[e] if m_est is None else g.noiseModel.Robust.Create(m_est, self.noise[e])
        return g.BetweenFactorPose2(i, j, g.Pose2(zz[0], zz[1], zz[2]), noise)

    def __call__(self, x, active, robust, loss, loss_scale, max_iterations):
        """(poses, iterations) of one solve from ``x`` over the ``active`` edges, the robust
        ``loss`` on those ``robust`` selects (all when None)."""
        g = self._gtsam
        n = x.shape[0]
        for k, node in enumerate(self.held):  # the held nodes stay where x has them
            self.graph.replace(k, g.PriorFactorPose2(int(node), g.Pose2(*(float(v) for v in x[node])),
                                                     g.noiseModel.Isotropic.Sigma(3, 1e-9)))
        want = np.zeros(len(self.ij), dtype=bool) if loss == "linear" else (
            np.ones(len(self.ij), dtype=bool) if robust is None else np.asarray(robust, dtype=bool))
        m_est = None if loss == "linear" else _LOSSES[loss](loss_scale)
        if (loss, loss_scale) != self.loss:
            redo = want | self.robust  # a changed loss changes every robust factor
        else:
            redo = want != self.robust
        self.loss = (loss, loss_scale)
        for e in np.flatnonzero(self.active & ~active):
            self.graph.remove(self.first + int(e))
        for e in np.flatnonzero(active & redo):
            self.graph.replace(self.first + int(e), self._factor(int(e), m_est if want[e] else None))
        self.active = active.copy()
        self.robust = want & active
        if self._last is not None and self._last[0] is x:
            init = self._last[1]  # the previous solve's result: no second copy of it node by node
        else:
            init = g.Values()
            for k in range(n):
                init.insert(k, g.Pose2(float(x[k, 0]), float(x[k, 1]), float(x[k, 2])))
        params = g.LevenbergMarquardtParams()
        params.setMaxIterations(int(max_iterations))
        # stop once an iteration gains less than 0.1 % of the error: the poses then move by far
        # less than a cell (GTSAM's default, 1e-5, spends most iterations on nothing visible)
        params.setRelativeErrorTol(1e-3)
        opt = g.LevenbergMarquardtOptimizer(self.graph, init, params)
        res = opt.optimize()
        out = np.ascontiguousarray(g.utilities.extractPose2(res), dtype=np.float64)  # (n, 3) in key order
        if out.shape != (n, 3):
            raise RuntimeError(f"the solve returned {out.shape[0]} poses for {n} nodes")
        self._last = (out, res)
        return out, int(opt.iterations())


def _scipy_solver(ij, z, L, free):
    def solve(x, active, robust, loss, loss_scale, max_evaluations):
        sel = None if robust is None else np.asarray(robust, dtype=bool)[active]
        return _solve_scipy(x, ij[active], z[active], L[active], sel, free, loss, loss_scale, max_evaluations)
    return solve


def _gtsam_loss(name):
    def make(scale):
        import gtsam

        return getattr(gtsam.noiseModel.mEstimator, name).Create(float(scale))
    return make


_BACKENDS = {"gtsam": _GtsamSolver, "scipy": _scipy_solver}
_LOSSES = {"linear": None, "huber": _gtsam_loss("Huber"), "cauchy": _gtsam_loss("Cauchy")}


def information_from_covariance(cov, min_sigma_m: float = 1e-3, min_sigma_rad: float = 1e-4) -> np.ndarray:
    """The inverse of a 3x3 covariance, its variances floored (a match can claim more certainty
    than its cells allow: the floor is a fraction of a cell), symmetric positive definite."""
    c = np.asarray(cov, dtype=np.float64).reshape(3, 3)
    c = 0.5 * (c + c.T)
    floor = np.array([min_sigma_m ** 2, min_sigma_m ** 2, min_sigma_rad ** 2])
    w, v = np.linalg.eigh(c)
    if not np.all(np.isfinite(w)):
        return np.diag(1.0 / floor)
    c = (v * np.maximum(w, 1e-12)) @ v.T + np.diag(floor)
    return np.linalg.inv(c)


def rotate_covariance(cov, theta: float) -> np.ndarray:
    """A world-frame (x, y, theta) covariance expressed in a frame rotated by ``theta``."""
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return R @ np.asarray(cov, dtype=np.float64) @ R.T


__all__ = ["PoseGraph", "OptimiseResult", "optimise", "information_from_covariance", "rotate_covariance",
           "EDGE_ODOMETRY", "EDGE_LOOP"]
