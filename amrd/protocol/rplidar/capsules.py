"""Capsule formats (§6-§9): the common header and checksum, the SDK's angle interpolation, the
encoders of legacy express (0x82), dense (0x85) and ultra (0x84) capsules, and the compiled
decoder of capsule pairs used by the streaming path."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np

from .constants import ANGLE_FULL_Q6, RPLidarProtocolError, StreamType
from .kernels import _capsule_pairs_kernel, _encode_ultra_kernel, _ultra_offsets_kernel
from .measurements import Measurements


def _capsule_checksum(body: bytes | bytearray | memoryview | np.ndarray) -> int:
    return int(np.bitwise_xor.reduce(np.frombuffer(bytes(body), dtype=np.uint8))) if len(body) else 0


def _capsule_header(start_q6: int, new_stream: bool, body: bytes) -> bytes:
    if not 0 <= start_q6 < ANGLE_FULL_Q6:
        raise RPLidarProtocolError(f"capsule start angle_q6 must be in [0, 23040), got {start_q6}")
    word = struct.pack("<H", start_q6 | (0x8000 if new_stream else 0))
    chk = _capsule_checksum(word + body)
    return bytes((0xA0 | (chk & 0x0F), 0x50 | (chk >> 4))) + word


def capsule_header_ok(packet: bytes | bytearray | memoryview) -> bool:
    """Sync in the high nibbles and the checksum (XOR of bytes 2..end) in the low nibbles."""
    if len(packet) < 4 or (packet[0] & 0xF0) != 0xA0 or (packet[1] & 0xF0) != 0x50:
        return False
    return (packet[0] & 0x0F) | ((packet[1] & 0x0F) << 4) == _capsule_checksum(packet[2:])


def capsule_raw_angles_q16(start_q6_prev: np.ndarray, start_q6_next: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(raw_q16[K, samples], inc_q16[K]) exactly as the SDK interpolates (§9 steps 1-4).

    raw_q16 may exceed 360 deg (it is not wrapped before compensation, as in the SDK).
    """
    p8 = np.asarray(start_q6_prev, dtype=np.int64) << 2
    c8 = np.asarray(start_q6_next, dtype=np.int64) << 2
    diff = c8 - p8
    diff = np.where(p8 > c8, diff + (360 << 8), diff)
    if samples == 32:
        inc = diff << 3
    elif samples == 96:
        inc = (diff << 3) // 3
    elif samples == 40:
        inc = (diff << 8) // 40
    else:
        raise RPLidarProtocolError(f"no capsule format has {samples} samples")
    k = np.arange(samples, dtype=np.int64)
    raw = (p8 << 8)[:, None] + inc[:, None] * k[None, :]
    return raw, inc


def encode_legacy_capsule(start_q6: int, new_stream: bool, dist_mm: np.ndarray, dtheta_q3: np.ndarray) -> bytes:
    """84-byte capsule: 32 distances (mm, 0..16383) and 32 unsigned angle compensations (1/8 deg, 0..63)."""
    d = np.asarray(dist_mm, dtype=np.int64)
    t = np.asarray(dtheta_q3, dtype=np.int64)
    if d.shape != (32,) or t.shape != (32,):
        raise RPLidarProtocolError(f"legacy capsule needs 32 distances and 32 dtheta, got {d.shape}, {t.shape}")
    if d.min() < 0 or d.max() > 0x3FFF:
        raise RPLidarProtocolError("legacy capsule distance must be 0..16383 mm")
    if t.min() < 0 or t.max() > 63:
        raise RPLidarProtocolError("legacy capsule dtheta must be 0..63 (1/8 deg)")
    d1, d2, t1, t2 = d[0::2], d[1::2], t[0::2], t[1::2]
    w1 = (d1 << 2) | (t1 >> 4)
    w2 = (d2 << 2) | (t2 >> 4)
    cab = np.empty((16, 5), dtype=np.uint8)
    cab[:, 0], cab[:, 1] = w1 & 0xFF, w1 >> 8
    cab[:, 2], cab[:, 3] = w2 & 0xFF, w2 >> 8
    cab[:, 4] = (t1 & 0xF) | ((t2 & 0xF) << 4)
    body = cab.tobytes()
    return _capsule_header(start_q6, new_stream, body) + body


