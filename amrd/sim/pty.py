"""Device side of a pseudo-terminal, for emulators (LiDAR, MCU UART).

The emulator owns the master; a driver opens the slave path exactly as it would open
/dev/ttyUSB0. Facts (rplidar-protocol.md §16): a fresh slave is in cooked mode, so it is put in
raw mode at once; reading the master gives EIO while no process holds the slave, so we keep a
slave fd open ourselves; a pty has no baud pacing, so emulators pace their own output.

``link`` gives the device a stable path (a symlink, like a udev rule's /dev/rplidar): after
``unplug()`` + ``replug()`` the pts number changes but the link follows.
"""

from __future__ import annotations

import asyncio
import errno
import os
import termios
import tty


class PtyDevice:
    def __init__(self, link: str | None = None) -> None:
        self.link = link
        self._master = -1
        self._slave_keep = -1
        self.slave_name = ""
        self._rx: asyncio.Queue[bytes] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._open()

    # --- lifetime ------------------------------------------------------------------------
    def _open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        # Raw on the master side too: no echo or CR/LF translation of what the device sends.
        tty.setraw(master, termios.TCSANOW)
        os.set_blocking(master, False)
        self._master, self._slave_keep = master, slave
        self.slave_name = os.ttyname(slave)
        if self.link:
            tmp = self.link + ".tmp"
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            os.symlink(self.slave_name, tmp)
            os.replace(tmp, self.link)

    @property
    def path(self) -> str:
        """The path a client should open (the stable link when there is one)."""
        return self.link or self.slave_name

    @property
    def is_open(self) -> bool:
        return self._master >= 0

    def attach(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Start delivering received bytes to ``read()`` (call from the event loop)."""
        self._loop = loop or asyncio.get_running_loop()
        self._rx = asyncio.Queue()
        self._loop.add_reader(self._master, self._on_readable)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return  # no client holds the slave right now
            raise
        if data and self._rx is not None:
            self._rx.put_nowait(data)

    async def read(self) -> bytes:
        """Next chunk the client wrote."""
        if self._rx is None:
            self.attach()
        assert self._rx is not None
        return await self._rx.get()

    def write(self, data: bytes) -> int:
        """Write what fits in the pty buffer now; returns the number of bytes taken.
        Like a real device, bytes the host does not read in time are lost, not queued forever."""
        if self._master < 0:
            return 0
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0
        except OSError as exc:
            if exc.errno in (errno.EIO, errno.EAGAIN):
                return 0
            raise

    def flush_input(self) -> None:
        if self._master >= 0:
            termios.tcflush(self._master, termios.TCIFLUSH)

    def unplug(self) -> None:
        """Close the pty: a client's reads fail as when a USB adapter is pulled."""
        if self._master >= 0:
            if self._loop is not None:
                try:
                    self._loop.remove_reader(self._master)
                except Exception:
                    pass
            for fd in (self._master, self._slave_keep):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._master = self._slave_keep = -1
        if self.link:
            try:
                os.unlink(self.link)
            except FileNotFoundError:
                pass

    def replug(self) -> None:
        """A new pty (new pts number); the stable link, if any, points at it again."""
        self.unplug()
        self._open()
        if self._loop is not None:
            self._loop.add_reader(self._master, self._on_readable)

    def close(self) -> None:
        self.unplug()

    def __enter__(self) -> PtyDevice:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
