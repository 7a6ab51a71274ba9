"""RPLIDAR decoder throughput (figures and ratios, never pass/fail).

Bytes per second of the streaming decoders in ``amrd.protocol.rplidar``, as a ratio to what the
A3 really sends:
  * the link ceiling: 256000 baud, 8N1 = 25,600 B/s;
  * the mode's own data rate: Sensitivity/Boost ultra capsules, 132 B per 96 samples at 63 us
    (15.9 kS/s) = 21,800 B/s; Express legacy capsules 84 B per 32 samples at 126 us = 20,800 B/s;
    Standard nodes 5 B per sample at 252 us = 19,800 B/s.
The streams are what the emulator sends (a room with ranges of 0.6-6 m, noise, dropouts), fed in
4096-byte chunks (a read under load) and in 132-byte chunks (one capsule per read, lowest
latency); and once with 1 % of the bytes corrupted (the resynchronisation cost). The ratio is
how many devices one core could decode; the decode of one device costs 1/ratio of a core.
Also: the emulator's own cost of producing each stream, as a multiple of real time.

Run: ``python -m bench`` or ``python bench/bench_rplidar.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from amrd.config.sim import SimLidarConfig  # noqa: E402
from amrd.protocol import rplidar as P  # noqa: E402
from amrd.sim.lidar_emulator import A3_MODES, PacketGenerator, SensorModel, warm_up  # noqa: E402

LINK_BPS = 256000 / 10.0


def _room(bearings: np.ndarray, t: float) -> np.ndarray:
    a, b, x0, y0 = 6.0, 1.5, 0.3, 0.2
    c, s = np.cos(bearings), np.sin(bearings)
    A = (c / a) ** 2 + (s / b) ** 2
    B = 2 * (x0 * c / a ** 2 + y0 * s / b ** 2)
    C = (x0 / a) ** 2 + (y0 / b) ** 2 - 1
    return (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)


def _stream(mode: P.ScanMode, seconds: float) -> bytes:
    cfg = SimLidarConfig()
    gen = PacketGenerator(mode, cfg, _room, SensorModel(cfg, np.random.default_rng(1)), 0.0, 0.0)
    out = []
    t = 0.0
    while t < seconds:
        t, pkt = gen.next_packet()
        out.append(pkt)
    return b"".join(out)


def _corrupt(data: bytes, frac: float) -> bytes:
    rng = np.random.default_rng(2)
    a = np.frombuffer(data, np.uint8).copy()
    idx = rng.choice(a.size, int(a.size * frac), replace=False)
    a[idx] ^= rng.integers(1, 256, idx.size, dtype=np.uint8)
    return a.tobytes()


def _throughput(stream: P.StreamType, data: bytes, chunk: int, repeats: int = 3) -> tuple[float, int]:
    best = float("inf")
    samples = 0
    for _ in range(repeats):
        dec = P.make_stream_decoder(stream)
        t0 = time.perf_counter()
        n = 0
        for i in range(0, len(data), chunk):
            n += len(dec.feed(data[i:i + chunk]))
        best = min(best, time.perf_counter() - t0)
        samples = n
    return len(data) / best, samples


def main() -> None:
    warm_up()  # compile (or load) every kernel before timing
    seconds = 3.0
    rows = []
    gen_rows = []
    for mode in (A3_MODES[3], A3_MODES[1], A3_MODES[0]):
        t0 = time.perf_counter()
        data = _stream(mode, seconds)
        gen_rows.append((mode.name, seconds / (time.perf_counter() - t0)))
        device_bps = len(data) / seconds
        for chunk in (4096, 132):
            bps, n = _throughput(mode.stream_type, data, chunk)
            rows.append((mode.name, mode.stream_type.name.lower(), chunk, "clean", bps, n / (len(data) / bps), device_bps))
        bps, n = _throughput(mode.stream_type, _corrupt(data, 0.01), 4096)
        rows.append((mode.name, mode.stream_type.name.lower(), 4096, "1% bytes bad", bps, n / (len(data) / bps), device_bps))
    print("RPLIDAR stream decoders (best of 3; device = what the A3 sends in that mode)")
    print(f"{'mode':<12} {'format':<9} {'chunk':>6} {'input':<13} {'decode B/s':>12} {'samples/s':>11} {'device B/s':>11} {'x device':>9} {'x link':>8}")
    for name, fmt, chunk, kind, bps, sps, dev in rows:
        print(f"{name:<12} {fmt:<9} {chunk:>6} {kind:<13} {bps:12,.0f} {sps:11,.0f} {dev:11,.0f} {bps / dev:9.1f} {bps / LINK_BPS:8.1f}")
    print(f"link ceiling: {LINK_BPS:,.0f} B/s (256000 baud, 10 bits per byte); "
          f"one decoder at 'x device' = N decodes N A3 streams in real time on one core")
    print("emulator stream generation (sensor model, angle iteration, encoding; analytic room, no ray casting):")
    for name, x in gen_rows:
        print(f"  {name:<12} {x:6.1f} x real time  ({100.0 / x:5.1f} % of a core per emulated A3)")


if __name__ == "__main__":
    main()
