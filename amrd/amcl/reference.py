"""Plain-numpy versions of the filter step (no numba): the benchmark's baseline and the tests'
independent check of the compiled kernels. Same model, same inputs, vectorised over particles.
"""

from __future__ import annotations

import math

import numpy as np

from .field import LikelihoodField, log_pz_of_u
from .kernels import kld_limit


def sample_motion_np(poses: np.ndarray, rot1: float, trans: float, rot2: float,
                     sd: tuple[float, float, float], noise: np.ndarray,
                     chol: np.ndarray | None = None, noise_xy: np.ndarray | None = None) -> np.ndarray:
    r1 = rot1 - sd[0] * noise[:, 0]
    t = trans - sd[1] * noise[:, 1]
    r2 = rot2 - sd[2] * noise[:, 2]
    out = np.array(poses, dtype=np.float64)
    if chol is not None and noise_xy is not None:
        e = noise_xy @ np.asarray(chol).T  # (n, 2): each particle's extra step in its own frame
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        out[:, 0] += c * e[:, 0] - s * e[:, 1]
        out[:, 1] += s * e[:, 0] + c * e[:, 1]
    out[:, 0] += t * np.cos(poses[:, 2] + r1)
    out[:, 1] += t * np.sin(poses[:, 2] + r1)
    out[:, 2] = np.mod(poses[:, 2] + r1 + r2 + np.pi, 2 * np.pi) - np.pi
    return out


def log_likelihood_np(poses: np.ndarray, ex: np.ndarray, ey: np.ndarray, field: LikelihoodField,
                      log_nonfree: float, sigma: np.ndarray | None = None) -> np.ndarray:
    """Per-particle sum of log p(z) over the beams (n x nb gather); ``sigma`` (nb, m): each beam's
    own hit sigma, the mixture evaluated on the distance table (None: the per-cell table)."""
    f = field
    dx = poses[:, 0] - f.origin_x
    dy = poses[:, 1] - f.origin_y
    gx = (f.cos_yaw * dx + f.sin_yaw * dy) * f.inv_res
    gy = (-f.sin_yaw * dx + f.cos_yaw * dy) * f.inv_res
    th = poses[:, 2]
    c = np.cos(th) * f.cos_yaw + np.sin(th) * f.sin_yaw
    s = np.sin(th) * f.cos_yaw - np.cos(th) * f.sin_yaw
    bx = gx[:, None] + (c[:, None] * ex[None, :] - s[:, None] * ey[None, :]) * f.inv_res
    by = gy[:, None] + (s[:, None] * ex[None, :] + c[:, None] * ey[None, :]) * f.inv_res
    col = np.floor(bx).astype(np.int64)
    row = np.floor(by).astype(np.int64)
    h, w = f.log_pz.shape
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    if sigma is None:
        vals = np.full(bx.shape, f.log_pz_outside, dtype=np.float64)
        vals[inside] = f.log_pz[row[inside], col[inside]]
    else:
        d = np.full(bx.shape, f.max_dist, dtype=np.float64)
        d[inside] = f.distance[row[inside], col[inside]]
        u = d / np.broadcast_to(np.asarray(sigma, dtype=np.float64)[None, :], d.shape)
        vals = log_pz_of_u(u, f.config)
    ll = vals.sum(axis=1)
    pc = np.floor(gx).astype(np.int64)
    pr = np.floor(gy).astype(np.int64)
    ok = (pr >= 0) & (pr < h) & (pc >= 0) & (pc < w)
    free = np.zeros(poses.shape[0], dtype=bool)
    free[ok] = f.free[pr[ok], pc[ok]] != 0
    ll[~free] += log_nonfree
    return ll


def weigh_np(poses: np.ndarray, weights: np.ndarray, ex: np.ndarray, ey: np.ndarray, field: LikelihoodField,
             log_nonfree: float) -> tuple[np.ndarray, float, float]:
    """(new normalised weights, log sum w p(z|x), sum of squared weights)."""
    with np.errstate(divide="ignore"):
        lw = np.log(weights) + log_likelihood_np(poses, ex, ey, field, log_nonfree)
    best = lw.max()
    e = np.exp(lw - best)
    total = e.sum()
    w = e / total
    return w, float(best + math.log(total)), float(np.sum(w * w))


def systematic_resample_np(weights: np.ndarray, m: int, u: float) -> np.ndarray:
    """Indices of m low-variance draws (binary search of the cumulative sum, O(m log n))."""
    c = np.cumsum(weights)
    c[-1] = max(c[-1], 1.0)
    return np.minimum(np.searchsorted(c, (u + np.arange(m)) / m), weights.size - 1)


def kld_count_np(poses: np.ndarray, bin_xy: float, bin_th: float, n_min: int, n_max: int,
                 kld_err: float, kld_z: float) -> int:
    n_th = max(1, int(math.ceil(2 * math.pi / bin_th)))
    ix = np.floor(poses[:, 0] / bin_xy).astype(np.int64)
    iy = np.floor(poses[:, 1] / bin_xy).astype(np.int64)
    it = np.floor((poses[:, 2] + math.pi) * (n_th / (2 * math.pi))).astype(np.int64) % n_th
    k = np.unique(np.stack([ix, iy, it], axis=1), axis=0).shape[0]
    return int(min(max(kld_limit(k, kld_err, kld_z), n_min), n_max))
