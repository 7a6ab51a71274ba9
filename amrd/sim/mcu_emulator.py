"""The emulated MCU: an I2C target on the simulated bus, the MCU program (``amrd.protocol.mcu_logic``)
and a UART transmitter writing Table 3.2 frames to a pseudo-terminal that the real ``uart_reader``
opens.

Knobs (``config.sim.mcu``): I2C corruption, drops and latency belong to the ``SimulatedI2CBus``;
here are the UART corruption (per byte, seeded), the feedback rate (frames per second per
message id) and the MCU cycle lag. The seed's MCU, overloaded, processed the localization it had
received over I2C "only after different seconds from the time of the sending" (§6.2): every
write therefore waits in a FIFO until ``arrival + cycle_lag_s`` before the MCU program sees it, so
its motor commands and its UART echo are late by that much, as on the real board.

The MCU cycle runs at ``cycle_hz`` (200 Hz by default; the seed's Simulink model had a 1 ms
sample time, which here would only refine the timing, at a CPU cost) on the shared ``Clock``.

The UART link is paced like the real one: at most ``baudrate / 10`` bytes per clock second (8N1);
frames that do not fit are skipped and counted. Feedback values that do not fit the UART's
+-255.99 (only possible with the wide I2C encoding) are skipped and counted too.

Interface to the world physics: ``motor_command() -> (dc_right_pct, dc_left_pct)`` (signed, 0 when
the motors are disabled), ``set_wheel_feedback(omega_right, omega_left)`` (message 12);
``await run()`` runs the MCU cycle; ``uart_path`` is the pty path.

Standalone (``amrd emulate mcu``): the I2C side is stdin, one write per line as hex bytes with
the data address first (``01 01 02 32`` = localization x = +2.50 m; ``0b 01 01 00`` = LRB = PRB =
1). Lines starting with ``#`` are comments. The pty path is printed first, then every change of
the motor command. In "computer" mode the MCU stops the motors ``mcu.firmware.command_timeout_s``
after the last duty-cycle write (its watchdog), and a duty cycle further than
``mcu.firmware.dc_jump_threshold_pct`` from the applied one waits for a confirming write (its
outlier filter), so a hand-typed ``10 .. / 11 ..`` pair must be typed twice and moves the wheels
only briefly; pipe a stream of them to keep them turning. Likewise a keyboard write (``0a ..``)
acts only when the next keyboard write repeats it.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import math
import random
import signal
import sys
import threading
from collections.abc import Iterable
from typing import Any

from ..clock import Clock
from ..drivers.i2c import SimulatedI2CBus
from ..protocol.mcu_logic import McuLogic, McuParams
from ..protocol.uart_frames import FRAME_SPECS, FrameError, UartFrameEncoder
from .pty import PtyDevice


class McuEmulator:
    def __init__(
        self,
        config: Any,
        bus: SimulatedI2CBus,
        clock: Clock,
        link: str | None = None,
        cycle_hz: float = 200.0,
        feedback_ids: Iterable[int] | None = None,
    ) -> None:
        from ..config.sim import SimMcuConfig

        sim_mcu = config.sim.mcu if config.sim is not None else SimMcuConfig()
        seed = config.sim.seed if config.sim is not None else 1
        if not cycle_hz > 0:
            raise ValueError(f"cycle_hz must be > 0, got {cycle_hz!r}")
        self.config = config
        self.clock = clock
        self.bus = bus
        self.logic = McuLogic(McuParams.from_config(config))
        self.encoder = UartFrameEncoder(config.mcu.uart.start_sequence, config.mcu.uart.checksum)
        self.cycle_period = 1.0 / cycle_hz
        self.cycle_lag_s = float(sim_mcu.cycle_lag_s)
        self.feedback_period = 1.0 / sim_mcu.feedback_rate_hz
        self.uart_corruption_prob = float(sim_mcu.uart_corruption_prob)
        self.uart_bytes_per_s = config.mcu.uart.baudrate / 10.0
        ids = sorted(FRAME_SPECS) if feedback_ids is None else sorted(set(feedback_ids))
        unknown = [i for i in ids if i not in FRAME_SPECS]
        if unknown:
            raise ValueError(f"unknown UART feedback ids {unknown}; known: {sorted(FRAME_SPECS)}")
        self.feedback_ids = ids
        self._rng = random.Random(seed * 7919 + 17)
        self._pending: collections.deque[tuple[float, bytes]] = collections.deque()
        self._lock = threading.Lock()  # on_i2c_write may come from an executor thread
        self._next_feedback = -math.inf
        self._uart_budget = 0.0
        self._uart_last = None  # type: float | None
        self.counters = {"i2c_writes": 0, "processed": 0, "frames_sent": 0, "frames_skipped": 0, "uart_bytes": 0, "uart_bytes_lost": 0, "uart_bytes_corrupted": 0}
        self.pty = PtyDevice(link)
        self.address = config.mcu.i2c.address
        bus.attach(self.address, self)
        self._closed = False

    # --- I2C target --------------------------------------------------------------------------
    def on_i2c_write(self, data: bytes, arrival_time: float) -> None:
        with self._lock:
            self._pending.append((arrival_time + self.cycle_lag_s, bytes(data)))
            self.counters["i2c_writes"] += 1

    # --- physics interface ---------------------------------------------------------------------
    def motor_command(self) -> tuple[float, float]:
        return self.logic.motor_command()

    def motor_command_until(self) -> float:
        return self.logic.motor_command_until()

    def set_wheel_feedback(self, omega_right: float, omega_left: float) -> None:
        self.logic.set_wheel_feedback(omega_right, omega_left)

    @property
    def uart_path(self) -> str:
        return self.pty.path

    @property
    def backlog(self) -> int:
        """I2C writes received but not yet processed (the MCU lag queue)."""
        return len(self._pending)

    # --- the cycle -----------------------------------------------------------------------------
    def cycle(self, now: float) -> None:
        """One MCU cycle: process the writes that are due, run the program, maybe send feedback."""
        while True:
            with self._lock:
                if not self._pending or self._pending[0][0] > now:
                    break
                _, data = self._pending.popleft()
            self.logic.on_i2c(data, now)
            self.counters["processed"] += 1
        self.logic.step(now)
        if now >= self._next_feedback:
            self._send_feedback(now)
            # fixed rate without drift; after a stall at most one extra round, never a burst
            self._next_feedback = max(self._next_feedback + self.feedback_period, now)

    def _send_feedback(self, now: float) -> None:
        if self._uart_last is None:
            self._uart_last = now
        self._uart_budget = min(self._uart_budget + (now - self._uart_last) * self.uart_bytes_per_s, self.uart_bytes_per_s * 0.1)
        self._uart_last = now
        out = bytearray()
        for msg_id in self.feedback_ids:
            try:
                frame = self.encoder.encode(msg_id, self.logic.feedback_values(msg_id))
            except FrameError:
                self.counters["frames_skipped"] += 1
                continue
            if len(out) + len(frame) > self._uart_budget:
                self.counters["frames_skipped"] += 1
                continue
            out += frame
            self.counters["frames_sent"] += 1
        if not out:
            return
        self._uart_budget -= len(out)
        if self.uart_corruption_prob:
            rng = self._rng
            for i in range(len(out)):
                if rng.random() < self.uart_corruption_prob:
                    out[i] ^= rng.randrange(1, 256)
                    self.counters["uart_bytes_corrupted"] += 1
        n = self.pty.write(bytes(out))
        self.counters["uart_bytes"] += n
        self.counters["uart_bytes_lost"] += len(out) - n

    async def run(self) -> None:
        """Run the MCU cycle until cancelled."""
        self._uart_last = self.clock.now()
        # at a high --time-scale the cycle would spin thousands of times per wall second: keep
        # at least 2 ms of wall time between cycles (the lag queue is processed by time stamps,
        # so a coarser cycle only coarsens the timing, it loses nothing)
        period = max(self.cycle_period, self.clock.wall_to_clock(0.002))
        while not self._closed:
            self.cycle(self.clock.now())
            await self.clock.sleep(period)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.bus.detach(self.address)
            self.pty.close()


# --- standalone: `amrd emulate mcu` -------------------------------------------------------------
def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="amrd YAML config (mcu, robot, controller and sim.mcu sections are used)")
    parser.add_argument("--link", help="also make this symlink point at the pty (a stable path, like a udev rule)")
    parser.add_argument("--control-mode", choices=["computer", "mcu"], help="override mcu.control_mode")
    parser.add_argument("--checksum", action="store_true", default=None, help="append the optional checksum byte to UART frames")
    parser.epilog = "I2C writes are read from stdin, one per line, as hex bytes with the data address first (e.g. '01 01 02 32')."


def parse_hex_line(line: str) -> bytes | None:
    """One stdin line -> the bytes of one I2C write (None for blank/comment lines); ValueError if malformed."""
    s = line.split("#", 1)[0].strip()
    if not s:
        return None
    s = s.replace(",", " ").replace("0x", "").replace("0X", "")
    try:
        data = bytes.fromhex(s)
    except ValueError:
        raise ValueError(f"not hex bytes: {line.strip()!r}") from None
    if not data:
        raise ValueError(f"no bytes in {line.strip()!r}")
    return data


def cli_main(args: argparse.Namespace) -> int:
    from ..config import AmrdConfig, ConfigError, load_config

    try:
        config = load_config(args.config) if args.config else AmrdConfig()
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    updates: dict[str, Any] = {}
    if args.control_mode:
        updates["control_mode"] = args.control_mode
    if args.checksum:
        updates["uart"] = config.mcu.uart.replaced(checksum=True)
    if updates:
        config = config.replaced(mcu=config.mcu.replaced(**updates))
    def on_term(signum: int, frame: Any) -> None:  # SIGTERM: unwind like Ctrl-C, so the pty link is removed
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        return asyncio.run(_standalone(config, args.link))
    except KeyboardInterrupt:
        return 130


async def _standalone(config: Any, link: str | None) -> int:
    clock = Clock()
    sim_mcu = config.sim.mcu if config.sim is not None else None
    bus = SimulatedI2CBus.from_sim_config(sim_mcu, config.sim.seed, clock.now) if sim_mcu is not None else SimulatedI2CBus(clock=clock.now)
    emu = McuEmulator(config, bus, clock, link=link)
    print(f"uart: {emu.uart_path}  (start sequence {bytes(config.mcu.uart.start_sequence).hex(' ')}, checksum {'on' if config.mcu.uart.checksum else 'off'})", flush=True)
    loop = asyncio.get_running_loop()
    lines: asyncio.Queue[str | None] = asyncio.Queue()

    def reader() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(lines.put_nowait, line)
        loop.call_soon_threadsafe(lines.put_nowait, None)

    threading.Thread(target=reader, name="mcu-stdin", daemon=True).start()
    run_task = asyncio.create_task(emu.run())

    async def show_motors() -> None:
        last = None
        while True:
            cmd = (round(emu.motor_command()[0], 2), round(emu.motor_command()[1], 2), emu.logic.motor_enable)
            if cmd != last:
                print(f"motors: dc_right={cmd[0]:+.2f}% dc_left={cmd[1]:+.2f}% enable={int(cmd[2])}", flush=True)
                last = cmd
            await asyncio.sleep(0.05)

    show_task = asyncio.create_task(show_motors())
    try:
        while True:
            line = await lines.get()
            if line is None:
                await run_task  # stdin closed: keep emulating until interrupted
                break
            try:
                data = parse_hex_line(line)
            except ValueError as exc:
                print(f"error: {exc}", file=sys.stderr, flush=True)
                continue
            if data is not None:
                try:
                    bus.write(emu.address, data)
                except (ValueError, OSError) as exc:
                    print(f"error: {exc}", file=sys.stderr, flush=True)
    finally:
        run_task.cancel()
        show_task.cancel()
        emu.close()
    return 0
