"""I2C controller side behind one small interface (in the manner of python-can's ``BusABC``).

Backends:
  ``SMBus2I2CBus``     the robot: ``/dev/i2c-<bus>`` through smbus2; every message is one
                       ``i2c_rdwr(i2c_msg.write(address, data))`` transaction, so the MCU sees a
                       START, the address, the data bytes and a STOP per message (seed §3.1.2).
  ``SimulatedI2CBus``  the simulation: delivers each write to the target attached at that address
                       (the MCU emulator) with seeded fault injection: per-byte corruption, dropped
                       writes (the controller is not told, as with a target that ACKs and then
                       loses the bytes) and delivery latency (the arrival time is passed to the
                       target, which processes it no earlier).

``write`` raises ``I2CError`` when the transaction fails (no target at the address: a NACK, a
bus error, a closed bus). ``blocking`` tells a caller whether ``write`` may block on a kernel
call (then an asyncio service runs it in an executor thread).

``make_i2c_bus(config, extras)`` picks the backend from ``mcu.i2c.backend``; in simulation the
world passes its bus instance in ``extras["i2c_bus"]``.
"""

from __future__ import annotations

import abc
import random
import time
from collections.abc import Callable
from typing import Any, Protocol


class I2CError(OSError):
    """An I2C transaction failed (NACK, bus error, no device, closed bus)."""


class I2CTarget(Protocol):
    def on_i2c_write(self, data: bytes, arrival_time: float) -> None: ...


def _check_write(address: int, data: bytes | bytearray) -> bytes:
    if isinstance(address, bool) or not isinstance(address, int) or not 0x03 <= address <= 0x77:
        raise ValueError(f"7-bit I2C address must be 0x03..0x77, got {address!r}")
    b = bytes(data)
    if not b:
        raise ValueError("an I2C write needs at least one byte")
    return b


class I2CBus(abc.ABC):
    """Controller side of an I2C bus."""

    blocking: bool = False

    def __init__(self) -> None:
        self.writes = 0
        self.bytes_written = 0
        self.errors = 0
        self._closed = False

    def write(self, address: int, data: bytes | bytearray) -> None:
        """One write transaction: START, ``address``+W, ``data``, STOP."""
        b = _check_write(address, data)
        if self._closed:
            raise I2CError(f"{self.channel_info}: bus is closed")
        try:
            self._write(address, b)
        except I2CError:
            self.errors += 1
            raise
        self.writes += 1
        self.bytes_written += len(b)

    @abc.abstractmethod
    def _write(self, address: int, data: bytes) -> None: ...

    @property
    @abc.abstractmethod
    def channel_info(self) -> str: ...

    def close(self) -> None:
        self._closed = True

    @property
    def is_open(self) -> bool:
        return not self._closed

    def __enter__(self) -> I2CBus:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class SMBus2I2CBus(I2CBus):
    """``/dev/i2c-<bus>`` via smbus2 (opened on construction)."""

    blocking = True

    def __init__(self, bus: int) -> None:
        super().__init__()
        from smbus2 import SMBus

        self.bus_number = int(bus)
        try:
            self._smbus = SMBus(self.bus_number)
        except (OSError, FileNotFoundError) as exc:
            raise I2CError(f"cannot open /dev/i2c-{self.bus_number}: {exc}") from None

    @property
    def channel_info(self) -> str:
        return f"/dev/i2c-{self.bus_number}"

    def _write(self, address: int, data: bytes) -> None:
        from smbus2 import i2c_msg

        try:
            self._smbus.i2c_rdwr(i2c_msg.write(address, data))
        except OSError as exc:  # EREMOTEIO on a NACK, ETIMEDOUT on a stuck bus
            raise I2CError(f"{self.channel_info}: write of {len(data)} bytes to 0x{address:02X} failed: {exc}") from None

    def close(self) -> None:
        if not self._closed:
            super().close()
            try:
                self._smbus.close()
            except OSError:
                pass


class SimulatedI2CBus(I2CBus):
    """An in-process bus with seeded faults. ``clock`` gives the time stamped on each delivery."""

    def __init__(
        self,
        corruption_prob: float = 0.0,
        drop_prob: float = 0.0,
        latency_s: float = 0.0,
        seed: int = 1,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__()
        for name, p in (("corruption_prob", corruption_prob), ("drop_prob", drop_prob)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {p!r}")
        if not latency_s >= 0.0:
            raise ValueError(f"latency_s must be >= 0, got {latency_s!r}")
        self.corruption_prob = float(corruption_prob)
        self.drop_prob = float(drop_prob)
        self.latency_s = float(latency_s)
        self.clock = clock
        self._rng = random.Random(seed)
        self._targets: dict[int, I2CTarget] = {}
        self.dropped = 0
        self.corrupted_bytes = 0
        self.corrupted_writes = 0

    @classmethod
    def from_sim_config(cls, sim_mcu: Any, seed: int, clock: Callable[[], float]) -> SimulatedI2CBus:
        """From ``config.sim.mcu`` (i2c_corruption_prob, i2c_drop_prob, i2c_latency_s)."""
        return cls(sim_mcu.i2c_corruption_prob, sim_mcu.i2c_drop_prob, sim_mcu.i2c_latency_s, seed=seed, clock=clock)

    @property
    def channel_info(self) -> str:
        return "simulated I2C bus"

    def attach(self, address: int, target: I2CTarget) -> None:
        _check_write(address, b"\x00")
        if address in self._targets:
            raise ValueError(f"an I2C target is already attached at 0x{address:02X}")
        self._targets[address] = target

    def detach(self, address: int) -> None:
        self._targets.pop(address, None)

    def _write(self, address: int, data: bytes) -> None:
        target = self._targets.get(address)
        if target is None:
            raise I2CError(f"{self.channel_info}: no target ACKs address 0x{address:02X}")
        rng = self._rng
        if self.drop_prob and rng.random() < self.drop_prob:
            self.dropped += 1
            return
        if self.corruption_prob:
            out = bytearray(data)
            hit = 0
            for i in range(len(out)):
                if rng.random() < self.corruption_prob:
                    out[i] ^= rng.randrange(1, 256)  # a non-zero flip mask: the byte really changes
                    hit += 1
            if hit:
                self.corrupted_bytes += hit
                self.corrupted_writes += 1
                data = bytes(out)
        target.on_i2c_write(data, self.clock() + self.latency_s)


def make_i2c_bus(config: Any, extras: dict[str, Any] | None = None) -> I2CBus:
    """The bus selected by ``config.mcu.i2c.backend``."""
    backend = config.mcu.i2c.backend
    if backend == "sim":
        bus = (extras or {}).get("i2c_bus")
        if bus is None:
            raise I2CError("mcu.i2c.backend is 'sim' but no simulated bus was provided (extras['i2c_bus']): run under `amrd sim`")
        if not isinstance(bus, I2CBus):
            raise I2CError(f"extras['i2c_bus'] is not an I2CBus: {type(bus).__name__}")
        return bus
    if backend == "smbus2":
        return SMBus2I2CBus(config.mcu.i2c.bus)
    raise I2CError(f"unknown mcu.i2c.backend {backend!r}")
