"""Streaming capsule decoder: arbitrary chunks in, measurements of every completed capsule pair out."""

from __future__ import annotations

import numpy as np

from .capsules import capsule_header_ok, decode_capsule_pairs
from .constants import RPLidarProtocolError, StreamType
from .measurements import Measurements
from .standard import StandardNodeDecoder


class CapsuleDecoder:
    """Streaming decoder of legacy (0x82), dense (0x85) or ultra (0x84) capsules.

    A capsule is emitted only when its successor arrives (the successor's start angle, and for
    ultra its first major, are needed). The previous capsule is dropped -- no interpolation across
    the gap -- when the successor has the S bit (stream restart, §6), or when a bad packet or
    garbage came in between.
    """

    def __init__(self, stream: StreamType) -> None:
        if stream is StreamType.STANDARD:
            raise RPLidarProtocolError("standard nodes are not capsules: use StandardNodeDecoder")
        self.stream = stream
        self.size = stream.packet_size
        self._buf = bytearray()
        self._prev: bytes | None = None
        self.aligned = False
        self.good = 0
        self.bad = 0
        self.discarded_bytes = 0
        self.stream_restarts = 0

    def reset(self) -> None:
        self._buf.clear()
        self._prev = None
        self.aligned = False

    def feed(self, data: bytes) -> Measurements:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise RPLidarProtocolError(f"feed() takes bytes, got {type(data).__name__}")
        self._buf += data
        buf = self._buf
        size = self.size
        if len(buf) < size:
            return Measurements.empty()
        packets: list[bytes] = []
        breaks: list[bool] = []  # True: the prev capsule must not be paired with this one
        pos = 0
        gap = False
        n = len(buf)
        while n - pos >= size:
            pkt = buf[pos:pos + size]
            if capsule_header_ok(pkt):
                packets.append(bytes(pkt))
                breaks.append(gap)
                gap = False
                self.aligned = True
                self.good += 1
                pos += size
                continue
            if self.aligned:
                self.bad += 1  # lost a packet: corrupted or misaligned
                self.aligned = False
            gap = True
            # search for the next plausible header: sync nibbles, then the checksum
            arr = np.frombuffer(bytes(buf[pos + 1:n - 1]), dtype=np.uint8)
            nxt = np.frombuffer(bytes(buf[pos + 2:n]), dtype=np.uint8)
            cand = np.flatnonzero(((arr & 0xF0) == 0xA0) & ((nxt & 0xF0) == 0x50)) + pos + 1
            found = -1
            for ci in cand:
                c = int(ci)
                if n - c < size:
                    found = c  # cannot check yet: keep from here
                    break
                if capsule_header_ok(buf[c:c + size]):
                    found = c
                    break
            if found < 0:
                newpos = max(pos + 1, n - 1)  # the last byte could start a header
                self.discarded_bytes += newpos - pos
                pos = newpos
                break
            self.discarded_bytes += found - pos
            pos = found
        del buf[:pos]
        out = self._decode(packets, breaks)
        if gap:  # garbage after the last good capsule: its successor is not the next one we see
            self._prev = None
        return out

    def _decode(self, packets: list[bytes], breaks: list[bool]) -> Measurements:
        if not packets:
            return Measurements.empty()
        prev = self._prev
        have_prev = prev is not None
        blob = (prev if prev is not None else b"") + b"".join(packets)
        rows = np.frombuffer(blob, dtype=np.uint8).reshape(-1, self.size)
        first = 1 if have_prev else 0
        restart = (rows[first:, 3] & 0x80) != 0
        self.stream_restarts += int(restart.sum())
        # pair row i with row i + 1 unless the later one restarts the stream or follows a gap
        cont = ~(restart | np.asarray(breaks, dtype=bool))
        nxt = np.arange(first, rows.shape[0])
        keep = cont & (nxt >= 1)
        self._prev = bytes(rows[-1])  # the newest capsule waits for its successor
        if not keep.any():
            return Measurements.empty()
        return decode_capsule_pairs(self.stream, rows, nxt[keep] - 1, nxt[keep])


def make_stream_decoder(stream: StreamType) -> StandardNodeDecoder | CapsuleDecoder:
    return StandardNodeDecoder() if stream is StreamType.STANDARD else CapsuleDecoder(stream)
