"""``uart_reader``: decodes the MCU's UART feedback (seed Table 3.2) and publishes the frames of
each read of the port as one ``McuFeedback`` on ``mcu/feedback`` (the MCU sends all its frames
back to back each feedback period, so one message a period, as a robot driver publishes one
odometry message per serial packet; a read holding two periods gives two messages, split where a
frame repeats). One message instead of one per frame: a bus message costs the same transmit work
whatever its size, and the 13 frames at 50 Hz were most of the daemon's messages.

The port is ``mcu.uart.port`` (in simulation the sim world passes the emulator's pty path in
``extras["mcu_uart_port"]``). When the device goes away the service degrades, drops the partial
frame and reopens the port with exponential backoff (``mcu.uart.reconnect_min_s`` doubling up to
``reconnect_max_s``). Health: frames (good), bad_frames, skipped_bytes, connects, disconnects,
open_failures, and frames per message name.
"""

from __future__ import annotations

from ..drivers.serial import SerialClosed, SerialPort, open_serial
from ..messages.types import McuFeedback
from ..protocol.uart_frames import UartFrameDecoder, group_frames
from ..service import Service

NO_FRAME_WARNING_S = 2.0  # bytes without a single valid frame for this long degrade the health


class UartReaderService(Service):
    kind = "uart_reader"

    async def start(self) -> None:
        u = self.config.mcu.uart
        self.port_path: str = self.ctx.extras.get("mcu_uart_port") or u.port
        self.baudrate = u.baudrate
        self.decoder = UartFrameDecoder(u.start_sequence, u.checksum)
        self._port: SerialPort | None = None
        self.health.set("port", self.port_path)
        for key in ("frames", "bad_frames", "skipped_bytes", "connects", "disconnects", "open_failures"):
            self.health.set(key, 0)

    def _sync_counters(self) -> None:
        c = self.decoder.counters
        self.health.set("frames", c.good)
        self.health.set("bad_frames", c.bad)
        self.health.set("skipped_bytes", c.skipped_bytes)

    async def run(self) -> None:
        u = self.config.mcu.uart
        backoff = u.reconnect_min_s
        while True:
            try:
                port = await open_serial(self.port_path, self.baudrate)
            except SerialClosed as exc:
                self.health.inc("open_failures")
                self.health.degrade(f"cannot open {self.port_path}: {exc}")
                await self.clock.sleep(backoff)
                backoff = min(backoff * 2.0, u.reconnect_max_s)
                continue
            self._port = port
            backoff = u.reconnect_min_s
            self.decoder.reset()
            self.health.inc("connects")
            self.health.recover()
            self.log.info("uart_open", port=self.port_path, baudrate=self.baudrate)
            last_good = self.clock.now()
            try:
                while True:
                    data = await port.read(4096)
                    frames = self.decoder.feed(data)
                    now = self.clock.now()
                    if not frames and now - last_good > NO_FRAME_WARNING_S:
                        # bytes keep arriving but none frames: a wrong baud rate, start sequence
                        # or checksum setting, more likely than a broken MCU
                        self.health.degrade(
                            f"{self.port_path}: bytes arrive but no valid frame for {now - last_good:.1f} s "
                            f"(check mcu.uart.baudrate, start_sequence and checksum against the MCU)"
                        )
                    if frames:
                        if now - last_good > NO_FRAME_WARNING_S:
                            self.health.recover()
                        last_good = now
                        for f in frames:
                            self.health.inc(f"frames_{f.name}")
                        for group in group_frames(frames):
                            self.bus.publish("mcu/feedback", McuFeedback(stamp=now, frames=group))
                    self._sync_counters()
            except SerialClosed as exc:
                self.health.inc("disconnects")
                self.health.degrade(f"{self.port_path} went away: {exc}")
                self.log.warning("uart_lost", port=self.port_path, error=str(exc))
            finally:
                port.close()
                self._port = None
                self._sync_counters()

    async def stop(self) -> None:
        if getattr(self, "_port", None) is not None:
            self._port.close()  # type: ignore[union-attr]
            self._port = None
