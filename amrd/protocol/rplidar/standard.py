"""Standard measurement nodes (0x81, §5): encoder, one-shot decoder and the streaming decoder that
resynchronises after garbage."""

from __future__ import annotations

import numpy as np

from .constants import ANGLE_FULL_Q6, RPLidarProtocolError
from .measurements import Measurements


def encode_standard_nodes(angle_q6: np.ndarray, dist_q2: np.ndarray, quality6: np.ndarray, start: np.ndarray) -> bytes:
    """5-byte nodes; ``quality6`` is the raw 6-bit quality (0..63)."""
    angle_q6 = np.asarray(angle_q6, dtype=np.int64)
    dist_q2 = np.asarray(dist_q2, dtype=np.int64)
    quality6 = np.asarray(quality6, dtype=np.int64)
    start = np.asarray(start, dtype=bool)
    n = angle_q6.shape[0]
    if not (dist_q2.shape == quality6.shape == start.shape == (n,)):
        raise RPLidarProtocolError("standard node arrays differ in length")
    if n and (angle_q6.min() < 0 or angle_q6.max() >= ANGLE_FULL_Q6):
        raise RPLidarProtocolError("standard node angle_q6 must be in [0, 23040)")
    if n and (dist_q2.min() < 0 or dist_q2.max() > 0xFFFF):
        raise RPLidarProtocolError("standard node dist_q2 must be in [0, 65535]")
    if n and (quality6.min() < 0 or quality6.max() > 63):
        raise RPLidarProtocolError("standard node quality must be 0..63")
    out = np.empty((n, 5), dtype=np.uint8)
    s = start.astype(np.int64)
    out[:, 0] = (quality6 << 2) | ((1 - s) << 1) | s
    a = (angle_q6 << 1) | 1
    out[:, 1] = a & 0xFF
    out[:, 2] = a >> 8
    out[:, 3] = dist_q2 & 0xFF
    out[:, 4] = dist_q2 >> 8
    return out.tobytes()


def _node_valid(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    return (((b0 ^ (b0 >> 1)) & 1) == 1) & ((b1 & 1) == 1)


def decode_standard_nodes(data: bytes) -> Measurements:
    """Decode whole nodes strictly (no resync): a node failing its check bits is an error."""
    if len(data) % 5:
        raise RPLidarProtocolError(f"standard nodes come in 5-byte packets, got {len(data)} bytes")
    a = np.frombuffer(bytes(data), dtype=np.uint8).reshape(-1, 5)
    bad = ~_node_valid(a[:, 0], a[:, 1])
    if bad.any():
        i = int(np.argmax(bad))
        raise RPLidarProtocolError(f"standard node {i} fails its check bits: {bytes(a[i]).hex(' ').upper()}")
    return _nodes_from_rows(a)


def _nodes_from_rows(a: np.ndarray) -> Measurements:
    b0 = a[:, 0]
    angle = ((a[:, 1].astype(np.int32) | (a[:, 2].astype(np.int32) << 8)) >> 1).astype(np.int32)
    dist = (a[:, 3].astype(np.int32) | (a[:, 4].astype(np.int32) << 8)).astype(np.int32)
    # An angle_q6 of 360 deg or more cannot come from a sane device; fold it like the SDK would
    # not, but keep the value inside the documented [0, 360) range for every consumer.
    angle = np.where(angle >= ANGLE_FULL_Q6, angle - ANGLE_FULL_Q6, angle).astype(np.int32)
    return Measurements(angle, dist, (b0 & 0xFC).astype(np.uint8), (b0 & 1).astype(bool))


class StandardNodeDecoder:
    """Streaming decoder of standard nodes.

    The only framing is two check bits per node (S != !S, C = 1), which 1 in 4 random byte pairs
    pass, so alignment is trusted only after ``sync_nodes`` consecutive valid nodes (§5). An
    invalid node while aligned counts as one bad packet and starts a resync at the next byte.
    """

    PACKET = 5

    def __init__(self, sync_nodes: int = 4) -> None:
        if sync_nodes < 1:
            raise RPLidarProtocolError(f"sync_nodes must be >= 1, got {sync_nodes}")
        self.sync_nodes = sync_nodes
        self._buf = bytearray()
        self.aligned = False
        self.good = 0
        self.bad = 0
        self.discarded_bytes = 0
        self.resyncs = 0

    def reset(self) -> None:
        self._buf.clear()
        self.aligned = False

    def feed(self, data: bytes) -> Measurements:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise RPLidarProtocolError(f"feed() takes bytes, got {type(data).__name__}")
        self._buf += data
        out: list[Measurements] = []
        P = self.PACKET
        while True:
            buf = self._buf
            if not self.aligned:
                need = P * self.sync_nodes
                if len(buf) < need:
                    return Measurements.concat(out)
                arr = np.frombuffer(bytes(buf), dtype=np.uint8)
                v = _node_valid(arr[:-1], arr[1:])  # v[i]: a node could start at byte i
                m = len(arr) - need + 1  # candidate starts with room for sync_nodes nodes
                ok = v[:m].copy()
                for k in range(1, self.sync_nodes):
                    ok &= v[k * P:k * P + m]
                hits = np.flatnonzero(ok)
                if hits.size == 0:
                    self.discarded_bytes += m
                    del buf[:m]
                    return Measurements.concat(out)
                start = int(hits[0])
                self.discarded_bytes += start
                del buf[:start]
                self.aligned = True
                self.resyncs += 1
            n = len(buf) // P
            if n == 0:
                return Measurements.concat(out)
            rows = np.frombuffer(bytes(buf[:n * P]), dtype=np.uint8).reshape(n, P)
            bad = ~_node_valid(rows[:, 0], rows[:, 1])
            if bad.any():
                f = int(np.argmax(bad))
                if f:
                    out.append(_nodes_from_rows(rows[:f]))
                    self.good += f
                self.bad += 1
                self.aligned = False
                self.discarded_bytes += 1
                del buf[:f * P + 1]
                continue
            out.append(_nodes_from_rows(rows))
            self.good += n
            del buf[:n * P]
            return Measurements.concat(out)
