"""RPLIDAR A-series driver over a ``SerialPort`` (a USB UART on the robot, a pty in simulation).

Layers:
  ``RPLidarLink``          request/answer over one open port: descriptors found and validated in
                           whatever arrives (stale scan bytes, the RESET banner), every command of
                           the protocol, scan start.
  ``RevolutionAssembler``  pure: decoded samples -> one ``LaserScan`` per revolution, in the
                           robot's convention (counter-clockwise radians in the laser frame; the
                           device is clockwise), invalid points dropped, sorted by angle, stamped
                           from the daemon Clock with per-point time offsets.
  ``RPLidarDriver``        the device lifecycle: open, STOP, GET_INFO, health check (Error ->
                           RESET, up to ``health_error_resets`` times, then give up with a clear
                           state), scan-mode enumeration, motor PWM, start the configured mode,
                           stream scans, and reconnect with backoff when the device disappears.

``RPLidarDriver`` implements ``amrd.drivers.lidar.LidarDriver`` (``lidar.driver: rplidar``, the
default). In simulation it runs against the emulator's pty, so the code that runs is the code
that runs on the robot.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncGenerator, AsyncIterator, Awaitable, Callable
from typing import TypeVar

import numpy as np

from ..clock import Clock
from ..config.lidar import LidarConfig
from ..messages import LaserScan
from ..protocol import rplidar as P
from .lidar import (  # noqa: F401 - the errors are part of this driver's interface too
    LidarDriver,
    LidarError,
    LidarHealthError,
    LidarModeError,
    LidarStatus,
    LidarTimeout,
)
from .serial import SerialClosed, SerialPort, open_serial

T = TypeVar("T")


async def _within(aw: Awaitable[T], timeout_s: float) -> T:
    """``await aw`` for at most ``timeout_s`` wall seconds (``TimeoutError`` after that).

    Not ``asyncio.wait_for``: on Python 3.11 it *swallows a cancellation* that arrives in the
    same loop iteration in which the awaited read completes (it returns the data instead,
    CPython gh-86296, fixed in 3.12). A scan stream completes a read every few milliseconds, so a
    cancelled ``run()`` of the lidar service kept scanning until the supervisor's stop timeout.
    ``asyncio.timeout`` tells its own cancellation from an outside one and re-raises the latter.
    """
    async with asyncio.timeout(timeout_s):
        return await aw


# --------------------------------------------------------------------------------------------
# Revolution assembly (pure numerics)


def device_to_laser_angle(angle_q6: np.ndarray) -> np.ndarray:
    """Device clockwise degrees x 64 -> laser-frame counter-clockwise radians in (-pi, pi]."""
    a = -(np.asarray(angle_q6, dtype=np.float64) * (math.pi / (180.0 * 64.0)))
    w = np.mod(a + math.pi, 2.0 * math.pi)
    w = np.where(w <= 0.0, w + 2.0 * math.pi, w)
    return w - math.pi


class RevolutionAssembler:
    """Splits decoded samples into revolutions at the start flags and builds ``LaserScan``s.

    Sample times: the newest sample of a batch whose last byte arrived at ``t_rx`` was measured
    ``latency_s`` earlier (its wire time; capsule formats also hold a capsule back until its
    successor arrives); samples are ``sample_period_s`` apart. The driver gives as ``t_rx`` the
    newest byte's arrival less the device time of the bytes still waiting behind the batch (a
    backlog after a stall is as old as the device's pace says). Reception
    times jitter with OS buffering, so the estimate follows the device's sample clock (previous
    batch + N periods), bounded by the reception time, and jumps to the reception time after a
    gap of more than 50 ms (a lost stretch of data, or a device clock running fast). Sample times
    only ever increase (see ``_times`` for a reader stall followed by its backlog).
    """

    MAX_SAMPLES = 200_000  # a revolution without a start flag for this long is dropped

    def __init__(self, sample_period_s: float, min_range_m: float, max_range_m: float,
                 min_points: int, latency_s: float, frame_id: str) -> None:
        if not sample_period_s > 0:
            raise ValueError(f"sample period must be > 0 s, got {sample_period_s!r}")
        self.T = float(sample_period_s)
        self.min_range_m = float(min_range_m)
        self.max_range_m = float(max_range_m)
        self.min_points = int(min_points)
        self.latency_s = float(latency_s)
        self.frame_id = frame_id
        self._parts: list[tuple[np.ndarray, ...]] = []
        self._count = 0
        self._started = False
        self._t_last: float | None = None
        self._rev_t0: float | None = None
        self.short_revolutions = 0
        self.dropped_overlong = 0

    def reset(self) -> None:
        self._parts.clear()
        self._count = 0
        self._started = False
        self._t_last = None
        self._rev_t0 = None

    def _times(self, n: int, t_rx: float) -> np.ndarray:
        t_est = t_rx - self.latency_s
        t_prev = self._t_last
        if t_prev is not None:
            cont = t_prev + n * self.T
            if t_est - cont < 0.05:  # continuity holds (no gap of more than 50 ms)
                t_est = min(t_est, cont)
            t_est = max(t_est, t_prev + n * 1e-6)
        self._t_last = t_est
        times = t_est - (n - 1 - np.arange(n)) * self.T
        if t_prev is not None and times[0] <= t_prev:
            # A reader stalled over 50 ms took its first batch after the stall for a gap in the data
            # and stamped it late; the backlog behind it arrives at once, with a reception bound
            # before that stamp. Time must not run backwards (the scan matcher refuses an older
            # scan), so this batch is spread between the last stamped sample and the bound: the
            # estimate is back on the bound at once and the backlog's point times are approximate.
            times = t_prev + (t_est - t_prev) * (np.arange(n) + 1) / n
        return times

    def push(self, m: P.Measurements, t_rx: float) -> list[LaserScan]:
        n = len(m)
        if n == 0:
            return []
        t = self._times(n, t_rx)
        out: list[LaserScan] = []
        starts = set(np.flatnonzero(m.start).tolist())
        cuts = sorted(starts | {0, n})
        for a, b in zip(cuts[:-1], cuts[1:]):
            if a in starts:  # a revolution begins at sample a: the previous one is complete
                if self._started:
                    scan = self._finish(float(t[a]))
                    if scan is not None:
                        out.append(scan)
                self._started = True
                self._rev_t0 = float(t[a])
            if self._started:
                self._parts.append((m.angle_q6[a:b], m.dist_q2[a:b], m.quality[a:b], t[a:b]))
                self._count += b - a
                if self._count > self.MAX_SAMPLES:
                    self.dropped_overlong += 1
                    self._parts.clear()
                    self._count = 0
                    self._started = False
        return out

    def _finish(self, t_next: float) -> LaserScan | None:
        parts, self._parts, self._count = self._parts, [], 0
        if not parts or self._rev_t0 is None:
            return None
        q6 = np.concatenate([p[0] for p in parts])
        dq2 = np.concatenate([p[1] for p in parts])
        qual = np.concatenate([p[2] for p in parts])
        ts = np.concatenate([p[3] for p in parts])
        stamp = self._rev_t0
        rng = dq2.astype(np.float64) / 4000.0
        valid = (dq2 > 0) & (qual > 0) & (rng >= self.min_range_m) & (rng <= self.max_range_m)
        if int(valid.sum()) < self.min_points:
            self.short_revolutions += 1
            return None
        ang = device_to_laser_angle(q6[valid])
        order = np.argsort(ang, kind="stable")
        return LaserScan(
            stamp=stamp,
            frame_id=self.frame_id,
            angle=ang[order].astype(np.float32),
            range=rng[valid][order].astype(np.float32),
            quality=qual[valid][order].astype(np.uint8),
            time_offset=(ts[valid][order] - stamp).astype(np.float32),
            range_min=self.min_range_m,
            range_max=self.max_range_m,
            scan_time=max(0.0, t_next - stamp),
        )


# --------------------------------------------------------------------------------------------
# Request / answer over one port

_EXPECTED_LEN: dict[int, int] = {P.AnsType.DEVINFO: 20, P.AnsType.HEALTH: 3, P.AnsType.SAMPLERATE: 4}


class RPLidarLink:
    """Commands over an open port. Timeouts are in Clock seconds (the emulator runs on the Clock)."""

    def __init__(self, port: SerialPort, clock: Clock, config: LidarConfig) -> None:
        """``config``: the ``lidar`` section (``command_timeout_s``, ``stop_settle_s``)."""
        self.port = port
        self.clock = clock
        self.timeout_s = float(config.command_timeout_s)
        self.stop_settle_s = float(config.stop_settle_s)
        self._rx = bytearray()
        self.skipped_bytes = 0

    async def _read_more(self, deadline_wall: float) -> None:
        left = deadline_wall - time.monotonic()
        if left <= 0:
            raise LidarTimeout(f"{self.port.name}: no answer within {self.timeout_s:g} s")
        try:
            self._rx += await _within(self.port.read(4096), left)
        except TimeoutError:
            raise LidarTimeout(f"{self.port.name}: no answer within {self.timeout_s:g} s") from None

    def send(self, packet: bytes) -> None:
        self.port.write(packet)

    async def request(self, packet: bytes, expect_type: int, timeout_s: float | None = None,
                      stream: bool = False) -> tuple[P.Descriptor, bytes]:
        """Send and wait for the descriptor of ``expect_type`` (others are skipped, as SDK 2.x
        does); for a single answer, also its payload. A stream's first bytes stay buffered."""
        self.send(packet)
        await self.port.drain()
        deadline = time.monotonic() + self.clock.clock_to_wall(timeout_s or self.timeout_s)
        while True:
            i = P.find_descriptor(self._rx)
            if i < 0 or len(self._rx) < i + P.DESCRIPTOR_SIZE:
                keep = max(0, len(self._rx) - 1) if i < 0 else i
                self.skipped_bytes += keep
                del self._rx[:keep]
                await self._read_more(deadline)
                continue
            d = P.Descriptor.decode(bytes(self._rx[i:i + P.DESCRIPTOR_SIZE]))
            if not self._plausible(d, expect_type, stream):
                self.skipped_bytes += i + 1  # an A5 5A inside other data: keep looking after it
                del self._rx[:i + 1]
                continue
            self.skipped_bytes += i
            del self._rx[:i + P.DESCRIPTOR_SIZE]
            if stream:
                return d, b""
            while len(self._rx) < d.length:
                await self._read_more(deadline)
            payload = bytes(self._rx[:d.length])
            del self._rx[:d.length]
            if d.data_type == expect_type:
                return d, payload

    @staticmethod
    def _plausible(d: P.Descriptor, expect_type: int, stream: bool) -> bool:
        if stream:
            try:
                st = P.StreamType.from_answer_type(d.data_type)
            except P.RPLidarProtocolError:
                return False
            return d.data_type == expect_type and d.send_mode == P.SendMode.MULTI and d.length == st.packet_size
        if d.send_mode != P.SendMode.SINGLE or d.length > 1024:
            return False
        want = _EXPECTED_LEN.get(d.data_type)
        if d.data_type == expect_type:
            return want is None or d.length == want
        return want is not None and d.length == want  # a known answer of another type: skip it whole

    def bytes_waiting(self) -> int:
        """Bytes received and not handed out yet (this link's buffer and the port's)."""
        return len(self._rx) + self.port.bytes_waiting()

    def take_buffered(self) -> bytes:
        out = bytes(self._rx)
        self._rx.clear()
        return out

    async def read_stream(self, timeout_s: float) -> bytes:
        if self._rx:
            return self.take_buffered()
        try:
            return await _within(self.port.read(8192), self.clock.clock_to_wall(timeout_s))
        except TimeoutError:
            raise LidarTimeout(f"{self.port.name}: no scan data for {timeout_s:g} s") from None

    async def flush(self, settle_s: float) -> None:
        """Let bytes in flight arrive, then drop everything buffered."""
        await self.clock.sleep(settle_s)
        self.port.reset_input()
        await asyncio.sleep(0)
        self.port.reset_input()
        self._rx.clear()

    # --- commands ------------------------------------------------------------------------
    async def stop(self) -> None:
        self.send(P.encode_request(P.Cmd.STOP))
        await self.port.drain()
        await self.flush(self.stop_settle_s)

    async def reset(self, settle_s: float) -> bytes:
        """RESET, then drain the ASCII banner (§11); returns what was drained."""
        self.send(P.encode_request(P.Cmd.RESET))
        await self.port.drain()
        drained = bytearray(self.take_buffered())
        deadline = time.monotonic() + self.clock.clock_to_wall(settle_s)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                drained += await _within(self.port.read(4096), left)
            except TimeoutError:
                break
        self.port.reset_input()
        return bytes(drained)

    async def get_info(self) -> P.DeviceInfo:
        _, payload = await self.request(P.encode_request(P.Cmd.GET_INFO), P.AnsType.DEVINFO)
        return P.DeviceInfo.decode_payload(payload)

    async def get_health(self) -> P.HealthInfo:
        _, payload = await self.request(P.encode_request(P.Cmd.GET_HEALTH), P.AnsType.HEALTH)
        return P.HealthInfo.decode_payload(payload)

    async def get_samplerate(self) -> P.SampleRate:
        _, payload = await self.request(P.encode_request(P.Cmd.GET_SAMPLERATE), P.AnsType.SAMPLERATE)
        return P.SampleRate.decode_payload(payload)

    async def get_conf(self, conf_type: int, mode: int | None = None) -> bytes:
        _, payload = await self.request(P.request_get_conf(conf_type, mode), P.AnsType.GET_LIDAR_CONF)
        return P.decode_conf_payload(payload, conf_type)

    async def get_acc_board_flag(self) -> int:
        _, payload = await self.request(P.request_acc_board_flag(), P.AnsType.ACC_BOARD_FLAG)
        return P.decode_acc_board_flag(payload)

    async def set_motor_pwm(self, pwm: int) -> None:
        self.send(P.request_motor_pwm(pwm))
        await self.port.drain()

    async def scan_modes(self, info: P.DeviceInfo) -> tuple[list[P.ScanMode], int]:
        """(modes, typical id). Firmware < 1.24 has no GET_LIDAR_CONF: Standard (+ Express >= 1.17)."""
        if info.firmware >= 0x0118:
            C = P.ConfType
            count = P.conf_u16(await self.get_conf(C.SCAN_MODE_COUNT), "scan mode count")
            typical = P.conf_u16(await self.get_conf(C.SCAN_MODE_TYPICAL), "typical scan mode")
            modes = []
            for i in range(count):
                us = P.conf_u32(await self.get_conf(C.SCAN_MODE_US_PER_SAMPLE, i), f"mode {i} us/sample")
                dist = P.conf_u32(await self.get_conf(C.SCAN_MODE_MAX_DISTANCE, i), f"mode {i} max distance")
                ans = P.conf_u8(await self.get_conf(C.SCAN_MODE_ANS_TYPE, i), f"mode {i} answer type")
                name = P.conf_name(await self.get_conf(C.SCAN_MODE_NAME, i))
                modes.append(P.ScanMode(i, name, us, dist, ans))
            return modes, typical
        rate = await self.get_samplerate() if info.firmware >= 0x0111 else P.SampleRate(500, 0)
        modes = [P.ScanMode(0, "Standard", rate.standard_us * 256, 12 * 256, P.AnsType.MEASUREMENT)]
        if info.firmware >= 0x0111:
            modes.append(P.ScanMode(0, "Express", rate.express_us * 256, 12 * 256, P.AnsType.CAPSULED))
        return modes, 0

    async def start_scan(self, mode: P.ScanMode) -> P.Descriptor:
        if mode.answer_type == P.AnsType.MEASUREMENT:
            packet = P.encode_request(P.Cmd.SCAN)
        else:
            packet = P.request_express_scan(mode.id)
        d, _ = await self.request(packet, mode.answer_type, stream=True)
        return d


