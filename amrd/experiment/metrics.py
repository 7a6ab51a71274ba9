"""The figures of the seed's final test (§6.2, §6.3), computed from recorded arrays.

Pure numerics: arrays in, numbers and arrays out; no I/O, no bus.

Path distances. The seed's RMSE between two paths (Table 6.2) took "as error the euclidean
distance between the closest collected points in the two paths": the real path was measured by
hand only at the points closest to the ideal path points, and the AMCL "key points" were the AMCL
poses closest to the ideal path points. The error was therefore sampled at the ideal path's
points (about one every 0.25 m), between two *discrete* sets of collected points.

We record every path densely (truth at 20 Hz, every AMCL pose), so we define the distance of
path A to path B as, for each point of A, the distance to the closest point of the polyline B
(segments, not just vertices), and

    RMSE(A, B) = sqrt(mean_i d(a_i, B)^2)

over the points a_i of A *resampled at a fixed arc-length spacing*. The resampling makes the
mean a mean over the path's length, not over time: a robot that stands or turns in place would
otherwise pile samples on one spot and weigh it by the time spent there, which the seed's
hand-measured points never did. Measuring against the polyline (rather than its vertices)
removes the quantisation of the seed's method: with vertices 0.25 m apart, a point lying exactly
on the path between two vertices would count up to 0.125 m of error; each point's distance to
the polyline is never larger than its distance to the closest vertex. ``keypoint_errors`` reproduces
the seed's own procedure (closest collected point to each ideal point, then the three pairwise
distances) for Fig. 6.11 and as a cross-check.

The order matters: "measured - ideal" is the measured path's distance to the ideal polyline,
"measured - AMCL" and "AMCL - ideal" take the AMCL poses as A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: chi-square quantile with 2 degrees of freedom for 95 % (the seed's error ellipses, §6.3)
CHI2_2DOF_95 = 5.991464547107979


class MetricsError(ValueError):
    """Bad input to a metric: says which argument and what was wrong."""


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------
def _points(name: str, a, min_len: int = 1) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise MetricsError(f"{name}: expected an N x 2 array of (x, y), got shape {arr.shape}")
    if len(arr) < min_len:
        raise MetricsError(f"{name}: needs at least {min_len} point(s), got {len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise MetricsError(f"{name}: contains NaN or infinite coordinates")
    return arr


def _stamps(name: str, t, n: int | None = None) -> np.ndarray:
    arr = np.asarray(t, dtype=np.float64)
    if arr.ndim != 1:
        raise MetricsError(f"{name}: expected a 1-D array of stamps, got shape {arr.shape}")
    if n is not None and len(arr) != n:
        raise MetricsError(f"{name}: {len(arr)} stamps for {n} samples")
    if not np.all(np.isfinite(arr)):
        raise MetricsError(f"{name}: contains NaN or infinite stamps")
    if len(arr) > 1 and np.any(np.diff(arr) < 0):
        raise MetricsError(f"{name}: stamps must be non-decreasing")
    return arr


# --------------------------------------------------------------------------------------------
# paths
# --------------------------------------------------------------------------------------------
def path_length(points) -> float:
    """Sum of the segment lengths of a polyline (m); 0 for a single point."""
    p = _points("points", points)
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T))) if len(p) > 1 else 0.0


def resample_polyline(points, spacing_m: float) -> np.ndarray:
    """Points along the polyline every ``spacing_m`` of arc length, both ends included.

    Repeated points (a robot standing still) collapse; a single point is returned as is.
    """
    if not (spacing_m > 0 and math.isfinite(spacing_m)):
        raise MetricsError(f"spacing_m: must be a finite number > 0, got {spacing_m!r}")
    p = _points("points", points)
    seg = np.hypot(*np.diff(p, axis=0).T) if len(p) > 1 else np.zeros(0)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    if total <= 0.0:
        return p[:1].copy()
    n = int(math.floor(total / spacing_m))
    targets = np.arange(n + 1) * spacing_m
    if total - targets[-1] > 1e-9:
        targets = np.append(targets, total)
    # np.interp needs strictly increasing abscissae: drop zero-length segments
    keep = np.concatenate([[True], seg > 0])
    return np.column_stack([np.interp(targets, s[keep], p[keep, 0]), np.interp(targets, s[keep], p[keep, 1])])


def point_to_polyline_distances(points, polyline, chunk: int = 4096) -> np.ndarray:
    """For each point, the distance to the closest point of the polyline (its segments)."""
    a = _points("points", points)
    b = _points("polyline", polyline)
    if len(b) == 1:
        return np.hypot(a[:, 0] - b[0, 0], a[:, 1] - b[0, 1])
    p0 = b[:-1]
    d = b[1:] - p0
    dd = np.einsum("ij,ij->i", d, d)
    dd_safe = np.where(dd > 0, dd, 1.0)
    out = np.empty(len(a))
    for i in range(0, len(a), chunk):
        q = a[i : i + chunk, None, :] - p0[None, :, :]           # (n, m, 2)
        t = np.clip(np.einsum("nmk,mk->nm", q, d) / dd_safe, 0.0, 1.0)
        t = np.where(dd > 0, t, 0.0)
        r = q - t[..., None] * d[None, :, :]
        out[i : i + chunk] = np.sqrt(np.min(np.einsum("nmk,nmk->nm", r, r), axis=1))
    return out


def path_rmse(path_a, path_b, spacing_m: float = 0.05) -> float:
    """RMSE of path A's distance to polyline B, A resampled every ``spacing_m`` (see module doc)."""
    a = resample_polyline(path_a, spacing_m)
    d = point_to_polyline_distances(a, path_b)
    return float(np.sqrt(np.mean(d * d)))


