"""The compiled kernels of the capsule formats. ``reference.py`` holds the vectorised numpy
decoder (tested against §14 and the real recording); these kernels do the same integer
arithmetic sample by sample, because a capsule per read is the common case and numpy's per-call
overhead would dominate (bench/bench_rplidar.py); the tests hold the two equal."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _vbs_encode1(v):
    if v >= 16384:
        return min(3328 + ((v - 16384) >> 4), 4095)
    if v >= 4096:
        return 1792 + ((v - 4096) >> 3)
    if v >= 2048:
        return 1280 + ((v - 2048) >> 2)
    if v >= 512:
        return 512 + ((v - 512) >> 1)
    return v


@njit(cache=True, nogil=True)
def _predict1(target, base, lvl):
    """(10-bit predictor, the distance it decodes to) for target relative to base at scale lvl."""
    step = np.int64(1) << lvl
    p = (target - base + (step >> 1)) // step  # nearest step (floor division, as numpy's)
    if target <= 0 or p < -511 or p > 510:
        return np.int64(511), np.int64(0)
    dec = base + p * step
    if dec <= 0:
        return np.int64(511), np.int64(0)
    return p, dec


@njit(cache=True, nogil=True)
def _encode_ultra_kernel(d, next_first_mm, cabins, decoded):
    for j in range(32):
        major = _vbs_encode1(d[3 * j])
        major2 = _vbs_encode1(d[3 * j + 3]) if j < 31 else _vbs_encode1(next_first_mm)
        m1, l1 = _vbs_decode1(major)
        m2, l2 = _vbs_decode1(major2)
        b1, lb1 = m1, l1
        if m1 == 0 and m2 != 0:
            b1, lb1 = m2, l2
        p1, dec1 = _predict1(d[3 * j + 1], b1, lb1)
        p2, dec2 = _predict1(d[3 * j + 2], m2, l2)
        cabins[j] = major | ((p1 & 0x3FF) << 12) | ((p2 & 0x3FF) << 22)
        decoded[3 * j] = m1
        decoded[3 * j + 1] = dec1
        decoded[3 * j + 2] = dec2


@njit(cache=True, nogil=True)
def _vbs_decode1(s):
    if s >= 3328:
        return 16384 + ((s - 3328) << 4), 4
    if s >= 1792:
        return 4096 + ((s - 1792) << 3), 3
    if s >= 1280:
        return 2048 + ((s - 1280) << 2), 2
    if s >= 512:
        return 512 + ((s - 512) << 1), 1
    return s, 0


@njit(cache=True, nogil=True)
def _ultra_offset1(dq2):
    off = 8578  # int(7.5 deg in rad * 65536)
    if dq2 >= 200:
        k2 = 98361 // dq2
        off = 9150 - (k2 << 6) - (k2 * k2 * k2) // 98304
    return np.int64((off * 180) / 3.14159265)  # C cast: truncation toward zero


@njit(cache=True, nogil=True)
def _emit(i, raw, inc, comp, dq2, angle_out, dist_out, sync_out):
    full16 = 360 << 16
    full6 = 360 << 6
    sync_out[i] = ((raw + inc) % full16) < inc
    a = (raw - comp) >> 10
    if a < 0:
        a += full6
    if a >= full6:
        a -= full6
    angle_out[i] = a
    dist_out[i] = dq2 if dq2 > 0 else 0


@njit(cache=True, nogil=True)
def _capsule_pairs_kernel(fmt, rows, pair_prev, pair_next, angle_out, dist_out, sync_out):
    """Decode rows[pair_prev[k]] using its successor rows[pair_next[k]] (§6-§10)."""
    for k in range(pair_prev.shape[0]):
        P = rows[pair_prev[k]]
        C = rows[pair_next[k]]
        p8 = ((np.int64(P[2]) | (np.int64(P[3]) << 8)) & 0x7FFF) << 2
        c8 = ((np.int64(C[2]) | (np.int64(C[3]) << 8)) & 0x7FFF) << 2
        diff = c8 - p8
        if p8 > c8:
            diff += 360 << 8
        raw = p8 << 8
        if fmt == 0x82:
            inc = diff << 3
            base = k * 32
            for j in range(16):
                o = 4 + 5 * j
                w1 = np.int64(P[o]) | (np.int64(P[o + 1]) << 8)
                w2 = np.int64(P[o + 2]) | (np.int64(P[o + 3]) << 8)
                b4 = np.int64(P[o + 4])
                t1 = ((w1 & 3) << 4) | (b4 & 0xF)
                t2 = ((w2 & 3) << 4) | (b4 >> 4)
                _emit(base + 2 * j, raw, inc, t1 << 13, (w1 >> 2) << 2, angle_out, dist_out, sync_out)
                raw += inc
                _emit(base + 2 * j + 1, raw, inc, t2 << 13, (w2 >> 2) << 2, angle_out, dist_out, sync_out)
                raw += inc
        elif fmt == 0x85:
            inc = (diff << 8) // 40
            base = k * 40
            for j in range(40):
                d = np.int64(P[4 + 2 * j]) | (np.int64(P[5 + 2 * j]) << 8)
                _emit(base + j, raw, inc, 0, d << 2, angle_out, dist_out, sync_out)
                raw += inc
        else:
            inc = (diff << 3) // 3
            base = k * 96
            for j in range(32):
                o = 4 + 4 * j
                c = np.int64(P[o]) | (np.int64(P[o + 1]) << 8) | (np.int64(P[o + 2]) << 16) | (np.int64(P[o + 3]) << 24)
                if j < 31:
                    major2 = np.int64(P[o + 4]) | ((np.int64(P[o + 5]) & 0xF) << 8)
                else:
                    major2 = np.int64(C[4]) | ((np.int64(C[5]) & 0xF) << 8)
                p1 = (c >> 12) & 0x3FF
                if p1 >= 512:
                    p1 -= 1024
                p2 = (c >> 22) & 0x3FF
                if p2 >= 512:
                    p2 -= 1024
                m1, l1 = _vbs_decode1(c & 0xFFF)
                m2, l2 = _vbs_decode1(major2)
                b1, lb1 = m1, l1
                if m1 == 0 and m2 != 0:
                    b1, lb1 = m2, l2
                d0 = m1
                d1 = 0 if (p1 == 511 or p1 == -512) else b1 + (p1 << lb1) if p1 >= 0 else b1 - ((-p1) << lb1)
                d2 = 0 if (p2 == 511 or p2 == -512) else m2 + (p2 << l2) if p2 >= 0 else m2 - ((-p2) << l2)
                for q, d in enumerate((d0, d1, d2)):
                    dq2 = d << 2 if d >= 0 else -((-d) << 2)
                    _emit(base + 3 * j + q, raw, inc, _ultra_offset1(dq2), dq2, angle_out, dist_out, sync_out)
                    raw += inc


@njit(cache=True, nogil=True)
def _ultra_offsets_kernel(dq2, out):
    for i in range(dq2.shape[0]):
        out[i] = _ultra_offset1(dq2[i])