def _packed_capsule(start_q6: int, new_stream: bool, values: np.ndarray, count: int, dtype: str, what: str) -> bytes:
    """A capsule whose body is ``count`` little-endian unsigned words (``dtype`` ``<u2``: dense
    distances, ``<u4``: ultra cabins), each checked to fit; ``what`` names them in the error."""
    v = np.asarray(values, dtype=np.int64)
    if v.shape != (count,):
        raise RPLidarProtocolError(f"{what} capsule needs {count} values, got {v.shape}")
    top = int(np.iinfo(dtype.replace("<", "")).max)
    if v.min() < 0 or v.max() > top:
        raise RPLidarProtocolError(f"{what} capsule value must be 0..{top}")
    body = v.astype(dtype).tobytes()
    return _capsule_header(start_q6, new_stream, body) + body


def encode_dense_capsule(start_q6: int, new_stream: bool, dist_mm: np.ndarray) -> bytes:
    """A dense capsule of 40 distances (mm, u16)."""
    return _packed_capsule(start_q6, new_stream, dist_mm, 40, "<u2", "dense")


@dataclasses.dataclass
class UltraEncoding:
    """An encoded ultra capsule body and the distances a decoder will reconstruct from it."""

    cabins: np.ndarray  # uint32[32]
    decoded_mm: np.ndarray  # int64[96]


def encode_ultra_cabins(dist_mm: np.ndarray, next_first_mm: int) -> UltraEncoding:
    """Encode 96 distances (mm, 0 = invalid) as 32 ultra cabins.

    ``next_first_mm`` is the first distance of the next capsule: predict2 of cabin 31 is relative
    to its major (§8.2). A predicted sample whose difference from its base does not fit the 10-bit
    predictor (or would decode to <= 0) is sent as invalid (+511): the encoding cannot express it.
    Predictions round to the nearest step of the base's scale.
    """
    d = np.ascontiguousarray(dist_mm, dtype=np.int64)
    if d.shape != (96,):
        raise RPLidarProtocolError(f"ultra capsule needs 96 distances, got {d.shape}")
    if d.min() < 0 or int(next_first_mm) < 0:
        raise RPLidarProtocolError("ultra capsule distances must be >= 0 mm")
    cabins = np.empty(32, np.int64)
    decoded = np.empty(96, np.int64)
    _encode_ultra_kernel(d, int(next_first_mm), cabins, decoded)
    return UltraEncoding(cabins.astype(np.uint32), decoded)


def encode_ultra_capsule(start_q6: int, new_stream: bool, cabins: np.ndarray) -> bytes:
    """An ultra capsule of 32 cabins (u32, ``encode_ultra_cabins``)."""
    return _packed_capsule(start_q6, new_stream, cabins, 32, "<u4", "ultra")


def ultra_offsets_q16(dist_q2: np.ndarray) -> np.ndarray:
    """Compiled ``ultra_angle_offset_q16`` for the emulator's per-sample loop (same values)."""
    d = np.ascontiguousarray(dist_q2, dtype=np.int64)
    out = np.empty(d.shape, np.int64)
    _ultra_offsets_kernel(d.reshape(-1), out.reshape(-1))
    return out


def decode_capsule_pairs(stream: StreamType, rows: np.ndarray, pair_prev: np.ndarray, pair_next: np.ndarray) -> Measurements:
    """Compiled decode of capsule pairs (the streaming path); equal to ``decode_*_pairs``."""
    n = stream.samples_per_packet * pair_prev.shape[0]
    angle = np.empty(n, np.int32)
    dist = np.empty(n, np.int32)
    sync = np.empty(n, np.bool_)
    _capsule_pairs_kernel(int(stream.value), np.ascontiguousarray(rows, dtype=np.uint8),
                          np.ascontiguousarray(pair_prev, dtype=np.int64), np.ascontiguousarray(pair_next, dtype=np.int64),
                          angle, dist, sync)
    return Measurements(angle, dist, np.where(dist != 0, 188, 0).astype(np.uint8), sync)


def warm_up() -> None:
    """Compile (or load from cache) the kernel for every format: call from a service's start()."""
    for st in (StreamType.EXPRESS, StreamType.DENSE, StreamType.ULTRA):
        rows = np.zeros((2, st.packet_size), np.uint8)
        decode_capsule_pairs(st, rows, np.array([0]), np.array([1]))
    encode_ultra_cabins(np.zeros(96, np.int64), 0)
