"""The pty device and the real serial backend reading it."""

import asyncio
import os
import tempfile

import pytest

from amrd.drivers.serial import SerialClosed, loopback_pair, open_serial
from amrd.sim.pty import PtyDevice


async def test_serial_reads_pty_and_sees_unplug_and_replug():
    with tempfile.TemporaryDirectory() as d:
        dev = PtyDevice(link=os.path.join(d, "dev0"))
        try:
            dev.attach()
            port = await open_serial(dev.path, 256000)
            port.write(b"\xa5\x50")
            assert await asyncio.wait_for(dev.read(), 2) == b"\xa5\x50"
            assert dev.write(b"hello") == 5
            assert await asyncio.wait_for(port.read(16), 2) == b"hello"
            dev.unplug()
            with pytest.raises(SerialClosed):
                for _ in range(10):
                    await asyncio.wait_for(port.read(16), 2)
            port.close()
            dev.replug()
            port2 = await open_serial(dev.path, 256000)
            dev.write(b"again")
            assert await asyncio.wait_for(port2.read(16), 2) == b"again"
            port2.close()
        finally:
            dev.close()


async def test_loopback_pair_delivers_and_closes():
    a, b = loopback_pair()
    a.write(b"abc")
    assert await asyncio.wait_for(b.read(2), 1) == b"ab"
    assert await asyncio.wait_for(b.read(2), 1) == b"c"
    a.close()
    with pytest.raises(SerialClosed):
        await asyncio.wait_for(b.read(), 1)
