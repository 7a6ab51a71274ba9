"""The vectorised numpy decoder of the capsule formats (§6-§10), written as the protocol document
reads: the reference the compiled kernels (``kernels.py``) are tested against, bit for bit. Not
used on the streaming path."""

from __future__ import annotations

import numpy as np

from .capsules import capsule_raw_angles_q16
from .constants import ANGLE_FULL_Q6, ANGLE_FULL_Q16, RPLidarProtocolError
from .measurements import Measurements


def _start_q6(packet: np.ndarray) -> np.ndarray:
    """start_angle_q6 of packets (rows), without the S bit."""
    return (packet[:, 2].astype(np.int64) | (packet[:, 3].astype(np.int64) << 8)) & 0x7FFF



def _sync_flags(raw_q16: np.ndarray, inc_q16: np.ndarray) -> np.ndarray:
    """Revolution start: the last sample whose raw angle lies in [360 - inc, 360) (§10)."""
    inc = inc_q16[:, None]
    return ((raw_q16 + inc) % ANGLE_FULL_Q16) < inc


def _finish_angles(raw_q16: np.ndarray, comp_q16: np.ndarray) -> np.ndarray:
    a = (raw_q16 - comp_q16) >> 10  # arithmetic shift floors, as in the SDK
    a = np.where(a < 0, a + ANGLE_FULL_Q6, a)
    a = np.where(a >= ANGLE_FULL_Q6, a - ANGLE_FULL_Q6, a)
    return a


def decode_legacy_pairs(prev: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    """Decode capsules ``prev`` (K x 84) given the start angle of each one's successor."""
    K = prev.shape[0]
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 32)
    cab = prev[:, 4:].reshape(K, 16, 5).astype(np.int64)
    w1 = cab[:, :, 0] | (cab[:, :, 1] << 8)
    w2 = cab[:, :, 2] | (cab[:, :, 3] << 8)
    dist = np.empty((K, 32), dtype=np.int64)
    dth = np.empty((K, 32), dtype=np.int64)
    dist[:, 0::2], dist[:, 1::2] = w1 >> 2, w2 >> 2
    dth[:, 0::2] = ((w1 & 3) << 4) | (cab[:, :, 4] & 0xF)
    dth[:, 1::2] = ((w2 & 3) << 4) | (cab[:, :, 4] >> 4)
    angle = _finish_angles(raw, dth << 13)  # dtheta is unsigned and subtracted (§6)
    sync = _sync_flags(raw, inc)
    d = dist.reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), (d << 2).astype(np.int32),
                        np.where(d != 0, 188, 0).astype(np.uint8), sync.reshape(-1))


def decode_dense_pairs(prev: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    K = prev.shape[0]
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 40)
    body = prev[:, 4:].astype(np.int64)
    dist = body[:, 0::2] | (body[:, 1::2] << 8)
    angle = _finish_angles(raw, np.zeros_like(raw))
    sync = _sync_flags(raw, inc)
    d = dist.reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), (d << 2).astype(np.int32),
                        np.where(d != 0, 188, 0).astype(np.uint8), sync.reshape(K * 40))


_VBS_SCALED = np.array([3328, 1792, 1280, 512, 0], dtype=np.int64)


_VBS_TARGET = np.array([16384, 4096, 2048, 512, 0], dtype=np.int64)


_VBS_LEVEL = np.array([4, 3, 2, 1, 0], dtype=np.int64)