def closest_point_indices(reference, points) -> np.ndarray:
    """For each reference point, the index of the closest of ``points`` (Euclidean)."""
    r = _points("reference", reference)
    p = _points("points", points)
    d2 = (r[:, None, 0] - p[None, :, 0]) ** 2 + (r[:, None, 1] - p[None, :, 1]) ** 2
    return np.argmin(d2, axis=1)


@dataclass(frozen=True)
class KeypointErrors:
    """The seed's Fig. 6.11: at each ideal path point, the closest measured and AMCL points."""

    ideal: np.ndarray           # K x 2, the ideal path points
    measured: np.ndarray        # K x 2, closest measured point to each
    amcl: np.ndarray            # K x 2, closest AMCL point to each
    amcl_index: np.ndarray      # K, index into the AMCL poses (for their ellipses)
    measured_ideal: np.ndarray  # K distances (m)
    measured_amcl: np.ndarray
    amcl_ideal: np.ndarray

    def rmse(self) -> dict[str, float]:
        return {k: float(np.sqrt(np.mean(getattr(self, k) ** 2))) for k in ("measured_ideal", "measured_amcl", "amcl_ideal")}


def keypoint_errors(ideal, measured, amcl) -> KeypointErrors:
    """The seed's procedure, literally: closest collected points to each ideal point (§6.3)."""
    i = _points("ideal", ideal)
    m = _points("measured", measured)
    a = _points("amcl", amcl)
    mi = closest_point_indices(i, m)
    ai = closest_point_indices(i, a)
    mp, ap = m[mi], a[ai]
    return KeypointErrors(
        ideal=i, measured=mp, amcl=ap, amcl_index=ai,
        measured_ideal=np.hypot(*(mp - i).T), measured_amcl=np.hypot(*(mp - ap).T), amcl_ideal=np.hypot(*(ap - i).T),
    )


