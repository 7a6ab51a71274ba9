"""MCU link benchmarks (figures and ratios, never pass/fail).

UART feedback decoder throughput in bytes per second, as a ratio to the link's real byte rate
(baud / 10 for 8N1: 11,520 B/s at the default 115200 baud). Streams: the emulator's full
feedback round (every Table 3.2 id), with and without the checksum byte, fed in 64-byte chunks
(what a pty read returns under load) and in 1-byte chunks (worst case); and the same stream with
1 % of the bytes corrupted (resynchronisation cost). The I2C encoder is timed too, as messages per
second against what the writer needs (3 localization messages at 20 Hz plus duty cycles).

Run: ``python -m bench`` or ``python bench/bench_mcu_link.py``.
"""

from __future__ import annotations

import random
import time

BAUD = 115200
LINK_BYTES_PER_S = BAUD / 10.0


def _stream(checksum: bool, rounds: int, corrupt: float = 0.0, seed: int = 1) -> bytes:
    from amrd.protocol.mcu_logic import McuLogic, McuParams
    from amrd.protocol.uart_frames import FRAME_SPECS, UartFrameEncoder

    enc = UartFrameEncoder(checksum=checksum)
    logic = McuLogic(McuParams())
    rng = random.Random(seed)
    out = bytearray()
    for _k in range(rounds):
        logic.loc = [rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-3.1, 3.1)]
        logic.wheel_omega = (rng.uniform(-14, 14), rng.uniform(-14, 14))
        for msg_id in FRAME_SPECS:
            out += enc.encode(msg_id, logic.feedback_values(msg_id))
    if corrupt:
        for i in range(len(out)):
            if rng.random() < corrupt:
                out[i] ^= rng.randrange(1, 256)
    return bytes(out)


def _decode_rate(data: bytes, checksum: bool, chunk: int, min_time: float = 0.4) -> tuple[float, int]:
    from amrd.protocol.uart_frames import UartFrameDecoder

    best = 0.0
    frames = 0
    t_total = 0.0
    while t_total < min_time:
        dec = UartFrameDecoder(checksum=checksum)
        t0 = time.perf_counter()
        for i in range(0, len(data), chunk):
            dec.feed(data[i : i + chunk])
        dt = time.perf_counter() - t0
        t_total += dt
        best = max(best, len(data) / dt)
        frames = dec.counters.good
    return best, frames


def main() -> None:
    print(f"MCU link: UART feedback decoder vs the link rate ({BAUD} baud = {LINK_BYTES_PER_S:,.0f} B/s)")
    for checksum in (False, True):
        for corrupt in (0.0, 0.01):
            data = _stream(checksum, rounds=400, corrupt=corrupt)
            for chunk in (64, 1):
                d = data if chunk == 64 else data[: len(data) // 8]
                rate, frames = _decode_rate(d, checksum, chunk)
                label = f"checksum={'on ' if checksum else 'off'} corrupt={corrupt * 100:.0f}% chunk={chunk:>2d} B"
                print(f"  {label}: {rate / 1e6:7.3f} MB/s  ratio to link {rate / LINK_BYTES_PER_S:8.1f}x  ({frames} frames decoded)")

    from amrd.protocol.i2c_messages import I2CCodec

    codec = I2CCodec("seed")
    n = 20000
    t0 = time.perf_counter()
    for k in range(n):
        codec.localization(1.0 + k * 1e-4, -2.0, 0.5)
    dt = time.perf_counter() - t0
    rate = 3 * n / dt
    need = 3 * 20.0 + 2 * 20.0  # localization at 20 Hz + duty cycles at the control rate
    print(f"  I2C encoder: {rate:,.0f} messages/s  ratio to the writer's need ({need:.0f}/s) {rate / need:,.0f}x")


if __name__ == "__main__":
    main()