def varbitscale_decode(scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """12-bit major -> (mm, scale level) (§8.1)."""
    s = np.asarray(scaled, dtype=np.int64)
    if s.size and (s.min() < 0 or s.max() > 4095):
        raise RPLidarProtocolError("varbitscale value must be 0..4095")
    idx = np.searchsorted(-_VBS_SCALED, -s, side="left")  # first table row with scaled_base <= s
    lvl = _VBS_LEVEL[idx]
    return _VBS_TARGET[idx] + ((s - _VBS_SCALED[idx]) << lvl), lvl


def varbitscale_encode(mm: np.ndarray) -> np.ndarray:
    """mm -> 12-bit major, truncating the step, capped at 4095 (§8.1)."""
    v = np.asarray(mm, dtype=np.int64)
    if v.size and v.min() < 0:
        raise RPLidarProtocolError("varbitscale distance must be >= 0")
    idx = np.searchsorted(-_VBS_TARGET, -v, side="left")
    lvl = _VBS_LEVEL[idx]
    return np.minimum(_VBS_SCALED[idx] + ((v - _VBS_TARGET[idx]) >> lvl), 4095)


_ULTRA_OFFSET_NEAR_Q16 = int(7.5 * 3.1415926535 * (1 << 16) / 180.0)  # 8578


_ULTRA_OFFSET_BASE_Q16 = int(8 * 3.1415926535 * (1 << 16) / 180)  # 9150


def ultra_angle_offset_q16(dist_q2: np.ndarray) -> np.ndarray:
    """Optical-model angle offset in degrees x 65536, subtracted from the raw angle (§8.3)."""
    d = np.asarray(dist_q2, dtype=np.int64)
    far = d >= 200
    k2 = np.where(far, 98361 // np.where(far, d, 1), 0)
    off_rad = np.where(far, _ULTRA_OFFSET_BASE_Q16 - (k2 << 6) - (k2 * k2 * k2) // 98304, _ULTRA_OFFSET_NEAR_Q16)
    # C: (int)(offset * 180 / 3.14159265) -- integer multiply, double divide, truncation toward 0
    return np.trunc((off_rad * 180) / 3.14159265).astype(np.int64)


def ultra_angle_offset_deg(dist_mm: np.ndarray) -> np.ndarray:
    """The same offset in degrees for a distance in (integer) millimetres."""
    return ultra_angle_offset_q16(np.asarray(dist_mm, dtype=np.int64) * 4) / 65536.0


def _sext10(v: np.ndarray) -> np.ndarray:
    v = v & 0x3FF
    return np.where(v >= 512, v - 1024, v)


def decode_ultra_pairs(prev: np.ndarray, next_first_major: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    """Decode ultra capsules ``prev`` (K x 132); each one's successor supplies its start angle and
    its cabin 0 major (predict2 of cabin 31 is based on it)."""
    K = prev.shape[0]
    cab = prev[:, 4:].reshape(K, 32, 4).astype(np.int64)
    c = cab[:, :, 0] | (cab[:, :, 1] << 8) | (cab[:, :, 2] << 16) | (cab[:, :, 3] << 24)
    major = c & 0xFFF
    p1 = _sext10(c >> 12)
    p2 = _sext10(c >> 22)
    major_next = np.concatenate([major[:, 1:], np.asarray(next_first_major, dtype=np.int64).reshape(K, 1)], axis=1)
    m1, l1 = varbitscale_decode(major)
    m2, l2 = varbitscale_decode(major_next)
    use_next = (m1 == 0) & (m2 != 0)
    base1 = np.where(use_next, m2, m1)
    lv1 = np.where(use_next, l2, l1)
    d = np.empty((K, 32, 3), dtype=np.int64)
    d[:, :, 0] = m1
    d[:, :, 1] = np.where((p1 == 511) | (p1 == -512), 0, base1 + (p1 << lv1))
    d[:, :, 2] = np.where((p2 == 511) | (p2 == -512), 0, m2 + (p2 << l2))
    dq2 = d.reshape(K, 96) << 2
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 96)
    angle = _finish_angles(raw, ultra_angle_offset_q16(dq2))
    sync = _sync_flags(raw, inc)
    # A negative predicted distance is not a measurement (the SDK would wrap it to a huge u32).
    dq2 = np.maximum(dq2, 0).reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), dq2.astype(np.int32),
                        np.where(dq2 != 0, 188, 0).astype(np.uint8), sync.reshape(-1))
