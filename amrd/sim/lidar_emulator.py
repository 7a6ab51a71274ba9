"""An emulated RPLIDAR A3 on a pseudo-terminal, speaking the wire protocol of
``amrd.protocol.rplidar`` (the same package the driver decodes with), so the real driver -- or any
third-party client -- reads it exactly as it would read /dev/ttyUSB0.

What it does as the A3 does (rplidar-protocol.md):
  * GET_INFO (model 0x31 A3M1, firmware 1.29, hardware 6), GET_HEALTH (settable for tests:
    Good / Warning / Error = protection stop, which refuses scans until RESET), GET_SAMPLERATE,
    GET_LIDAR_CONF for the five A3 modes of §12 (4-, 6- and 36-byte request forms),
    GET_ACC_BOARD_FLAG (motor PWM supported), SET_MOTOR_PWM, STOP, RESET (reboot: requests are
    ignored for ``reset_boot_s``, then the ASCII start-up banner, motor stopped);
  * SCAN (standard nodes; FORCE_SCAN too), EXPRESS_SCAN mode 0/1 -> legacy capsules (0x82),
    modes 2/3/4 -> ultra capsules (0x84); a new request ends a running scan (SET_MOTOR_PWM and
    GET_ACC_BOARD_FLAG do not); no scan data until the motor has spun up;
  * output paced to the link (``baudrate``, 10 bits per byte) and to the mode's sample period,
    both in Clock time (so ``--time-scale`` speeds the device up with the world); bytes the
    client does not read in time are lost, as on a real link (the pty buffer fills, writes fail).

It does not ray cast: the world supplies ``scan_source(bearings_rad, t) -> true ranges (m)``
(laser frame, counter-clockwise, ``np.inf`` = no hit), called once per packet batch with the
time of those samples. The emulator applies the A3 sensor model of ``config.sim.lidar`` (range
limits, distance-banded Gaussian noise, dropouts, a blind sector; seeded) and chooses raw capsule
angles so that the angle a client *decodes* equals the bearing it sampled (§8.3): for capsule
modes the decoded angle depends on the measured distance (optical-offset compensation), so the
bearing is found by a short fixed-point iteration per sample.

The device is left-handed (clockwise degrees, §13): a laser-frame bearing b (CCW, rad) is the
device angle ``-degrees(b) mod 360``.

The head turns at ``scan_rate_hz`` whenever SET_MOTOR_PWM is non-zero, after ``motor_spin_up_s``
(the A3 regulates its own speed; the PWM value is not mapped to a rate). Standard nodes carry a
quality that falls with distance (60 - 1.5/m, at least 10, raw 6-bit scale).

Capsule modes measure one capsule ahead (ultra predict2 of a capsule's last cabin needs the next
capsule's first distance, §8.2), so ``scan_source`` may be asked about a time up to one capsule
(about 6 ms) after ``clock.now()``. A client whose line speed is not ``baudrate`` (read from the
pty with TCGETS2) is not understood, as a real A3 would not understand it.

``amrd emulate lidar`` (``amrd.cli.emulate_lidar``) runs one alone on a scene of
``amrd.sim.lidar_scenes``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import fcntl
import math
import struct
from collections.abc import Callable

import numpy as np
from numba import njit

from ..clock import Clock
from ..config.sim import SimLidarConfig
from ..protocol import rplidar as P
from .pty import PtyDevice

ScanSource = Callable[[np.ndarray, float], np.ndarray]

# --------------------------------------------------------------------------------------------
# Device identity (§4.2, §12)

A3_INFO = P.DeviceInfo(model=0x31, firmware_major=1, firmware_minor=29, hardware=6,
                       serial=bytes.fromhex("A3E1A3E1C0DEC0DE5AA55AA501234567"))

A3_MODES: tuple[P.ScanMode, ...] = (
    P.ScanMode(0, "Standard", 252 * 256, 25 * 256, P.AnsType.MEASUREMENT),
    P.ScanMode(1, "Express", 126 * 256, 25 * 256, P.AnsType.CAPSULED),
    P.ScanMode(2, "Boost", 63 * 256, 25 * 256, P.AnsType.ULTRA_CAPSULED),
    P.ScanMode(3, "Sensitivity", 63 * 256, 25 * 256, P.AnsType.ULTRA_CAPSULED),
    P.ScanMode(4, "Stability", 100 * 256, 25 * 256, P.AnsType.ULTRA_CAPSULED),
)
A3_TYPICAL_MODE = 3

_TCGETS2 = 0x802C542A  # struct termios2: 4 x u32 flags, c_line, c_cc[19], c_ispeed, c_ospeed
_TERMIOS2_SIZE = 44

STANDARD_NODES_PER_BATCH = 16  # pacing unit in standard mode (~4 ms of nodes)
MAX_DIST_MM = {P.StreamType.STANDARD: 16383, P.StreamType.EXPRESS: 16383, P.StreamType.ULTRA: 28656}
_ANGLE_ITERATIONS = 3


# --------------------------------------------------------------------------------------------
# Pure numerics: the sensor model and the packet generator (no I/O, no asyncio)


@njit(cache=True, nogil=True)
def _measure_kernel(true_m, bearings, z, drop, rmin, rmax, pct_near, pct_mid, pct_far,
                    blind_c, blind_half, max_mm, out_mm):
    two_pi = 2.0 * math.pi
    for i in range(true_m.shape[0]):
        r = true_m[i]
        out_mm[i] = 0
        if not np.isfinite(r) or r < rmin or r > rmax or drop[i]:
            continue
        if blind_half > 0.0:
            d = (bearings[i] - blind_c + math.pi) % two_pi - math.pi
            if abs(d) <= blind_half:
                continue
        pct = pct_near if r <= 3.0 else (pct_mid if r <= 5.0 else pct_far)
        mm = np.rint(r * (1.0 + pct * 0.01 * z[i]) * 1000.0)
        if mm >= 1.0 and mm <= max_mm:
            out_mm[i] = np.int64(mm)


class SensorModel:
    """A3 measurement model: range limits, banded noise, dropouts, blind sector (seeded).

    Noise is Gaussian with a standard deviation of ``noise_pct_*`` percent of the true range, by
    band (<= 3 m, 3-5 m, beyond); a sample returns nothing (0) when there is no hit, it is out of
    [range_min_m, range_max_m], it drops out, or it lies in the blind sector.
    """

    def __init__(self, cfg: SimLidarConfig, rng: np.random.Generator) -> None:
        self.cfg = cfg
        self.rng = rng

    def draw(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample randomness, drawn once so the angle iteration converges deterministically."""
        return self.rng.standard_normal(n), self.rng.random(n) < self.cfg.dropout_prob

    def measure_mm(self, true_m: np.ndarray, bearings: np.ndarray, z: np.ndarray, drop: np.ndarray, max_mm: int) -> np.ndarray:
        c = self.cfg
        out = np.empty(len(true_m), dtype=np.int64)
        _measure_kernel(np.ascontiguousarray(true_m, dtype=np.float64), np.ascontiguousarray(bearings, dtype=np.float64),
                        np.ascontiguousarray(z, dtype=np.float64), np.ascontiguousarray(drop, dtype=np.bool_),
                        c.range_min_m, c.range_max_m, c.noise_pct_near, c.noise_pct_mid, c.noise_pct_far,
                        c.blind_sector_center_rad, 0.5 * c.blind_sector_width_rad, float(max_mm), out)
        return out