def select_mode(modes: list[P.ScanMode], typical: int, wanted: str) -> P.ScanMode:
    """The configured mode by name (case-insensitive) or 'typical'; a clear error otherwise."""
    usable = [m for m in modes if m.answer_type in (0x81, 0x82, 0x84, 0x85)]
    if wanted.lower() == "typical":
        for m in usable:
            if m.id == typical:
                return m
        raise LidarModeError(f"the device's typical scan mode {typical} is not one this driver decodes")
    for m in usable:
        if m.name.lower() == wanted.lower():
            return m
    names = ", ".join(f"{m.name} (id {m.id}, 0x{m.answer_type:02X})" for m in modes)
    raise LidarModeError(f"lidar.scan_mode {wanted!r} is not offered by the device; it has: {names}")


# --------------------------------------------------------------------------------------------
# The driver

PortOpener = Callable[[str, int], Awaitable[SerialPort]]


class RPLidarDriver(LidarDriver):
    """Yields one ``LaserScan`` per revolution from ``config.port``, surviving unplug/replug."""

    def __init__(self, config: LidarConfig, clock: Clock, open_port: PortOpener = open_serial, *, log=None) -> None:
        super().__init__(config, clock, log=log)
        self.open_port = open_port
        self.info: P.DeviceInfo | None = None
        self.modes: list[P.ScanMode] = []
        self.mode: P.ScanMode | None = None
        self._port: SerialPort | None = None
        self._closed = False
        self._resumed_pending = False
        self._down_reason = ""
        self._last_stamp: float | None = None

    @staticmethod
    def warm_up() -> None:
        P.warm_up()

    def _log(self, event: str, **kw) -> None:
        if self.log is not None:
            self.log.info(event, **kw)

    async def scans(self) -> AsyncGenerator[LaserScan, None]:
        """Run the device and yield scans. Link loss -> reconnect with backoff (forever); a device
        that stays in Error, or a scan mode it does not have, raises (the service reports it)."""
        cfg = self.config
        backoff = cfg.reconnect_initial_s
        first = True
        while not self._closed:
            if not first:
                await self.clock.sleep(backoff)
                backoff = min(backoff * 2.0, cfg.reconnect_max_s)
            first = False
            self.status.state = "connecting"
            try:
                port = await self.open_port(cfg.port, cfg.baudrate)
            except SerialClosed as exc:
                self.status.open_failures += 1
                self._lost(str(exc))
                continue
            self._port = port
            link = RPLidarLink(port, self.clock, cfg)
            try:
                async for scan in self._session(link):
                    backoff = cfg.reconnect_initial_s
                    yield scan
            except (SerialClosed, LidarTimeout, P.RPLidarProtocolError) as exc:
                self.status.link_losses += 1
                self._resumed_pending = True
                self._lost(str(exc))
            finally:
                await self._shutdown(link)
                self._port = None

    def _lost(self, why: str) -> None:
        # log the transition (and a changed reason), not every retry of a device that stays away
        if why != self._down_reason:
            self._log("lidar_link_lost", reason=why)
            self._down_reason = why
        self.status.state = "disconnected"
        self.status.last_error = why
        self.status.rate_hz = 0.0
        self._last_stamp = None

    async def _shutdown(self, link: RPLidarLink) -> None:
        port = link.port
        if port.is_open:
            try:
                link.send(P.encode_request(P.Cmd.STOP))
                link.send(P.request_motor_pwm(0))
                await _within(port.drain(), 0.5)
            except (TimeoutError, SerialClosed, OSError):
                pass
        port.close()

    async def _open_device(self, link: RPLidarLink) -> P.DeviceInfo:
        cfg = self.config
        await link.stop()  # the device may still be streaming from an earlier session
        last: Exception | None = None
        for _ in range(cfg.info_retries):
            try:
                return await link.get_info()
            except LidarTimeout as exc:  # still booting (banner not out yet): poll again
                last = exc
                await link.flush(cfg.stop_settle_s)
        raise LidarTimeout(f"{link.port.name}: GET_INFO unanswered after {cfg.info_retries} tries ({last})")

    async def _check_health(self, link: RPLidarLink) -> P.HealthInfo:
        cfg = self.config
        h = await link.get_health()
        resets = 0
        while h.status is P.HealthStatus.ERROR:
            self.status.health, self.status.health_code = "Error", h.error_code
            if resets >= cfg.health_error_resets:
                self.status.state = "health_error"
                raise LidarHealthError(
                    f"device reports Error (protection stop), code 0x{h.error_code:04X}, "
                    f"still after {resets} RESET(s); giving up")
            resets += 1
            self.status.resets += 1
            self.status.state = "resetting"
            self._log("lidar_reset", reason="health Error", code=h.error_code, attempt=resets)
            await link.reset(cfg.reset_settle_s)
            await self._open_device(link)
            h = await link.get_health()
        self.status.health, self.status.health_code = h.status.name.capitalize(), h.error_code
        return h

    async def _session(self, link: RPLidarLink) -> AsyncIterator[LaserScan]:
        cfg, st = self.config, self.status
        st.state = "starting"
        info = await self._open_device(link)
        self.info = info
        st.model, st.firmware, st.hardware, st.serial = info.model_name, info.firmware_str, info.hardware, info.serial_hex
        await self._check_health(link)
        self.modes, typical = await link.scan_modes(info)
        try:
            mode = select_mode(self.modes, typical, cfg.scan_mode)
        except LidarModeError:
            st.state = "mode_error"
            raise
        self.mode = mode
        st.mode = mode.name
        try:
            pwm_ok = bool(await link.get_acc_board_flag() & P.ACC_BOARD_FLAG_MOTOR_CTRL)
        except LidarTimeout:
            pwm_ok = True  # no accessory board answer: an A3 still takes SET_MOTOR_PWM
        if pwm_ok:
            await link.set_motor_pwm(cfg.motor_pwm)
        desc = await link.start_scan(mode)
        stream = P.StreamType.from_answer_type(desc.data_type)
        decoder = P.make_stream_decoder(stream)
        # Age of the newest sample when its bytes are complete: one sample period (it is sent
        # after it is measured), the packet's wire time, and for capsules the whole next capsule
        # (a capsule is decoded only when its successor has arrived).
        wire_s = stream.packet_size * 10.0 / cfg.baudrate
        hold = 0 if stream is P.StreamType.STANDARD else stream.samples_per_packet
        latency = (hold + 1) * mode.sample_period_s + wire_s
        # The device's own pace: its stream carries packet_size bytes per samples_per_packet
        # samples. Bytes still waiting behind a read were measured after the ones read, at this
        # pace, up to the newest byte, which has just arrived: after a stall of this process the
        # backlog is stamped by the device's timing, counting back from the newest byte, and
        # keeps its true age (stamped at their reception, a backlog's revolutions all looked fresh).
        device_bytes_per_s = stream.packet_size / (stream.samples_per_packet * mode.sample_period_s)
        asm = RevolutionAssembler(mode.sample_period_s, cfg.min_range_m, cfg.max_range_m,
                                  cfg.min_points_per_scan, latency, cfg.frame_id)
        self._log("lidar_scanning", model=info.model_name, firmware=info.firmware_str, mode=mode.name,
                  answer_type=f"0x{desc.data_type:02X}")
        st.state = "scanning"
        st.last_error = ""
        self._down_reason = ""
        if self._resumed_pending:
            st.reconnects += 1
            self._resumed_pending = False
        if st.health == "Warning":
            self._log("lidar_health_warning", code=st.health_code)
        base_good, base_bad, base_disc = st.good_packets, st.bad_packets, st.discarded_bytes
        while not self._closed:
            data = await link.read_stream(cfg.read_timeout_s)
            t_newest = self.clock.now()
            t_rx = t_newest - link.bytes_waiting() / device_bytes_per_s  # when the last byte of data arrived
            m = decoder.feed(data)
            st.good_packets = base_good + decoder.good
            st.bad_packets = base_bad + decoder.bad
            st.discarded_bytes = base_disc + decoder.discarded_bytes
            for scan in asm.push(m, t_rx):
                st.revolutions += 1
                st.points += len(scan.range)
                if self._last_stamp is not None and scan.stamp > self._last_stamp:
                    r = 1.0 / (scan.stamp - self._last_stamp)
                    st.rate_hz = r if st.rate_hz == 0.0 else 0.8 * st.rate_hz + 0.2 * r
                self._last_stamp = scan.stamp
                yield scan
            st.short_revolutions = asm.short_revolutions

    async def close(self) -> None:
        """Stop scanning and the motor, close the port."""
        self._closed = True
        port = self._port
        if port is not None and port.is_open:
            await self._shutdown(RPLidarLink(port, self.clock, self.config))
        self.status.state = "closed"