# --------------------------------------------------------------------------------------------
# time, localization
# --------------------------------------------------------------------------------------------
def travel_time(stamps, dc_right, dc_left, enabled=None, eps_pct: float = 1e-6) -> float:
    """The seed's travel time (§6.2): from the first non-zero duty cycle sent to the last one.

    A command counts as non-zero when either wheel's |DC| exceeds ``eps_pct`` and (if given) it
    is enabled. NaN when no non-zero command was sent.
    """
    t = _stamps("stamps", stamps)
    r = np.asarray(dc_right, dtype=np.float64)
    l = np.asarray(dc_left, dtype=np.float64)
    if r.shape != t.shape or l.shape != t.shape:
        raise MetricsError(f"dc_right/dc_left: expected {t.shape[0]} values each, got {r.shape} and {l.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(l))):
        raise MetricsError("dc_right/dc_left: contain NaN or infinite duty cycles")
    moving = (np.abs(r) > eps_pct) | (np.abs(l) > eps_pct)
    if enabled is not None:
        en = np.asarray(enabled, dtype=bool)
        if en.shape != t.shape:
            raise MetricsError(f"enabled: expected {t.shape[0]} flags, got {en.shape}")
        moving &= en
    idx = np.flatnonzero(moving)
    if len(idx) == 0:
        return float("nan")
    return float(t[idx[-1]] - t[idx[0]])


def interpolate_positions(t_query, t_ref, xy_ref) -> tuple[np.ndarray, np.ndarray]:
    """Reference positions linearly interpolated at ``t_query``.

    Returns (xy, valid): ``valid`` is False for query stamps outside the reference span, whose
    rows are NaN (no extrapolation: the truth must bracket the stamp).
    """
    tq = _stamps("t_query", t_query)
    xy = _points("xy_ref", xy_ref)
    tr = _stamps("t_ref", t_ref, len(xy))
    out = np.full((len(tq), 2), np.nan)
    valid = (tq >= tr[0]) & (tq <= tr[-1])
    if np.any(valid):
        out[valid, 0] = np.interp(tq[valid], tr, xy[:, 0])
        out[valid, 1] = np.interp(tq[valid], tr, xy[:, 1])
    return out, valid


def localization_errors(t_est, xy_est, t_truth, xy_truth) -> np.ndarray:
    """Euclidean error of each estimate against the truth at the same stamp (NaN outside it)."""
    e = _points("xy_est", xy_est)
    _stamps("t_est", t_est, len(e))
    truth, valid = interpolate_positions(t_est, t_truth, xy_truth)
    err = np.full(len(e), np.nan)
    err[valid] = np.hypot(*(e[valid] - truth[valid]).T)
    return err


def mean_localization_error(t_est, xy_est, t_truth, xy_truth) -> float:
    """Mean of ``localization_errors`` over the stamps the truth brackets (NaN if none)."""
    err = localization_errors(t_est, xy_est, t_truth, xy_truth)
    err = err[np.isfinite(err)]
    return float(np.mean(err)) if len(err) else float("nan")


# --------------------------------------------------------------------------------------------
# covariance ellipses
# --------------------------------------------------------------------------------------------
def _cov2(name: str, cov) -> np.ndarray:
    c = np.asarray(cov, dtype=np.float64)
    if c.ndim == 2:
        c = c[None]
    if c.ndim != 3 or c.shape[1] < 2 or c.shape[2] < 2 or c.shape[1] != c.shape[2]:
        raise MetricsError(f"{name}: expected square covariance matrices (2x2 or 3x3), got shape {np.shape(cov)}")
    c = c[:, :2, :2]
    if not np.all(np.isfinite(c)):
        raise MetricsError(f"{name}: contains NaN or infinite entries")
    if not np.allclose(c, np.transpose(c, (0, 2, 1)), rtol=1e-6, atol=1e-12):
        raise MetricsError(f"{name}: covariance is not symmetric")
    return c


def covariance_ellipses(cov, chi2: float = CHI2_2DOF_95) -> np.ndarray:
    """Semi-axes and orientation of the confidence ellipses of the x-y covariance blocks.

    Returns N x 3 rows (semi_major_m, semi_minor_m, angle_rad): the ellipse {e : e' S^-1 e <=
    chi2}; with chi2 = 5.991 it holds the true position with 95 % probability (2 dof).
    """
    c = _cov2("cov", cov)
    w, v = np.linalg.eigh(c)  # ascending eigenvalues
    if np.any(w < -1e-9 * np.maximum(1.0, np.abs(w).max(axis=1, keepdims=True))):
        raise MetricsError("cov: covariance is not positive semi-definite")
    w = np.clip(w, 0.0, None)
    major = v[:, :, 1]
    angle = np.arctan2(major[:, 1], major[:, 0])
    return np.column_stack([np.sqrt(chi2 * w[:, 1]), np.sqrt(chi2 * w[:, 0]), angle])


def inside_ellipses(errors_xy, cov, chi2: float = CHI2_2DOF_95) -> np.ndarray:
    """Whether each error vector lies in its confidence ellipse (Mahalanobis^2 <= chi2).

    A degenerate (singular) covariance only contains errors with no component along its null
    direction.
    """
    e = _points("errors_xy", errors_xy)
    c = _cov2("cov", cov)
    if len(c) != len(e):
        raise MetricsError(f"cov: {len(c)} matrices for {len(e)} errors")
    w, v = np.linalg.eigh(c)
    proj = np.einsum("nij,ni->nj", v, e)  # error in each eigenbasis
    tiny = 1e-12 * np.maximum(1.0, np.abs(w).max(axis=1, keepdims=True))
    degenerate = w <= tiny
    m2 = np.where(degenerate, 0.0, proj**2 / np.where(degenerate, 1.0, w)).sum(axis=1)
    off_null = np.any(degenerate & (np.abs(proj) > 1e-9), axis=1)
    return (m2 <= chi2) & ~off_null


def share_inside_ellipses(t_est, xy_est, cov, t_truth, xy_truth, chi2: float = CHI2_2DOF_95) -> float:
    """Share of estimates whose truth (same stamp) lies inside their 95 % ellipse (NaN if none)."""
    e = _points("xy_est", xy_est)
    truth, valid = interpolate_positions(t_est, t_truth, xy_truth)
    c = _cov2("cov", cov)
    if len(c) != len(e):
        raise MetricsError(f"cov: {len(c)} matrices for {len(e)} estimates")
    if not np.any(valid):
        return float("nan")
    inside = inside_ellipses(truth[valid] - e[valid], c[valid], chi2)
    return float(np.mean(inside))


# --------------------------------------------------------------------------------------------
# mapping
# --------------------------------------------------------------------------------------------
def _dilate8(mask: np.ndarray) -> np.ndarray:
    """Binary dilation by one cell, 8-connected (Chebyshev distance <= 1)."""
    h, w = mask.shape
    padded = np.zeros((h + 2, w + 2), dtype=bool)
    padded[1:-1, 1:-1] = mask
    out = np.zeros_like(mask)
    for dr in (0, 1, 2):
        for dc in (0, 1, 2):
            out |= padded[dr : dr + h, dc : dc + w]
    return out


def visible_occupied(occupied: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Occupied cells with a free 8-neighbour: the surfaces a range sensor can hit.

    The inside of a solid obstacle (the seed room's central block) and the back of a wall are
    occupied in the true map but no LiDAR can ever see them, so no built map can contain them.
    """
    return occupied & _dilate8(free)


@dataclass(frozen=True)
class MapMatch:
    recall: float          # share of true (visible) occupied cells with a built one within 1 cell
    precision: float       # share of built occupied cells with a true occupied one (any) within 1 cell
    true_cells: int
    built_cells: int


def map_match(true_data, true_resolution: float, true_origin, built_data, built_resolution: float,
              built_origin, start_pose=(0.0, 0.0, 0.0), occupied_threshold: int = 65,
              free_threshold: int = 25, tolerance_cells: int = 1, true_mask=None) -> MapMatch:
    """The mapping metric (§4.1): how well a built map reproduces the true one.

    Grids follow ``amrd.maps.grid`` (row 0 at the origin, int8 -1 unknown / 0..100). The built
    map's frame is the mapping start pose (hector's map frame, seed §4.1), so a built-frame point
    p is ``start_pose ⊕ p`` in the true map's frame. Each built occupied cell is sampled at 3 x 3
    points inside it (so a rotated alignment leaves no holes) and marked in the true grid; the
    marks are dilated by ``tolerance_cells`` (8-connected) and the true visible occupied cells
    (``visible_occupied``) found inside count as matched. Precision is the converse, against the
    true occupied cells dilated the same way, so a map that marks everything cannot score.
    ``true_mask``: a bool grid of the true map's shape; when given, recall counts only the true
    occupied cells inside it (e.g. those the laser could have seen from the route driven).
    """
    td = np.asarray(true_data)
    bd = np.asarray(built_data)
    for name, d in (("true_data", td), ("built_data", bd)):
        if d.ndim != 2 or d.size == 0:
            raise MetricsError(f"{name}: expected a non-empty 2-D grid, got shape {d.shape}")
    for name, r in (("true_resolution", true_resolution), ("built_resolution", built_resolution)):
        if not (r > 0 and math.isfinite(r)):
            raise MetricsError(f"{name}: must be a finite number > 0, got {r!r}")
    if tolerance_cells < 0:
        raise MetricsError(f"tolerance_cells: must be >= 0, got {tolerance_cells}")
    tox, toy, tyaw = (float(v) for v in true_origin)
    box, boy, byaw = (float(v) for v in built_origin)
    sx, sy, sth = (float(v) for v in start_pose)

    true_all = td >= occupied_threshold
    true_occ = visible_occupied(true_all, (td >= 0) & (td < free_threshold))
    if true_mask is not None:
        mask = np.asarray(true_mask)
        if mask.shape != td.shape or mask.dtype != bool:
            raise MetricsError(f"true_mask: expected a bool grid of shape {td.shape}, got {mask.dtype} {mask.shape}")
        true_occ = true_occ & mask
    rows, cols = np.nonzero(bd >= occupied_threshold)
    built_cells = int(len(rows))
    h, w = td.shape
    marks = np.zeros((h, w), dtype=bool)
    if built_cells:
        sub = (np.arange(3) + 0.5) / 3.0
        fr = np.broadcast_to(rows[:, None, None] + sub[None, :, None], (built_cells, 3, 3)).ravel()
        fc = np.broadcast_to(cols[:, None, None] + sub[None, None, :], (built_cells, 3, 3)).ravel()
        # built grid -> built frame
        lx, ly = fc * built_resolution, fr * built_resolution
        cb, sb = math.cos(byaw), math.sin(byaw)
        bx = box + cb * lx - sb * ly
        by = boy + sb * lx + cb * ly
        # built frame -> true frame (the start pose)
        cs, ss = math.cos(sth), math.sin(sth)
        x = sx + cs * bx - ss * by
        y = sy + ss * bx + cs * by
        # true frame -> true grid
        dx, dy = x - tox, y - toy
        ct, st = math.cos(tyaw), math.sin(tyaw)
        tr = np.floor((-st * dx + ct * dy) / true_resolution).astype(np.int64)
        tc = np.floor((ct * dx + st * dy) / true_resolution).astype(np.int64)
        ok = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
        marks[tr[ok], tc[ok]] = True
        # per built cell: did any of its samples land next to a true occupied cell?
        near_true = true_all.copy()
        for _ in range(tolerance_cells):
            near_true = _dilate8(near_true)
        hit = np.zeros(len(tr), dtype=bool)
        hit[ok] = near_true[tr[ok], tc[ok]]
        precision = float(np.mean(hit.reshape(built_cells, 9).any(axis=1)))
    else:
        precision = float("nan")
    near_built = marks
    for _ in range(tolerance_cells):
        near_built = _dilate8(near_built)
    n_true = int(true_occ.sum())
    recall = float(np.sum(true_occ & near_built) / n_true) if n_true else float("nan")
    return MapMatch(recall=recall, precision=precision, true_cells=n_true, built_cells=built_cells)