def warm_up() -> None:
    """Compile (or load from cache) the emulator's and the protocol's kernels."""
    sm = SensorModel(SimLidarConfig(), np.random.default_rng(0))
    sm.measure_mm(np.ones(2), np.zeros(2), np.zeros(2), np.zeros(2, bool), 100)
    P.ultra_offsets_q16(np.zeros(2, np.int64))
    P.warm_up()


def device_deg_to_laser_rad(deg: np.ndarray) -> np.ndarray:
    """Clockwise device degrees -> counter-clockwise laser radians in (-pi, pi]."""
    a = -np.deg2rad(np.asarray(deg, dtype=np.float64))
    w = np.mod(a + math.pi, 2 * math.pi)
    w = np.where(w <= 0.0, w + 2 * math.pi, w)
    return w - math.pi


@dataclasses.dataclass
class _Capsule:
    start_q6: int
    dist_mm: np.ndarray
    dtheta_q3: np.ndarray | None  # legacy only
    new_stream: bool
    t_end: float


class PacketGenerator:
    """Produces the measurement stream of one scan mode, packet by packet, in sample time.

    ``next_packet()`` returns ``(t_complete, bytes)``: the Clock time at which the device has the
    packet ready to send. Pure: the world is reached only through ``source``.
    """

    def __init__(self, mode: P.ScanMode, cfg: SimLidarConfig, source: ScanSource, sensor: SensorModel,
                 t0: float, phase_deg: float, rotating: bool = True,
                 on_samples: Callable[[np.ndarray, np.ndarray, np.ndarray, float], None] | None = None) -> None:
        self.mode = mode
        self.stream = mode.stream_type
        if self.stream is P.StreamType.DENSE:
            raise ValueError("the A3 has no dense-capsule mode")
        self.cfg = cfg
        self.source = source
        self.sensor = sensor
        self.T = mode.sample_period_s
        self.rate_hz = cfg.scan_rate_hz if rotating else 0.0
        self.t0 = t0
        self.phase0 = phase_deg
        self.k = 0  # index of the next sample to measure
        self.on_samples = on_samples
        self._pending: _Capsule | None = None
        self._first = True
        self._prev_q6 = -1
        self.max_mm = MAX_DIST_MM[self.stream]
        self.samples_measured = 0

    # time and phase are computed from the sample index, so nothing drifts
    def _time(self, k: np.ndarray | int) -> np.ndarray | float:
        return self.t0 + np.asarray(k, dtype=np.float64) * self.T

    def _phase_deg(self, k: np.ndarray | int) -> np.ndarray:
        return self.phase0 + 360.0 * self.rate_hz * np.asarray(k, dtype=np.float64) * self.T

    def phase_at_next(self) -> float:
        return float(self._phase_deg(self.k) % 360.0)

    def _q6(self, deg: np.ndarray) -> np.ndarray:
        return np.rint(np.mod(deg, 360.0) * 64.0).astype(np.int64) % P.ANGLE_FULL_Q6

    def _sample(self, bearings: np.ndarray, t: float, z: np.ndarray, drop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        true_m = np.asarray(self.source(bearings, t), dtype=np.float64)
        if true_m.shape != bearings.shape:
            raise ValueError(f"scan source returned shape {true_m.shape} for {bearings.shape} bearings")
        return self.sensor.measure_mm(true_m, bearings, z, drop, self.max_mm), true_m

    def next_packet(self) -> tuple[float, bytes]:
        if self.stream is P.StreamType.STANDARD:
            return self._standard_batch()
        while True:
            cap = self._measure_capsule()
            prev, self._pending = self._pending, cap
            if prev is not None:
                return prev.t_end, self._encode(prev, cap)

    def restart(self) -> None:
        """Next capsule carries S = 1 (stream restart after a stall)."""
        self._pending = None
        self._first = True

    # --- standard nodes ------------------------------------------------------------------
    def _standard_batch(self) -> tuple[float, bytes]:
        n = STANDARD_NODES_PER_BATCH
        ks = np.arange(self.k, self.k + n)
        self.k += n
        q6 = self._q6(self._phase_deg(ks))
        bearings = device_deg_to_laser_rad(q6 / 64.0)
        t = float(self._time(ks[n // 2]))
        z, drop = self.sensor.draw(n)
        if self.rate_hz > 0:
            mm, true_m = self._sample(bearings, t, z, drop)
        else:  # FORCE_SCAN with the head stationary: all-zero nodes (§4)
            mm, true_m = np.zeros(n, np.int64), np.full(n, np.inf)
        prev = np.concatenate([[self._prev_q6], q6[:-1]])
        start = (q6 < prev) & (prev >= 0) if self.rate_hz > 0 else np.zeros(n, bool)
        self._prev_q6 = int(q6[-1])
        quality6 = np.where(mm > 0, np.clip(np.rint(60.0 - 1.5 * mm / 1000.0), 10, 63), 0).astype(np.int64)
        if self.on_samples is not None:
            self.on_samples(bearings, true_m, mm.astype(np.float64), t)
        self.samples_measured += n
        return float(self._time(self.k)), P.encode_standard_nodes(q6, mm * 4, quality6, start)

    # --- capsules ------------------------------------------------------------------------
    def _measure_capsule(self) -> _Capsule:
        n = self.stream.samples_per_packet
        k0 = self.k
        self.k += n
        w0 = int(self._q6(self._phase_deg(k0)))
        w1 = int(self._q6(self._phase_deg(k0 + n)))  # the successor's start angle, known in advance
        raw, _inc = P.capsule_raw_angles_q16(np.array([w0]), np.array([w1]), n)
        raw = raw[0]
        t = float(self._time(k0 + n // 2))
        z, drop = self.sensor.draw(n)
        legacy = self.stream is P.StreamType.EXPRESS
        # Fixed-point iteration: the decoded angle is raw - offset(distance); sample at it.
        guess_mm = np.full(n, 3000, dtype=np.int64)
        comp = self._comp_q16(guess_mm, legacy)
        mm = guess_mm
        true_m = np.full(n, np.inf)
        todo = np.ones(n, dtype=bool)
        bearings = np.zeros(n)
        comp_used = comp.copy()
        for _ in range(_ANGLE_ITERATIONS):
            dec_q6 = ((raw - comp) >> 10) % P.ANGLE_FULL_Q6
            b = device_deg_to_laser_rad(dec_q6 / 64.0)
            idx = np.flatnonzero(todo)
            m_i, t_i = self._sample(b[idx], t, z[idx], drop[idx])
            mm = mm.copy()
            mm[idx] = m_i
            true_m[idx] = t_i
            bearings[idx] = b[idx]
            comp_used[idx] = comp[idx]
            new_comp = self._comp_q16(mm, legacy)
            todo = ((raw - new_comp) >> 10) != ((raw - comp) >> 10)
            comp = new_comp
            if not todo.any():
                break
        if self.on_samples is not None:
            self.on_samples(bearings, true_m, mm.astype(np.float64), t)
        self.samples_measured += n
        # Legacy capsules carry the compensation explicitly: send the one the sample was taken
        # with, so the decoded angle is exactly the sampled bearing even where the optical model
        # sits on a rounding boundary. (Ultra angles follow from the distance alone.)
        dtheta = comp_used >> 13 if legacy else None
        cap = _Capsule(w0, mm, dtheta, self._first, float(self._time(self.k)))
        self._first = False
        return cap

    @staticmethod
    def _dtheta_q3(mm: np.ndarray) -> np.ndarray:
        # The legacy format carries the optical offset per sample, unsigned, in 1/8 deg (§6).
        return np.clip(np.rint(P.ultra_offsets_q16(mm * 4) * (8.0 / 65536.0)), 0, 63).astype(np.int64)

    def _comp_q16(self, mm: np.ndarray, legacy: bool) -> np.ndarray:
        if legacy:
            return self._dtheta_q3(mm) << 13
        return P.ultra_offsets_q16(mm * 4)

    def _encode(self, cap: _Capsule, nxt: _Capsule) -> bytes:
        if self.stream is P.StreamType.EXPRESS:
            assert cap.dtheta_q3 is not None  # set for every legacy capsule
            return P.encode_legacy_capsule(cap.start_q6, cap.new_stream, cap.dist_mm, cap.dtheta_q3)
        enc = P.encode_ultra_cabins(cap.dist_mm, int(nxt.dist_mm[0]))
        return P.encode_ultra_capsule(cap.start_q6, cap.new_stream, enc.cabins)


# --------------------------------------------------------------------------------------------
# The device


@dataclasses.dataclass
class EmulatorStats:
    requests: int = 0
    bad_requests: int = 0
    packets_sent: int = 0
    bytes_sent: int = 0
    bytes_lost: int = 0  # the client did not read in time (pty buffer full)
    lag_skips: int = 0
    resets: int = 0
    scans_started: int = 0
    scans_refused: int = 0
    power_cycles: int = 0
    bytes_corrupted: int = 0  # flipped on the way out (byte_error_prob)
    wrong_baud_chunks: int = 0  # input while the client's line speed was not the device's


class LidarEmulator:
    """An RPLIDAR A3 on a pty. ``path`` is what a client opens; ``run()`` serves until cancelled."""

    def __init__(self, config: SimLidarConfig, scan_source: ScanSource, clock: Clock | None = None,
                 seed: int = 1, link: str | None = None, info: P.DeviceInfo = A3_INFO,
                 modes: tuple[P.ScanMode, ...] = A3_MODES, typical_mode: int = A3_TYPICAL_MODE) -> None:
        warm_up()  # compile or load the kernels now, not in the middle of the first scan
        self.config = config
        self.scan_source = scan_source
        self.clock = clock or Clock()
        self.rng = np.random.default_rng(seed)
        self._link_rng = np.random.default_rng([seed, 0x11A])  # its own stream: link faults do not shift the sensor noise
        self.sensor = SensorModel(config, self.rng)
        self.info = info
        self.modes = modes
        self.typical_mode = typical_mode
        self.pty = PtyDevice(link=link)
        self.parser = P.RequestParser()
        self.stats = EmulatorStats()
        self.health = P.HealthInfo(P.HealthStatus.GOOD, 0)
        self.health_clears_on_reset = True
        self.on_samples: Callable[[np.ndarray, np.ndarray, np.ndarray, float], None] | None = None
        self.requests_seen: list[bytes] = []  # wire log of requests (tests, debugging), bounded
        self._byte_time = 10.0 / config.baudrate  # 8N1
        self._wire_free_t = 0.0
        self._motor_pwm = 0
        self._motor_on_t = 0.0
        self._phase_deg = 0.0
        self._scan_mode: P.ScanMode | None = None
        self._force = False
        self._gen: PacketGenerator | None = None
        self._boot_until = 0.0
        self._banner_pending = False
        self._plugged_name = self.pty.slave_name
        self._powered = True
        self._wake = asyncio.Event()
        self._closed = False
        self._link_stalled = False

    # --- public control ------------------------------------------------------------------
    @property
    def path(self) -> str:
        return self.pty.path

    @property
    def scanning(self) -> bool:
        return self._scan_mode is not None

    @property
    def motor_pwm(self) -> int:
        return self._motor_pwm

    def set_health(self, status: P.HealthStatus | int, error_code: int = 0, clears_on_reset: bool = True) -> None:
        """Test hook: what GET_HEALTH reports; Error refuses scans (protection stop)."""
        self.health = P.HealthInfo(P.HealthStatus(status), error_code)
        self.health_clears_on_reset = clears_on_reset
        if self.health.status is P.HealthStatus.ERROR:
            self._stop_scan()

    def stall_link(self, stalled: bool) -> None:
        """Test hook: the link stalls (a USB adapter that stopped passing data): what the device
        sends meanwhile is lost, and it goes on streaming when the link comes back."""
        self._link_stalled = bool(stalled)

    def unplug(self) -> None:
        """Pull the USB cable: the pty closes, the device loses power."""
        self.pty.unplug()
        self._power_off()
        self._plugged_name = ""

    def replug(self) -> None:
        """Plug it back in: a new pty (the stable link follows), the device boots and prints its banner."""
        self.pty.replug()
        self._plugged_name = self.pty.slave_name
        self._power_off()
        self._boot()

    def close(self) -> None:
        self._closed = True
        self._stop_scan()
        self.pty.close()
        self._wake.set()

    def host_baudrate(self) -> int | None:
        """The line speed the client set on its end of the pty (TCGETS2 on the master, Linux),
        or None when it cannot be read."""
        if not self.pty.is_open:
            return None
        try:
            raw = fcntl.ioctl(self.pty._master, _TCGETS2, bytes(_TERMIOS2_SIZE))
        except OSError:
            return None
        return struct.unpack_from("<I", raw, _TERMIOS2_SIZE - 4)[0] or None

    # --- internals -----------------------------------------------------------------------
    def _power_off(self) -> None:
        if self._powered:
            self.stats.power_cycles += 1
        self._powered = False
        self._stop_scan()
        self._motor_pwm = 0
        self.parser.reset()

    def _boot(self) -> None:
        self._powered = True
        self._boot_until = self.clock.now() + self.config.reset_boot_s
        self._banner_pending = True
        self._wake.set()

    def _send(self, data: bytes) -> None:
        """Write as the UART would: what the host does not take is lost; with
        ``byte_error_prob`` > 0 some bytes arrive corrupted (a noisy cable)."""
        if not data:
            return
        if self._link_stalled:
            self.stats.bytes_lost += len(data)
            return
        p = self.config.byte_error_prob
        if p > 0.0:
            hit = self._link_rng.random(len(data)) < p
            if hit.any():
                buf = np.frombuffer(data, dtype=np.uint8).copy()
                buf[hit] ^= self._link_rng.integers(1, 256, int(hit.sum()), dtype=np.uint8)
                data = buf.tobytes()
                self.stats.bytes_corrupted += int(hit.sum())
        n = self.pty.write(data)
        self.stats.bytes_sent += n
        if n < len(data):
            self.stats.bytes_lost += len(data) - n

    def _stop_scan(self) -> None:
        self._scan_mode = None
        if self._gen is not None:
            self._phase_deg = self._gen.phase_at_next()
        self._gen = None
        self._wake.set()

    def _motor_stable(self, now: float) -> bool:
        return self._motor_pwm > 0 and now - self._motor_on_t >= self.config.motor_spin_up_s

    def _start_scan(self, mode: P.ScanMode, force: bool = False) -> None:
        if self.health.status is P.HealthStatus.ERROR:
            self.stats.scans_refused += 1  # protection stop: ignored (§4.3)
            return
        self._stop_scan()
        d = P.Descriptor(mode.stream_type.packet_size, P.SendMode.MULTI, mode.answer_type)
        self._send(d.encode())
        self._scan_mode = mode
        self._force = force
        self.stats.scans_started += 1
        self._wake.set()

    def _conf_answer(self, conf_type: int, mode_id: int | None) -> bytes | None:
        C = P.ConfType
        if conf_type == C.SCAN_MODE_COUNT:
            return P.encode_conf_answer(conf_type, struct.pack("<H", len(self.modes)))
        if conf_type == C.SCAN_MODE_TYPICAL:
            return P.encode_conf_answer(conf_type, struct.pack("<H", self.typical_mode))
        per_mode = (C.SCAN_MODE_US_PER_SAMPLE, C.SCAN_MODE_MAX_DISTANCE, C.SCAN_MODE_ANS_TYPE, C.SCAN_MODE_NAME)
        if conf_type in per_mode:
            mode_id = mode_id or 0
            if mode_id >= len(self.modes):
                return None
            m = self.modes[mode_id]
            value = {
                C.SCAN_MODE_US_PER_SAMPLE: struct.pack("<I", m.us_per_sample_q8),
                C.SCAN_MODE_MAX_DISTANCE: struct.pack("<I", m.max_distance_q8),
                C.SCAN_MODE_ANS_TYPE: bytes((m.answer_type,)),
                C.SCAN_MODE_NAME: m.name.encode("ascii") + b"\x00",
            }[C(conf_type)]
            return P.encode_conf_answer(conf_type, value)
        return None  # types an A3 does not answer (DESIRED_ROT_FREQ, ...): clients time out

    def handle(self, req: P.Request) -> None:
        """One parsed request (public so unit tests can drive the device without a pty)."""
        now = self.clock.now()
        self.stats.requests += 1
        if len(self.requests_seen) < 1000:
            self.requests_seen.append(P.encode_request(req.cmd, req.payload))
        if now < self._boot_until:
            return  # rebooting: requests are discarded
        cmd = req.cmd
        if cmd not in (P.Cmd.SET_MOTOR_PWM, P.Cmd.GET_ACC_BOARD_FLAG) and self.scanning:
            self._stop_scan()  # "RPLIDAR will leave the scanning state once it receives a new request"
        try:
            if cmd == P.Cmd.STOP:
                self._stop_scan()
            elif cmd == P.Cmd.RESET:
                self.stats.resets += 1
                self._stop_scan()
                self._motor_pwm = 0
                if self.health_clears_on_reset:
                    self.health = P.HealthInfo(P.HealthStatus.GOOD, 0)
                self._boot()
            elif cmd == P.Cmd.GET_INFO:
                self._send(self.info.encode_answer())
            elif cmd == P.Cmd.GET_HEALTH:
                self._send(self.health.encode_answer())
            elif cmd == P.Cmd.GET_SAMPLERATE:
                std = self.modes[0].us_per_sample_q8 >> 8
                exp = self.modes[1].us_per_sample_q8 >> 8 if len(self.modes) > 1 else std
                self._send(P.SampleRate(std, exp).encode_answer())
            elif cmd == P.Cmd.GET_LIDAR_CONF:
                ans = self._conf_answer(*req.conf_type_and_mode())
                if ans is not None:
                    self._send(ans)
            elif cmd == P.Cmd.GET_ACC_BOARD_FLAG:
                self._send(P.encode_acc_board_flag_answer(P.ACC_BOARD_FLAG_MOTOR_CTRL))
            elif cmd == P.Cmd.SET_MOTOR_PWM:
                pwm = req.motor_pwm()
                if pwm > 0 and self._motor_pwm == 0:
                    self._motor_on_t = now
                self._motor_pwm = pwm
                self._wake.set()
            elif cmd in (P.Cmd.SCAN, P.Cmd.FORCE_SCAN):
                standard = next((m for m in self.modes if m.answer_type == P.AnsType.MEASUREMENT), None)
                if standard is not None:
                    self._start_scan(standard, force=cmd == P.Cmd.FORCE_SCAN)
            elif cmd == P.Cmd.EXPRESS_SCAN:
                wm = req.express_mode()
                wm = 1 if wm == 0 else wm  # 0 = legacy request of SDK 1.x, same as Express (§4.1)
                if wm < len(self.modes) and self.modes[wm].answer_type != P.AnsType.MEASUREMENT:
                    self._start_scan(self.modes[wm])
            # anything else (HQ, baud-rate confirm, unknown) is ignored like an A3 does
        except P.RPLidarProtocolError:
            self.stats.bad_requests += 1

    async def _stream_loop(self) -> None:
        clock = self.clock
        while not self._closed:
            now = clock.now()
            if self._plugged_name != self.pty.slave_name or not self.pty.is_open:
                # the pty was unplugged or replaced behind our back: that is a power cycle
                if self.pty.is_open:
                    self._plugged_name = self.pty.slave_name
                    self._power_off()
                    self._boot()
                else:
                    self._power_off()
                    await self._idle(0.05)
                    continue
            if self._banner_pending and now >= self._boot_until:
                self._banner_pending = False
                self._send(P.reset_banner(self.info))
            mode = self._scan_mode
            if mode is None:
                await self._idle(0.05 if not self._banner_pending else max(0.001, self._boot_until - now))
                continue
            spinning = self._motor_stable(now)
            if not spinning and not self._force:
                if self._gen is not None:
                    self._phase_deg = self._gen.phase_at_next()
                    self._gen = None
                await self._idle(0.01)
                continue
            if self._gen is None or self._gen.rate_hz == 0.0 and spinning:
                self._gen = PacketGenerator(mode, self.config, self.scan_source, self.sensor, now, self._phase_deg,
                                            rotating=spinning, on_samples=self.on_samples)
                self._wire_free_t = now
            gen = self._gen
            if now - float(gen._time(gen.k)) > self.config.max_lag_s:
                # the emulator process stalled: skip ahead rather than bursting stale data
                self.stats.lag_skips += 1
                self._phase_deg = gen.phase_at_next()
                self._gen = None
                continue
            t_ready, pkt = gen.next_packet()
            # A packet goes out as soon as it is ready and the wire is free; the host has all of
            # it one packet's wire time later (5.2 ms for an ultra capsule at 256000 baud).
            # Standard nodes are written in batches for efficiency but timed as the device sends
            # them, node by node: the batch is complete one node's wire time after its last node.
            unit = 5 if mode.answer_type == P.AnsType.MEASUREMENT else len(pkt)
            t_emit = max(t_ready + unit * self._byte_time, self._wire_free_t + len(pkt) * self._byte_time)
            self._wire_free_t = t_emit
            if t_emit > now:
                await clock.sleep(t_emit - now)
            if self._gen is gen and self._scan_mode is mode:
                self._send(pkt)
                self.stats.packets_sent += 1

    async def _idle(self, dt: float) -> None:
        self._wake.clear()
        try:  # asyncio.timeout, not wait_for: 3.11's wait_for can swallow a cancellation (gh-86296)
            async with asyncio.timeout(self.clock.clock_to_wall(dt)):
                await self._wake.wait()
        except TimeoutError:
            pass

    async def run(self) -> None:
        """Serve requests and stream scans until cancelled or closed."""
        self.pty.attach()
        streamer = asyncio.create_task(self._stream_loop(), name="lidar-emulator-stream")
        reader: asyncio.Future[bytes] | None = None
        try:
            while not self._closed:
                reader = asyncio.ensure_future(self.pty.read())
                done, _ = await asyncio.wait({reader, streamer}, return_when=asyncio.FIRST_COMPLETED)
                if streamer in done:
                    reader.cancel()
                    streamer.result()  # re-raise a crash of the streamer
                    return
                data = reader.result()
                baud = self.host_baudrate()
                if baud is not None and baud != self.config.baudrate:
                    # a UART at the wrong rate hears framing garbage: nothing is understood
                    self.stats.wrong_baud_chunks += 1
                    continue
                for req in self.parser.feed(data):
                    self.handle(req)
        finally:
            # a cancelled run() must not leave the pending read behind ("Task was destroyed but
            # it is pending" for PtyDevice.read when the loop closes)
            if reader is not None and not reader.done():
                reader.cancel()
            streamer.cancel()
            try:
                await streamer
            except (asyncio.CancelledError, Exception):
                pass
