"""Serial ports behind one small async interface.

Backends:
  ``PySerialPort``  pyserial-asyncio-fast on a device path: a real UART/USB adapter on the robot, or
                    the slave side of a pseudo-terminal in simulation (a pty slave is a real tty,
                    so the driver code is the same as on the robot).
  ``LoopbackPort``  an in-memory pair for unit tests of protocol logic.

``read`` returns at least one byte, or raises ``SerialClosed`` when the device went away
(unplugged adapter, closed pty); it never returns b"" silently. ``bytes_waiting`` is how many
bytes have arrived behind the last ``read`` and are not read yet: after a stall of the reader
(a loaded machine) a stream's backlog is that old, and a driver stamping by the device's
timing counts back from the newest byte with it.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
from typing import Protocol


class SerialClosed(ConnectionError):
    """The port was closed or the device disappeared."""


class SerialPort(Protocol):
    name: str

    async def read(self, max_bytes: int = 4096) -> bytes: ...

    def write(self, data: bytes) -> None: ...

    async def drain(self) -> None: ...

    def reset_input(self) -> None: ...

    def bytes_waiting(self) -> int: ...

    def close(self) -> None: ...

    @property
    def is_open(self) -> bool: ...


class PySerialPort:
    def __init__(self, name: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.name = name
        self._reader = reader
        self._writer = writer
        self._closed = False

    @classmethod
    async def open(cls, port: str, baudrate: int, **kwargs) -> PySerialPort:
        import serial
        import serial_asyncio_fast as serial_asyncio  # maintained drop-in of pyserial-asyncio

        try:
            reader, writer = await serial_asyncio.open_serial_connection(url=port, baudrate=baudrate, **kwargs)
        except (serial.SerialException, OSError) as exc:
            raise SerialClosed(f"cannot open serial port {port} at {baudrate} baud: {exc}") from None
        return cls(port, reader, writer)

    async def read(self, max_bytes: int = 4096) -> bytes:
        if self._closed:
            raise SerialClosed(f"{self.name}: port is closed")
        try:
            data = await self._reader.read(max_bytes)
        except (OSError, ConnectionError) as exc:
            self._closed = True
            raise SerialClosed(f"{self.name}: device went away ({exc})") from None
        except Exception as exc:  # serial.SerialException from the transport
            self._closed = True
            raise SerialClosed(f"{self.name}: device went away ({exc})") from None
        if not data:
            self._closed = True
            raise SerialClosed(f"{self.name}: end of stream")
        return data

    def write(self, data: bytes) -> None:
        if self._closed or self._writer.is_closing():
            raise SerialClosed(f"{self.name}: port is closed")
        self._writer.write(data)

    async def drain(self) -> None:
        try:
            await self._writer.drain()
        except (OSError, ConnectionError) as exc:
            self._closed = True
            raise SerialClosed(f"{self.name}: write failed ({exc})") from None

    def reset_input(self) -> None:
        """Drop bytes already buffered (after STOP, stale scan bytes must not be parsed)."""
        buf = getattr(self._reader, "_buffer", None)
        if buf is not None:
            buf.clear()
        transport = self._writer.transport
        ser = getattr(transport, "serial", None)
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.reset_input_buffer()

    def bytes_waiting(self) -> int:
        """Bytes received and not read yet: the stream reader's buffer (filled by the transport's
        reads of up to 1 kB a loop iteration) and the OS's input queue behind it (TIOCINQ)."""
        buf = getattr(self._reader, "_buffer", None)
        n = len(buf) if buf is not None else 0
        ser = getattr(self._writer.transport, "serial", None)
        if ser is not None and not self._closed:
            with contextlib.suppress(Exception):  # a port that just went away reads as empty
                n += int(ser.in_waiting)
        return n

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._writer.close()
            except Exception:
                pass

    @property
    def is_open(self) -> bool:
        return not self._closed


class LoopbackPort:
    """One end of an in-memory serial link; create both ends with ``loopback_pair``."""

    def __init__(self, name: str) -> None:
        self.name = name
        self._rx: asyncio.Queue[bytes | None] = asyncio.Queue()
        self._peer: LoopbackPort | None = None
        self._closed = False
        self._pending = b""

    async def read(self, max_bytes: int = 4096) -> bytes:
        if self._pending:
            out, self._pending = self._pending[:max_bytes], self._pending[max_bytes:]
            return out
        if self._closed:
            raise SerialClosed(f"{self.name}: port is closed")
        data = await self._rx.get()
        if data is None:
            self._closed = True
            raise SerialClosed(f"{self.name}: peer closed")
        out, self._pending = data[:max_bytes], data[max_bytes:]
        return out

    def write(self, data: bytes) -> None:
        if self._closed or self._peer is None or self._peer._closed:
            raise SerialClosed(f"{self.name}: port is closed")
        if data:
            self._peer._rx.put_nowait(bytes(data))

    async def drain(self) -> None:
        await asyncio.sleep(0)

    def reset_input(self) -> None:
        self._pending = b""
        while not self._rx.empty():
            item = self._rx.get_nowait()
            if item is None:
                self._rx.put_nowait(None)
                break

    def bytes_waiting(self) -> int:
        queued: collections.deque[bytes | None] = self._rx._queue  # type: ignore[attr-defined]
        return len(self._pending) + sum(len(b) for b in queued if b is not None)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self._peer is not None:
                self._peer._rx.put_nowait(None)
            self._rx.put_nowait(None)

    @property
    def is_open(self) -> bool:
        return not self._closed


def loopback_pair(name: str = "loop") -> tuple[LoopbackPort, LoopbackPort]:
    a, b = LoopbackPort(name + ".a"), LoopbackPort(name + ".b")
    a._peer, b._peer = b, a
    return a, b


async def open_serial(port: str, baudrate: int, **kwargs) -> SerialPort:
    return await PySerialPort.open(port, baudrate, **kwargs)
