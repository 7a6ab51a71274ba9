"""Compiled kernels of the particle filter (numba, ``cache=True, nogil=True``).

Five kernels (plus small helpers they call), each run once per filter step; one helper,
``cluster_mean_cov``, is also called on its own (the statistics of any one cluster). The likelihood
field's distance transform (once or twice per map) is the shared one of ``amrd.maps.distance``.

``sample_motion``      odometry motion model (Thrun et al., Probabilistic Robotics, table 5.6)
                       applied to every particle with pre-drawn standard normals, and the
                       odometry's own covariance where it exceeds the model (a corridor).
``weigh_particles``    likelihood-field measurement update: projects the beam endpoints of every
                       particle into the precomputed log-likelihood table (or, for beams with their
                       own hit sigma, the distance table and the mixture's), multiplies the weights
                       (in the log domain, so 1000 beams cannot underflow), tempers the
                       likelihood when too few particles would survive, and normalises.
``beam_agreement``     Nav2's beam skipping (``do_beamskip``): per beam, how many particles put its
                       endpoint near an obstacle of the map; beams few particles agree on (a person
                       in front of a wall) are left out of the update.
``kld_resample``       systematic (low-variance) resampling with random-particle injection and the
                       KLD-sampling particle count, O(N) with a grid histogram kept in a hash
                       table (ROS amcl resamples with a linear search per sample, O(N^2)).
``cluster_estimate``   connected components of the occupied histogram bins, the weighted mean
                       and 3x3 covariance of the heaviest cluster (angles on the circle:
                       ``cluster_mean_cov``, which also serves any other cluster, AMCL's jump
                       rule), and each cluster's roughening spread for the next resampling.

Everything here takes arrays and returns arrays or scalars: no I/O, no Python objects.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_EMPTY = np.int64(-1)


# --------------------------------------------------------------------------------------------
# motion model
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _wrap(a):
    """Wrap to (-pi, pi] (numba has no math.fmod)."""
    w = a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))
    if w <= -math.pi:
        w += 2.0 * math.pi
    return w


@njit(cache=True, nogil=True)
def sample_motion(poses, n, rot1, trans, rot2, sd_rot1, sd_trans, sd_rot2, noise, l00, l10, l11, noise_xy):
    """Move poses[0:n] by the odometry increment (rot1, trans, rot2) with Gaussian noise.

    ``noise`` is (>= n, 3) standard normals; the standard deviations come from alpha1..alpha4
    (computed once per step by the caller, they are the same for every particle). ``l00``,
    ``l10``, ``l11``: the lower Cholesky factor of a further translation noise in each particle's
    own frame before the move (x along its heading), drawn from ``noise_xy`` ((>= n, 2) standard
    normals): the odometry's error along a direction its scan match did not constrain, beyond
    what the alphas give. All three 0: none, and ``noise_xy`` is not read.
    """
    extra = l00 != 0.0 or l10 != 0.0 or l11 != 0.0
    for i in range(n):
        r1 = rot1 - sd_rot1 * noise[i, 0]
        t = trans - sd_trans * noise[i, 1]
        r2 = rot2 - sd_rot2 * noise[i, 2]
        th = poses[i, 2]
        if extra:
            ex = l00 * noise_xy[i, 0]
            ey = l10 * noise_xy[i, 0] + l11 * noise_xy[i, 1]
            c = math.cos(th)
            s = math.sin(th)
            poses[i, 0] += c * ex - s * ey
            poses[i, 1] += s * ex + c * ey
        poses[i, 0] += t * math.cos(th + r1)
        poses[i, 1] += t * math.sin(th + r1)
        poses[i, 2] = _wrap(th + r1 + r2)


# --------------------------------------------------------------------------------------------
# measurement model
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _normalise(scratch, n, beta, weights):
    """weights = normalised exp(log w + beta * log p); returns (log sum, sum of squares)."""
    best = -np.inf
    for i in range(n):
        lw = scratch[i, 1] + beta * scratch[i, 0]
        if lw > best:
            best = lw
    total = 0.0
    for i in range(n):
        lw = scratch[i, 1] + beta * scratch[i, 0]
        e = math.exp(lw - best) if lw > -np.inf else 0.0
        weights[i] = e
        total += e
    sq = 0.0
    inv = 1.0 / total
    for i in range(n):
        weights[i] *= inv
        sq += weights[i] * weights[i]
    return best + math.log(total), sq


# Reassociation lets LLVM vectorise the per-beam sum (3x faster); no "nnan"/"ninf": the -inf of a
# zero weight must keep its meaning.
@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz", "arcp"})
def weigh_particles(poses, weights, n, ex, ey, nb, log_pz, free, ox, oy, cos_yaw, sin_yaw,
                    inv_res, log_pz_outside, log_nonfree, min_n_eff, scratch, dist, max_dist, log_pz_u, beam_scale):
    """Multiply weights[0:n] by the likelihood-field probability of the beams and normalise.

    ``ex, ey`` (nb): beam endpoints in base_link (laser mount and bearing already applied).
    ``log_pz`` (H x W float32): per-cell log p(z) of an endpoint there; endpoints off the map get
    ``log_pz_outside``. A particle whose own cell is not free (``free`` uint8) is multiplied by
    exp(log_nonfree): a robot cannot stand inside a wall or in unknown space.

    Beams with their own hit sigma: ``beam_scale`` (nb, or empty: every beam by ``log_pz``) takes
    an endpoint's distance from the surface (``dist``, H x W float32, metres; ``max_dist`` off the
    map) to an index of ``log_pz_u``, the mixture over the distance in the beam's sigmas.

    Adaptive tempering: if the weighted set would keep fewer than ``min_n_eff`` effective
    particles, the likelihood is raised to the largest power beta in [0, 1] that keeps that many
    (bisection). This only happens when the posterior is far narrower than the particle spacing
    -- the first scans of a global localization, a kidnapping -- where the full product of the
    beams would bet everything on the one particle that happens to lie closest (often in the
    wrong place). 0 disables it.

    ``scratch`` (>= n, 2) float64. Returns (log of sum_i w_i p(z | x_i) at power 1, the filter's
    estimate of the measurement likelihood for the recovery averages; sum of the squared new
    weights, so N_eff = 1 / it; beta, the power applied).
    """
    h, w = log_pz.shape
    fh = float(h)
    fw = float(w)
    bxs = np.empty(nb)  # beam endpoints in cells (base_link axes), scaled once per scan
    bys = np.empty(nb)
    for j in range(nb):
        bxs[j] = ex[j] * inv_res
        bys[j] = ey[j] * inv_res
    ranged = beam_scale.shape[0] > 0
    any_weight = False
    for i in range(n):
        wi = weights[i]
        if wi <= 0.0:
            scratch[i, 0] = 0.0
            scratch[i, 1] = -np.inf
            continue
        any_weight = True
        dx = poses[i, 0] - ox
        dy = poses[i, 1] - oy
        gx = (cos_yaw * dx + sin_yaw * dy) * inv_res  # particle in grid cells
        gy = (-sin_yaw * dx + cos_yaw * dy) * inv_res
        th = poses[i, 2]
        c = math.cos(th) * cos_yaw + math.sin(th) * sin_yaw  # heading relative to the grid
        s = math.sin(th) * cos_yaw - math.cos(th) * sin_yaw
        ll = 0.0
        col = int(math.floor(gx))
        row = int(math.floor(gy))
        if row < 0 or row >= h or col < 0 or col >= w or free[row, col] == 0:
            ll += log_nonfree
        if ranged:
            for j in range(nb):
                bx = gx + c * bxs[j] - s * bys[j]
                by = gy + s * bxs[j] + c * bys[j]
                if bx >= 0.0 and by >= 0.0 and bx < fw and by < fh:
                    ll += log_pz_u[int(dist[int(by), int(bx)] * beam_scale[j] + 0.5)]
                else:
                    ll += log_pz_u[int(max_dist * beam_scale[j] + 0.5)]
        else:
            for j in range(nb):
                bx = gx + c * bxs[j] - s * bys[j]
                by = gy + s * bxs[j] + c * bys[j]
                # compare before truncating: int() of a value in (-1, 0) would give cell 0
                if bx >= 0.0 and by >= 0.0 and bx < fw and by < fh:
                    ll += log_pz[int(by), int(bx)]
                else:
                    ll += log_pz_outside
        scratch[i, 0] = ll
        scratch[i, 1] = math.log(wi)
    if not any_weight:  # every weight was zero: nothing to learn, restart uniform
        for i in range(n):
            weights[i] = 1.0 / n
        return -np.inf, 1.0 / n, 1.0
    log_total, sq = _normalise(scratch, n, 1.0, weights)
    beta = 1.0
    if min_n_eff > 0.0 and n > min_n_eff and 1.0 / sq < min_n_eff:
        lo = 0.0
        hi = 1.0
        for _ in range(40):  # beta to 2 %: N_eff is smooth in beta, no need for more
            mid = 0.5 * (lo + hi)
            _, sq_mid = _normalise(scratch, n, mid, weights)
            if 1.0 / sq_mid >= min_n_eff:
                lo = mid
            else:
                hi = mid
            if hi - lo < 0.02 * hi:
                break
        beta = lo
        _, sq = _normalise(scratch, n, beta, weights)
    return log_total, sq, beta


@njit(cache=True, nogil=True)
def beam_agreement(poses, n, stride, ex, ey, nb, log_pz, ox, oy, cos_yaw, sin_yaw, inv_res, agree_log_pz, counts):
    """counts[j] = how many of the particles poses[0:n:stride] put beam j's endpoint (``ex, ey``
    in base_link) on a cell whose log p(z) is at least ``agree_log_pz`` (the likelihood field at
    the beam-skip distance: the endpoint is that close to a mapped obstacle). Returns the
    number of particles counted."""
    h, w = log_pz.shape
    fh = float(h)
    fw = float(w)
    for j in range(nb):
        counts[j] = 0
    m = 0
    for i in range(0, n, stride):
        m += 1
        dx = poses[i, 0] - ox
        dy = poses[i, 1] - oy
        gx = (cos_yaw * dx + sin_yaw * dy) * inv_res
        gy = (-sin_yaw * dx + cos_yaw * dy) * inv_res
        th = poses[i, 2]
        c = math.cos(th) * cos_yaw + math.sin(th) * sin_yaw
        s = math.sin(th) * cos_yaw - math.cos(th) * sin_yaw
        for j in range(nb):
            bx = gx + (c * ex[j] - s * ey[j]) * inv_res
            by = gy + (s * ex[j] + c * ey[j]) * inv_res
            if bx >= 0.0 and by >= 0.0 and bx < fw and by < fh and log_pz[int(by), int(bx)] >= agree_log_pz:
                counts[j] += 1
    return m


# --------------------------------------------------------------------------------------------
# histogram (KLD bins and clusters): open-addressing hash table of integer bin keys
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _bin_key(x, y, th, inv_bxy, inv_bth, n_th):
    ix = np.int64(math.floor(x * inv_bxy))
    iy = np.int64(math.floor(y * inv_bxy))
    it = np.int64(math.floor((th + math.pi) * inv_bth)) % n_th
    return ix, iy, it


@njit(cache=True, nogil=True)
def _pack(ix, iy, it):
    # 2^21 bins per axis: +-524 km at 0.5 m bins, far beyond any floor plan
    return ((ix + 1048576) << 42) | ((iy + 1048576) << 21) | it


@njit(cache=True, nogil=True)
def _slot(keys, key):
    """Index of key in the table, or of the empty slot where it would go."""
    mask = keys.shape[0] - 1
    # splitmix64 finaliser: every key bit reaches the low bits (the packed axes sit 21 bits apart)
    h = np.uint64(key)
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    s = np.int64(h & np.uint64(mask))
    while keys[s] != _EMPTY and keys[s] != key:
        s = (s + 1) & mask
    return s


@njit(cache=True, nogil=True)
def kld_limit(k, kld_err, z):
    """Fox (2003): particles needed so that the KL distance to the true posterior over k bins is
    below kld_err with probability quantile z (Wilson-Hilferty approximation of chi-square)."""
    if k <= 1:
        return 0
    a = 2.0 / (9.0 * (k - 1))
    b = 1.0 - a + math.sqrt(a) * z
    return int(math.ceil((k - 1) / (2.0 * kld_err) * b * b * b))


@njit(cache=True, nogil=True)
def kld_resample(poses, weights, n, n_min, n_max, u1, u2, p_random, rand_u, rand_cell, rand_jit,
                 free_idx, grid_w, res, ox, oy, cos_yaw, sin_yaw, rough, rough_sd, rough_noise,
                 inv_bxy, inv_bth, n_th, kld_err, kld_z, keys, buf, out):
    """Draw the new particle set into ``out``; returns its size.

    1. n_max low-variance (systematic) draws from weights[0:n] with offset u1, each replaced with
       probability ``p_random`` (``rand_u``) by a random pose in free space (``free_idx``: flat
       indices of the free cells of a grid ``grid_w`` wide; ``rand_cell`` picks one, ``rand_jit``
       in [0, 1)^3 gives the offset inside the cell and the heading). With ``rough`` a copied
       particle i is jittered by ``rough_sd[i] * rough_noise[j]`` (roughening, Gordon et al.
       1993: a posterior narrower than the particle spacing would otherwise collapse onto one
       particle that the motion model cannot move sideways). The draws go to ``buf`` and their
       KLD bins into the hash table ``keys`` (size a power of two >= 2 n_max, filled with -1 by
       the caller).
    2. The KLD bound for the k occupied bins gives the count m in [n_min, n_max]; m evenly spaced
       elements of ``buf`` (offset u2) form the new set, so it stays a low-variance sample.
    """
    step = 1.0 / n_max
    u = u1 * step
    c = weights[0]
    i = 0
    k = 0
    for j in range(n_max):
        target = u + j * step
        while c < target and i < n - 1:
            i += 1
            c += weights[i]
        if p_random > 0.0 and rand_u[j] < p_random:
            cell = free_idx[rand_cell[j]]
            lx = (cell % grid_w + rand_jit[j, 0]) * res
            ly = (cell // grid_w + rand_jit[j, 1]) * res
            buf[j, 0] = ox + cos_yaw * lx - sin_yaw * ly
            buf[j, 1] = oy + sin_yaw * lx + cos_yaw * ly
            buf[j, 2] = _wrap((2.0 * rand_jit[j, 2] - 1.0) * math.pi)
        elif rough:
            buf[j, 0] = poses[i, 0] + rough_sd[i, 0] * rough_noise[j, 0]
            buf[j, 1] = poses[i, 1] + rough_sd[i, 1] * rough_noise[j, 1]
            buf[j, 2] = _wrap(poses[i, 2] + rough_sd[i, 2] * rough_noise[j, 2])
        else:
            buf[j, 0] = poses[i, 0]
            buf[j, 1] = poses[i, 1]
            buf[j, 2] = poses[i, 2]
        ix, iy, it = _bin_key(buf[j, 0], buf[j, 1], buf[j, 2], inv_bxy, inv_bth, n_th)
        key = _pack(ix, iy, it)
        s = _slot(keys, key)
        if keys[s] == _EMPTY:
            keys[s] = key
            k += 1
    m = kld_limit(k, kld_err, kld_z)
    if m < n_min:
        m = n_min
    if m > n_max:
        m = n_max
    stride = n_max / m
    for j in range(m):
        src = int((j + u2) * stride)
        if src >= n_max:
            src = n_max - 1
        out[j, 0] = buf[src, 0]
        out[j, 1] = buf[src, 1]
        out[j, 2] = buf[src, 2]
    return m


# --------------------------------------------------------------------------------------------
# clusters and the estimate
# --------------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _find(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@njit(cache=True, nogil=True)
def cluster_estimate(poses, weights, n, inv_bxy, inv_bth, n_th, keys, vals, bins, label,
                     mean_out, cov_out, rough_k, rough_sd):
    """Group particles into connected histogram bins (26-neighbourhood, heading wraps) and write
    the weighted mean and covariance of the heaviest cluster. Returns (clusters, its weight).

    Also writes the roughening standard deviations ``rough_sd`` (n, 3) of every particle from the
    unweighted spread of its cluster (the particle spacing there): Gordon's K * E * m^(-1/3)
    with E = sqrt(12) * std (the extent of a uniform spread) and m the cluster's count.

    ``keys`` / ``vals``: hash table (power of two >= 2 n, keys filled with -1); ``bins`` (n, 3)
    int64 and ``label`` (n) int64 scratch.
    """
    nbins = 0
    for i in range(n):
        ix, iy, it = _bin_key(poses[i, 0], poses[i, 1], poses[i, 2], inv_bxy, inv_bth, n_th)
        key = _pack(ix, iy, it)
        s = _slot(keys, key)
        if keys[s] == _EMPTY:
            keys[s] = key
            vals[s] = nbins
            bins[nbins, 0] = ix
            bins[nbins, 1] = iy
            bins[nbins, 2] = it
            nbins += 1
        label[i] = vals[s]
    parent = np.arange(nbins)
    for b in range(nbins):
        for ddx in range(-1, 2):
            for ddy in range(-1, 2):
                for ddt in range(-1, 2):
                    if ddx == 0 and ddy == 0 and ddt == 0:
                        continue
                    key = _pack(bins[b, 0] + ddx, bins[b, 1] + ddy, (bins[b, 2] + ddt) % n_th)
                    s = _slot(keys, key)
                    if keys[s] != _EMPTY:
                        ra = _find(parent, b)
                        rb = _find(parent, vals[s])
                        if ra != rb:
                            parent[max(ra, rb)] = min(ra, rb)
    # per-root sums
    wsum = np.zeros(nbins)
    nclusters = 0
    for b in range(nbins):
        if _find(parent, b) == b:
            nclusters += 1
    cnt = np.zeros(nbins)
    mom = np.zeros((nbins, 6))  # sum x, x^2, y, y^2, cos, sin (unweighted)
    for i in range(n):
        r = _find(parent, label[i])
        label[i] = r  # from here on: the cluster root of every particle
        wi = weights[i]
        wsum[r] += wi
        cnt[r] += 1.0
        x = poses[i, 0]
        y = poses[i, 1]
        ct = math.cos(poses[i, 2])
        st = math.sin(poses[i, 2])
        mom[r, 0] += x
        mom[r, 1] += x * x
        mom[r, 2] += y
        mom[r, 3] += y * y
        mom[r, 4] += ct
        mom[r, 5] += st
    best = 0
    for b in range(nbins):
        if wsum[b] > wsum[best]:
            best = b
    if rough_k > 0.0:
        for b in range(nbins):
            if cnt[b] > 0.0:
                m = cnt[b]
                sdx = math.sqrt(max(0.0, mom[b, 1] / m - (mom[b, 0] / m) ** 2))
                sdy = math.sqrt(max(0.0, mom[b, 3] / m - (mom[b, 2] / m) ** 2))
                rr = min(1.0, math.hypot(mom[b, 4], mom[b, 5]) / m)
                sdt = math.sqrt(-2.0 * math.log(rr)) if rr > 1e-12 else math.pi
                f = rough_k * math.sqrt(12.0) * m ** (-1.0 / 3.0)
                mom[b, 0] = f * sdx
                mom[b, 2] = f * sdy
                mom[b, 4] = f * min(sdt, math.pi)
        for i in range(n):
            r = label[i]
            rough_sd[i, 0] = mom[r, 0]
            rough_sd[i, 1] = mom[r, 2]
            rough_sd[i, 2] = mom[r, 4]
    return nclusters, cluster_mean_cov(poses, weights, n, label, best, mean_out, cov_out)


@njit(cache=True, nogil=True)
def cluster_mean_cov(poses, weights, n, label, cluster, mean_out, cov_out):
    """The weighted mean (heading: the direction of the summed unit vectors) and the 3x3
    covariance (heading deviations wrapped) of the particles whose ``label`` is ``cluster``,
    written to ``mean_out`` and ``cov_out``. Returns the cluster's weight. Weights sum to 1 after
    every measurement update; a cluster whose weights sum to 0 (never produced by
    weigh_particles) counts its particles equally instead of dividing by zero, and returns 0."""
    wt = 0.0
    cnt = 0.0
    sx = sy = sc = ss = 0.0  # sums of w x, w y, w cos, w sin
    ux = uy = uc = us = 0.0  # the same, unweighted
    for i in range(n):
        if label[i] == cluster:
            wi = weights[i]
            x = poses[i, 0]
            y = poses[i, 1]
            ct = math.cos(poses[i, 2])
            st = math.sin(poses[i, 2])
            wt += wi
            cnt += 1.0
            sx += wi * x
            sy += wi * y
            sc += wi * ct
            ss += wi * st
            ux += x
            uy += y
            uc += ct
            us += st
    uniform = wt <= 0.0
    if uniform:
        wt = cnt
        mx = ux / wt
        my = uy / wt
        mt = math.atan2(us, uc)
    else:
        mx = sx / wt
        my = sy / wt
        mt = math.atan2(ss, sc)
    mean_out[0] = mx
    mean_out[1] = my
    mean_out[2] = mt
    for a in range(3):
        for b in range(3):
            cov_out[a, b] = 0.0
    d = np.empty(3)
    for i in range(n):
        if label[i] == cluster:
            wi = (1.0 if uniform else weights[i]) / wt
            d[0] = poses[i, 0] - mx
            d[1] = poses[i, 1] - my
            d[2] = _wrap(poses[i, 2] - mt)
            for a in range(3):
                for b in range(3):
                    cov_out[a, b] += wi * d[a] * d[b]
    return 0.0 if uniform else wt
