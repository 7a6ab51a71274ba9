"""RPLIDAR A-series serial protocol (A3 focus), both directions, pure: bytes in, values out.

Reference: ``../shared/docs/rplidar-protocol.md`` (section numbers below refer to it). Used by the
host driver (``amrd.drivers.rplidar``) and by the device emulator (``amrd.sim.lidar_emulator``),
so the two cannot disagree about a bit.

Contents:
  * requests (host -> device) with checksums, and ``RequestParser`` (device side) that accepts
    every client's form (4/6/36-byte GET_LIDAR_CONF payloads, SDK 1.x and 2.x express requests);
  * response descriptors (30-bit length + 2-bit send mode) and the single-response payloads
    (GET_INFO, GET_HEALTH, GET_SAMPLERATE, GET_LIDAR_CONF, GET_ACC_BOARD_FLAG), the RESET banner;
  * measurement streams: standard nodes (0x81), legacy express (0x82), dense (0x85) and ultra
    (0x84) capsules, decoded with exactly the Slamtec SDK's fixed-point arithmetic (§6-§10), and
    encoders for the emulator;
  * streaming decoders that take arbitrary chunks, resynchronise after garbage and count good and
    bad packets.

Decoded measurements keep the device's own units and angle sense: degrees clockwise seen from
above (``angle_q6`` = degrees x 64), distance in millimetres x 4 (``dist_q2``), quality on the
SDK's 0..255 scale (raw 6-bit quality x 4; capsules carry none, the SDK synthesises 188).
Conversion to the robot's counter-clockwise radians happens in the driver.

Every malformed input raises ``RPLidarProtocolError`` and nothing else.
"""

from __future__ import annotations

import dataclasses
import enum
import struct
from collections.abc import Iterable

import numpy as np
from numba import njit

# --------------------------------------------------------------------------------------------
# Constants


class RPLidarProtocolError(ValueError):
    """Bytes or values that are not valid RPLIDAR protocol (the decoders' only error type)."""


SYNC_REQUEST = 0xA5
SYNC_DESCRIPTOR = (0xA5, 0x5A)
DESCRIPTOR_SIZE = 7
ANGLE_FULL_Q6 = 360 << 6  # 360 degrees in q6
ANGLE_FULL_Q16 = 360 << 16


class Cmd(enum.IntEnum):
    STOP = 0x25
    RESET = 0x40
    SCAN = 0x20
    FORCE_SCAN = 0x21
    EXPRESS_SCAN = 0x82
    HQ_SCAN = 0x83
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    GET_LIDAR_CONF = 0x84
    SET_LIDAR_CONF = 0x85
    NEW_BAUDRATE_CONFIRM = 0x90
    HQ_MOTOR_SPEED_CTRL = 0xA8
    SET_MOTOR_PWM = 0xF0
    GET_ACC_BOARD_FLAG = 0xFF


class AnsType(enum.IntEnum):
    DEVINFO = 0x04
    HEALTH = 0x06
    SAMPLERATE = 0x15
    GET_LIDAR_CONF = 0x20
    SET_LIDAR_CONF = 0x21
    MEASUREMENT = 0x81
    CAPSULED = 0x82
    HQ = 0x83
    ULTRA_CAPSULED = 0x84
    DENSE_CAPSULED = 0x85
    ULTRA_DENSE_CAPSULED = 0x86
    ACC_BOARD_FLAG = 0xFF


class ConfType(enum.IntEnum):
    ANGLE_RANGE = 0x00
    DESIRED_ROT_FREQ = 0x01
    SCAN_COMMAND_BITMAP = 0x02
    MIN_ROT_FREQ = 0x04
    MAX_ROT_FREQ = 0x05
    MAX_DISTANCE = 0x60
    SCAN_MODE_COUNT = 0x70
    SCAN_MODE_US_PER_SAMPLE = 0x71
    SCAN_MODE_MAX_DISTANCE = 0x74
    SCAN_MODE_ANS_TYPE = 0x75
    SCAN_MODE_TYPICAL = 0x7C
    SCAN_MODE_NAME = 0x7F


class SendMode(enum.IntEnum):
    SINGLE = 0
    MULTI = 1


class HealthStatus(enum.IntEnum):
    GOOD = 0
    WARNING = 1
    ERROR = 2  # protection stop: scans are refused until RESET


class StreamType(enum.Enum):
    """The four measurement streams an A-series device sends, by answer type."""

    STANDARD = AnsType.MEASUREMENT
    EXPRESS = AnsType.CAPSULED
    DENSE = AnsType.DENSE_CAPSULED
    ULTRA = AnsType.ULTRA_CAPSULED

    @property
    def packet_size(self) -> int:
        return _PACKET_SIZE[self]

    @property
    def samples_per_packet(self) -> int:
        return _SAMPLES_PER_PACKET[self]

    @classmethod
    def from_answer_type(cls, ans_type: int) -> StreamType:
        for s in cls:
            if s.value == ans_type:
                return s
        raise RPLidarProtocolError(f"answer type 0x{ans_type:02X} is not a measurement stream this decoder supports (0x81, 0x82, 0x84, 0x85)")

    @classmethod
    def from_name(cls, name: str) -> StreamType:
        try:
            return cls[name.upper()]
        except KeyError:
            raise RPLidarProtocolError(f"unknown stream type {name!r}; one of: {', '.join(s.name.lower() for s in cls)}") from None


_PACKET_SIZE = {StreamType.STANDARD: 5, StreamType.EXPRESS: 84, StreamType.DENSE: 84, StreamType.ULTRA: 132}
_SAMPLES_PER_PACKET = {StreamType.STANDARD: 1, StreamType.EXPRESS: 32, StreamType.DENSE: 40, StreamType.ULTRA: 96}

# --------------------------------------------------------------------------------------------
# Requests (host -> device), §2, §4


def _xor(data: bytes | bytearray | memoryview) -> int:
    c = 0
    for b in data:
        c ^= b
    return c


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """``A5 CMD`` or ``A5 CMD SIZE PAYLOAD CHK`` (commands with bit 7 set carry a payload)."""
    if not 0 <= int(cmd) <= 0xFF:
        raise RPLidarProtocolError(f"command must be a byte, got {cmd!r}")
    cmd = int(cmd)
    payload = bytes(payload)
    if len(payload) > 255:
        raise RPLidarProtocolError(f"request payload is {len(payload)} bytes; at most 255")
    if not cmd & 0x80:
        if payload:
            raise RPLidarProtocolError(f"command 0x{cmd:02X} has no payload (bit 7 clear), got {len(payload)} bytes")
        return bytes((SYNC_REQUEST, cmd))
    body = bytes((SYNC_REQUEST, cmd, len(payload))) + payload
    return body + bytes((_xor(body),))


def request_express_scan(working_mode: int, working_flags: int = 0, param: int = 0) -> bytes:
    """EXPRESS_SCAN (§4.1): mode id as the device enumerates it (0 and 1 both mean legacy)."""
    if not 0 <= working_mode <= 0xFF:
        raise RPLidarProtocolError(f"express working mode must be 0..255, got {working_mode}")
    if not (0 <= working_flags <= 0xFFFF and 0 <= param <= 0xFFFF):
        raise RPLidarProtocolError(f"express flags/param must be u16, got {working_flags}, {param}")
    return encode_request(Cmd.EXPRESS_SCAN, struct.pack("<BHH", working_mode, working_flags, param))


def request_get_conf(conf_type: int, mode: int | None = None, sdk1_form: bool = False) -> bytes:
    """GET_LIDAR_CONF (§4.4): 4 bytes (type), 6 bytes (type + u16 mode) or the SDK 1.x 36-byte form."""
    if not 0 <= conf_type <= 0xFFFFFFFF:
        raise RPLidarProtocolError(f"conf type must be u32, got {conf_type}")
    if mode is not None and not 0 <= mode <= 0xFFFF:
        raise RPLidarProtocolError(f"scan mode id must be u16, got {mode}")
    if sdk1_form:
        payload = struct.pack("<IH", conf_type, mode or 0) + bytes(30)
    elif mode is None:
        payload = struct.pack("<I", conf_type)
    else:
        payload = struct.pack("<IH", conf_type, mode)
    return encode_request(Cmd.GET_LIDAR_CONF, payload)


def request_motor_pwm(pwm: int) -> bytes:
    if not 0 <= pwm <= 1023:
        raise RPLidarProtocolError(f"motor PWM must be 0..1023, got {pwm}")
    return encode_request(Cmd.SET_MOTOR_PWM, struct.pack("<H", pwm))


def request_acc_board_flag() -> bytes:
    return encode_request(Cmd.GET_ACC_BOARD_FLAG, bytes(4))


@dataclasses.dataclass(frozen=True)
class Request:
    """A request as the device parsed it."""

    cmd: int
    payload: bytes = b""

    # Helpers for the payload-carrying commands; each names what is wrong with a bad payload.
    def express_mode(self) -> int:
        if self.cmd != Cmd.EXPRESS_SCAN or len(self.payload) < 1:
            raise RPLidarProtocolError(f"not an EXPRESS_SCAN request with a payload: {self!r}")
        return self.payload[0]

    def conf_type_and_mode(self) -> tuple[int, int | None]:
        """(type, mode or None) for the 4-, 6- and 36-byte forms (§4.4)."""
        p = self.payload
        if self.cmd != Cmd.GET_LIDAR_CONF or len(p) < 4:
            raise RPLidarProtocolError(f"GET_LIDAR_CONF payload must be at least 4 bytes, got {len(p)}")
        conf_type = struct.unpack_from("<I", p)[0]
        mode = struct.unpack_from("<H", p, 4)[0] if len(p) >= 6 else None
        return conf_type, mode

    def motor_pwm(self) -> int:
        if self.cmd != Cmd.SET_MOTOR_PWM or len(self.payload) < 2:
            raise RPLidarProtocolError(f"SET_MOTOR_PWM payload must be 2 bytes, got {len(self.payload)}")
        pwm = struct.unpack_from("<H", self.payload)[0]
        if pwm > 1023:
            raise RPLidarProtocolError(f"motor PWM must be 0..1023, got {pwm}")
        return pwm


# Payload sizes clients send (§4, §4.4: GET_LIDAR_CONF comes as 4, 6 or 36 bytes).
_PAYLOAD_SIZES = {
    Cmd.EXPRESS_SCAN: (5, 5), Cmd.GET_LIDAR_CONF: (4, 36), Cmd.SET_LIDAR_CONF: (4, 64), Cmd.SET_MOTOR_PWM: (2, 2),
    Cmd.GET_ACC_BOARD_FLAG: (4, 4), Cmd.HQ_MOTOR_SPEED_CTRL: (2, 2), Cmd.HQ_SCAN: (33, 33), Cmd.NEW_BAUDRATE_CONFIRM: (8, 8),
}
_MAX_UNKNOWN_PAYLOAD = 64


class RequestParser:
    """Device-side request parser: arbitrary chunks in, complete ``Request`` objects out.

    Bytes before an ``A5`` are skipped (including the 0x41 autobaud bursts of newer firmware); a
    payload request with a bad checksum, or with a size no client sends for that command, is
    dropped, as the device does not answer it (§2), and parsing resumes at the byte after its
    ``A5``.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.good = 0
        self.bad_checksum = 0
        self.bad_size = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> list[Request]:
        self._buf += data
        out: list[Request] = []
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n:
            if buf[i] != SYNC_REQUEST:
                i += 1
                self.skipped_bytes += 1
                continue
            if i + 1 >= n:
                break
            cmd = buf[i + 1]
            if not cmd & 0x80:
                out.append(Request(cmd))
                self.good += 1
                i += 2
                continue
            if i + 2 >= n:
                break
            size = buf[i + 2]
            lo, hi = _PAYLOAD_SIZES.get(cmd, (0, _MAX_UNKNOWN_PAYLOAD))
            if not lo <= size <= hi:
                # not a request this device could be sent (e.g. an A5 inside a corrupted one):
                # resynchronise now rather than wait for up to 255 bytes of "payload"
                self.bad_size += 1
                self.skipped_bytes += 1
                i += 1
                continue
            end = i + 3 + size
            if end >= n:
                break
            if _xor(buf[i:end]) == buf[end]:
                out.append(Request(cmd, bytes(buf[i + 3:end])))
                self.good += 1
                i = end + 1
            else:
                self.bad_checksum += 1
                self.skipped_bytes += 1
                i += 1
        del buf[:i]
        return out

    def reset(self) -> None:
        self._buf.clear()


# --------------------------------------------------------------------------------------------
# Response descriptor, §3


@dataclasses.dataclass(frozen=True)
class Descriptor:
    length: int  # bytes per data packet (30 bits)
    send_mode: int  # 0 single, 1 multiple (stream)
    data_type: int

    def encode(self) -> bytes:
        if not 0 <= self.length < (1 << 30):
            raise RPLidarProtocolError(f"descriptor length must fit 30 bits, got {self.length}")
        if not 0 <= self.send_mode <= 3:
            raise RPLidarProtocolError(f"descriptor send mode must be 0..3, got {self.send_mode}")
        if not 0 <= self.data_type <= 0xFF:
            raise RPLidarProtocolError(f"descriptor data type must be a byte, got {self.data_type}")
        return bytes(SYNC_DESCRIPTOR) + struct.pack("<IB", self.length | (self.send_mode << 30), self.data_type)

    @classmethod
    def decode(cls, data: bytes) -> Descriptor:
        if len(data) != DESCRIPTOR_SIZE:
            raise RPLidarProtocolError(f"descriptor must be {DESCRIPTOR_SIZE} bytes, got {len(data)}")
        if data[0] != 0xA5 or data[1] != 0x5A:
            raise RPLidarProtocolError(f"descriptor must start with A5 5A, got {data[:2].hex(' ').upper()}")
        word, dtype = struct.unpack_from("<IB", data, 2)
        return cls(word & 0x3FFFFFFF, word >> 30, dtype)


def find_descriptor(data: bytes | bytearray, start: int = 0) -> int:
    """Index of the next ``A5 5A`` in data, or -1."""
    return bytes(data).find(b"\xa5\x5a", start)


def _single(data_type: int, payload: bytes) -> bytes:
    return Descriptor(len(payload), SendMode.SINGLE, data_type).encode() + payload


# --------------------------------------------------------------------------------------------
# Single-response payloads, §4.2-§4.4


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial: bytes  # 16 bytes

    PAYLOAD_SIZE = 20

    @property
    def firmware(self) -> int:
        """major << 8 | minor, as the SDK gates features on (0x0111 = 1.17, 0x0118 = 1.24)."""
        return (self.firmware_major << 8) | self.firmware_minor

    @property
    def firmware_str(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    @property
    def model_name(self) -> str:
        major, sub = self.model >> 4, self.model & 0xF
        return f"A{major}M{sub}" if major < 4 else f"model 0x{self.model:02X}"

    @property
    def serial_hex(self) -> str:
        return self.serial.hex().upper()

    def encode_payload(self) -> bytes:
        for name in ("model", "firmware_major", "firmware_minor", "hardware"):
            v = getattr(self, name)
            if not 0 <= v <= 0xFF:
                raise RPLidarProtocolError(f"device info {name} must be a byte, got {v}")
        if len(self.serial) != 16:
            raise RPLidarProtocolError(f"device serial must be 16 bytes, got {len(self.serial)}")
        return bytes((self.model, self.firmware_minor, self.firmware_major, self.hardware)) + bytes(self.serial)

    def encode_answer(self) -> bytes:
        return _single(AnsType.DEVINFO, self.encode_payload())

    @classmethod
    def decode_payload(cls, data: bytes) -> DeviceInfo:
        if len(data) != cls.PAYLOAD_SIZE:
            raise RPLidarProtocolError(f"GET_INFO payload must be 20 bytes, got {len(data)}")
        return cls(data[0], data[2], data[1], data[3], bytes(data[4:20]))


@dataclasses.dataclass(frozen=True)
class HealthInfo:
    status: HealthStatus
    error_code: int = 0

    def encode_payload(self) -> bytes:
        if not 0 <= self.error_code <= 0xFFFF:
            raise RPLidarProtocolError(f"health error code must be u16, got {self.error_code}")
        return struct.pack("<BH", int(self.status), self.error_code)

    def encode_answer(self) -> bytes:
        return _single(AnsType.HEALTH, self.encode_payload())

    @classmethod
    def decode_payload(cls, data: bytes) -> HealthInfo:
        if len(data) != 3:
            raise RPLidarProtocolError(f"GET_HEALTH payload must be 3 bytes, got {len(data)}")
        status, code = struct.unpack("<BH", data)  # error code is little-endian (§18.11)
        try:
            return cls(HealthStatus(status), code)
        except ValueError:
            raise RPLidarProtocolError(f"health status must be 0 (Good), 1 (Warning) or 2 (Error), got {status}") from None


@dataclasses.dataclass(frozen=True)
class SampleRate:
    standard_us: int
    express_us: int

    def encode_answer(self) -> bytes:
        if not (0 <= self.standard_us <= 0xFFFF and 0 <= self.express_us <= 0xFFFF):
            raise RPLidarProtocolError(f"sample periods must be u16 us, got {self.standard_us}, {self.express_us}")
        return _single(AnsType.SAMPLERATE, struct.pack("<HH", self.standard_us, self.express_us))

    @classmethod
    def decode_payload(cls, data: bytes) -> SampleRate:
        if len(data) != 4:
            raise RPLidarProtocolError(f"GET_SAMPLERATE payload must be 4 bytes, got {len(data)}")
        return cls(*struct.unpack("<HH", data))


def encode_conf_answer(conf_type: int, value: bytes) -> bytes:
    """GET_LIDAR_CONF answer: descriptor type 0x20, u32 type echo + value."""
    return _single(AnsType.GET_LIDAR_CONF, struct.pack("<I", conf_type) + bytes(value))


def decode_conf_payload(data: bytes, expected_type: int) -> bytes:
    """The value of a GET_LIDAR_CONF answer (after checking the type echo, §18.8)."""
    if len(data) < 4:
        raise RPLidarProtocolError(f"GET_LIDAR_CONF answer must hold a 4-byte type echo, got {len(data)} bytes")
    echo = struct.unpack_from("<I", data)[0]
    if echo != expected_type:
        raise RPLidarProtocolError(f"GET_LIDAR_CONF answer echoes type 0x{echo:X}, asked 0x{expected_type:X}")
    if len(data) == 4:
        raise RPLidarProtocolError(f"GET_LIDAR_CONF answer for type 0x{expected_type:X} carries no value")
    return bytes(data[4:])


def conf_u8(value: bytes, what: str) -> int:
    if len(value) < 1:
        raise RPLidarProtocolError(f"{what}: expected a u8 value, got {len(value)} bytes")
    return value[0]


def conf_u16(value: bytes, what: str) -> int:
    if len(value) < 2:
        raise RPLidarProtocolError(f"{what}: expected a u16 value, got {len(value)} bytes")
    return struct.unpack_from("<H", value)[0]


def conf_u32(value: bytes, what: str) -> int:
    if len(value) < 4:
        raise RPLidarProtocolError(f"{what}: expected a u32 value, got {len(value)} bytes")
    return struct.unpack_from("<I", value)[0]


def conf_name(value: bytes) -> str:
    """NUL-terminated ASCII mode name."""
    raw = bytes(value).split(b"\x00", 1)[0]
    try:
        name = raw.decode("ascii")
    except UnicodeDecodeError:
        raise RPLidarProtocolError(f"scan mode name is not ASCII: {raw!r}") from None
    if not name:
        raise RPLidarProtocolError("scan mode name is empty")
    return name


@dataclasses.dataclass(frozen=True)
class ScanMode:
    """One scan mode as the device enumerates it (§12)."""

    id: int
    name: str
    us_per_sample_q8: int  # microseconds per sample, Q8
    max_distance_q8: int  # metres, Q8
    answer_type: int

    @property
    def us_per_sample(self) -> float:
        return self.us_per_sample_q8 / 256.0

    @property
    def sample_period_s(self) -> float:
        return self.us_per_sample_q8 / 256.0e6

    @property
    def max_distance_m(self) -> float:
        return self.max_distance_q8 / 256.0

    @property
    def stream_type(self) -> StreamType:
        return StreamType.from_answer_type(self.answer_type)


def encode_acc_board_flag_answer(flags: int) -> bytes:
    return _single(AnsType.ACC_BOARD_FLAG, struct.pack("<I", flags & 0xFFFFFFFF))


def decode_acc_board_flag(data: bytes) -> int:
    if len(data) < 4:
        raise RPLidarProtocolError(f"GET_ACC_BOARD_FLAG answer must be 4 bytes, got {len(data)}")
    return struct.unpack_from("<I", data)[0]


ACC_BOARD_FLAG_MOTOR_CTRL = 0x1


def reset_banner(info: DeviceInfo, build: str = "rtm") -> bytes:
    """The ASCII text an A-series prints after RESET or power-up (§11): no descriptor."""
    return (
        b"RP LIDAR System.\r\n"
        + f"Firmware Ver {info.firmware_major}.{info.firmware_minor:02d} - {build}, HW Ver {info.hardware}\r\n".encode()
        + f"Model: {info.model:02x}\r\n".encode()
    )


# --------------------------------------------------------------------------------------------
# Decoded measurements


_EMPTY_I32 = np.zeros(0, np.int32)  # zero-length arrays, shared by every empty batch
_EMPTY_U8 = np.zeros(0, np.uint8)
_EMPTY_BOOL = np.zeros(0, bool)
for _a in (_EMPTY_I32, _EMPTY_U8, _EMPTY_BOOL):
    _a.flags.writeable = False


@dataclasses.dataclass
class Measurements:
    """A batch of decoded samples in device units (clockwise degrees x 64, mm x 4)."""

    angle_q6: np.ndarray  # int32, [0, 360*64)
    dist_q2: np.ndarray  # int32, 0 = invalid
    quality: np.ndarray  # uint8, SDK scale 0..255
    start: np.ndarray  # bool, first sample of a new revolution

    def __len__(self) -> int:
        return int(self.angle_q6.shape[0])

    @property
    def angle_deg(self) -> np.ndarray:
        return self.angle_q6.astype(np.float64) / 64.0

    @property
    def distance_mm(self) -> np.ndarray:
        return self.dist_q2.astype(np.float64) / 4.0

    @property
    def angle_z_q14(self) -> np.ndarray:
        """The SDK's "HQ" angle unit (degrees x 16384 / 90), a lossy conversion (§9.6)."""
        return (self.angle_q6.astype(np.int64) << 8) // 90

    @classmethod
    def empty(cls) -> Measurements:
        return cls(_EMPTY_I32, _EMPTY_I32, _EMPTY_U8, _EMPTY_BOOL)

    @classmethod
    def concat(cls, parts: Iterable[Measurements]) -> Measurements:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(
            np.concatenate([p.angle_q6 for p in parts]),
            np.concatenate([p.dist_q2 for p in parts]),
            np.concatenate([p.quality for p in parts]),
            np.concatenate([p.start for p in parts]),
        )


# --------------------------------------------------------------------------------------------
# Standard nodes (0x81), §5


def encode_standard_nodes(angle_q6: np.ndarray, dist_q2: np.ndarray, quality6: np.ndarray, start: np.ndarray) -> bytes:
    """5-byte nodes; ``quality6`` is the raw 6-bit quality (0..63)."""
    angle_q6 = np.asarray(angle_q6, dtype=np.int64)
    dist_q2 = np.asarray(dist_q2, dtype=np.int64)
    quality6 = np.asarray(quality6, dtype=np.int64)
    start = np.asarray(start, dtype=bool)
    n = angle_q6.shape[0]
    if not (dist_q2.shape == quality6.shape == start.shape == (n,)):
        raise RPLidarProtocolError("standard node arrays differ in length")
    if n and (angle_q6.min() < 0 or angle_q6.max() >= ANGLE_FULL_Q6):
        raise RPLidarProtocolError("standard node angle_q6 must be in [0, 23040)")
    if n and (dist_q2.min() < 0 or dist_q2.max() > 0xFFFF):
        raise RPLidarProtocolError("standard node dist_q2 must be in [0, 65535]")
    if n and (quality6.min() < 0 or quality6.max() > 63):
        raise RPLidarProtocolError("standard node quality must be 0..63")
    out = np.empty((n, 5), dtype=np.uint8)
    s = start.astype(np.int64)
    out[:, 0] = (quality6 << 2) | ((1 - s) << 1) | s
    a = (angle_q6 << 1) | 1
    out[:, 1] = a & 0xFF
    out[:, 2] = a >> 8
    out[:, 3] = dist_q2 & 0xFF
    out[:, 4] = dist_q2 >> 8
    return out.tobytes()


def _node_valid(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    return (((b0 ^ (b0 >> 1)) & 1) == 1) & ((b1 & 1) == 1)


def decode_standard_nodes(data: bytes) -> Measurements:
    """Decode whole nodes strictly (no resync): a node failing its check bits is an error."""
    if len(data) % 5:
        raise RPLidarProtocolError(f"standard nodes come in 5-byte packets, got {len(data)} bytes")
    a = np.frombuffer(bytes(data), dtype=np.uint8).reshape(-1, 5)
    bad = ~_node_valid(a[:, 0], a[:, 1])
    if bad.any():
        i = int(np.argmax(bad))
        raise RPLidarProtocolError(f"standard node {i} fails its check bits: {bytes(a[i]).hex(' ').upper()}")
    return _nodes_from_rows(a)


def _nodes_from_rows(a: np.ndarray) -> Measurements:
    b0 = a[:, 0]
    angle = ((a[:, 1].astype(np.int32) | (a[:, 2].astype(np.int32) << 8)) >> 1).astype(np.int32)
    dist = (a[:, 3].astype(np.int32) | (a[:, 4].astype(np.int32) << 8)).astype(np.int32)
    # An angle_q6 of 360 deg or more cannot come from a sane device; fold it like the SDK would
    # not, but keep the value inside the documented [0, 360) range for every consumer.
    angle = np.where(angle >= ANGLE_FULL_Q6, angle - ANGLE_FULL_Q6, angle).astype(np.int32)
    return Measurements(angle, dist, (b0 & 0xFC).astype(np.uint8), (b0 & 1).astype(bool))


class StandardNodeDecoder:
    """Streaming decoder of standard nodes.

    The only framing is two check bits per node (S != !S, C = 1), which 1 in 4 random byte pairs
    pass, so alignment is trusted only after ``sync_nodes`` consecutive valid nodes (§5). An
    invalid node while aligned counts as one bad packet and starts a resync at the next byte.
    """

    PACKET = 5

    def __init__(self, sync_nodes: int = 4) -> None:
        if sync_nodes < 1:
            raise RPLidarProtocolError(f"sync_nodes must be >= 1, got {sync_nodes}")
        self.sync_nodes = sync_nodes
        self._buf = bytearray()
        self.aligned = False
        self.good = 0
        self.bad = 0
        self.discarded_bytes = 0
        self.resyncs = 0

    def reset(self) -> None:
        self._buf.clear()
        self.aligned = False

    def feed(self, data: bytes) -> Measurements:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise RPLidarProtocolError(f"feed() takes bytes, got {type(data).__name__}")
        self._buf += data
        out: list[Measurements] = []
        P = self.PACKET
        while True:
            buf = self._buf
            if not self.aligned:
                need = P * self.sync_nodes
                if len(buf) < need:
                    return Measurements.concat(out)
                arr = np.frombuffer(bytes(buf), dtype=np.uint8)
                v = _node_valid(arr[:-1], arr[1:])  # v[i]: a node could start at byte i
                m = len(arr) - need + 1  # candidate starts with room for sync_nodes nodes
                ok = v[:m].copy()
                for k in range(1, self.sync_nodes):
                    ok &= v[k * P:k * P + m]
                hits = np.flatnonzero(ok)
                if hits.size == 0:
                    self.discarded_bytes += m
                    del buf[:m]
                    return Measurements.concat(out)
                start = int(hits[0])
                self.discarded_bytes += start
                del buf[:start]
                self.aligned = True
                self.resyncs += 1
            n = len(buf) // P
            if n == 0:
                return Measurements.concat(out)
            rows = np.frombuffer(bytes(buf[:n * P]), dtype=np.uint8).reshape(n, P)
            bad = ~_node_valid(rows[:, 0], rows[:, 1])
            if bad.any():
                f = int(np.argmax(bad))
                if f:
                    out.append(_nodes_from_rows(rows[:f]))
                    self.good += f
                self.bad += 1
                self.aligned = False
                self.discarded_bytes += 1
                del buf[:f * P + 1]
                continue
            out.append(_nodes_from_rows(rows))
            self.good += n
            del buf[:n * P]
            return Measurements.concat(out)


# --------------------------------------------------------------------------------------------
# Capsules: common header (§6) and the SDK angle interpolation (§9)


def _capsule_checksum(body: bytes | np.ndarray) -> int:
    return int(np.bitwise_xor.reduce(np.frombuffer(bytes(body), dtype=np.uint8))) if len(body) else 0


def _capsule_header(start_q6: int, new_stream: bool, body: bytes) -> bytes:
    if not 0 <= start_q6 < ANGLE_FULL_Q6:
        raise RPLidarProtocolError(f"capsule start angle_q6 must be in [0, 23040), got {start_q6}")
    word = struct.pack("<H", start_q6 | (0x8000 if new_stream else 0))
    chk = _capsule_checksum(word + body)
    return bytes((0xA0 | (chk & 0x0F), 0x50 | (chk >> 4))) + word


def capsule_header_ok(packet: bytes | bytearray | memoryview) -> bool:
    """Sync in the high nibbles and the checksum (XOR of bytes 2..end) in the low nibbles."""
    if len(packet) < 4 or (packet[0] & 0xF0) != 0xA0 or (packet[1] & 0xF0) != 0x50:
        return False
    return (packet[0] & 0x0F) | ((packet[1] & 0x0F) << 4) == _capsule_checksum(packet[2:])


def _start_q6(packet: np.ndarray) -> np.ndarray:
    """start_angle_q6 of packets (rows), without the S bit."""
    return (packet[:, 2].astype(np.int64) | (packet[:, 3].astype(np.int64) << 8)) & 0x7FFF


def _new_stream(packet: np.ndarray) -> np.ndarray:
    return (packet[:, 3] & 0x80) != 0


def capsule_raw_angles_q16(start_q6_prev: np.ndarray, start_q6_next: np.ndarray, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """(raw_q16[K, samples], inc_q16[K]) exactly as the SDK interpolates (§9 steps 1-4).

    raw_q16 may exceed 360 deg (it is not wrapped before compensation, as in the SDK).
    """
    p8 = np.asarray(start_q6_prev, dtype=np.int64) << 2
    c8 = np.asarray(start_q6_next, dtype=np.int64) << 2
    diff = c8 - p8
    diff = np.where(p8 > c8, diff + (360 << 8), diff)
    if samples == 32:
        inc = diff << 3
    elif samples == 96:
        inc = (diff << 3) // 3
    elif samples == 40:
        inc = (diff << 8) // 40
    else:
        raise RPLidarProtocolError(f"no capsule format has {samples} samples")
    k = np.arange(samples, dtype=np.int64)
    raw = (p8 << 8)[:, None] + inc[:, None] * k[None, :]
    return raw, inc


def _sync_flags(raw_q16: np.ndarray, inc_q16: np.ndarray) -> np.ndarray:
    """Revolution start: the last sample whose raw angle lies in [360 - inc, 360) (§10)."""
    inc = inc_q16[:, None]
    return ((raw_q16 + inc) % ANGLE_FULL_Q16) < inc


def _finish_angles(raw_q16: np.ndarray, comp_q16: np.ndarray) -> np.ndarray:
    a = (raw_q16 - comp_q16) >> 10  # arithmetic shift floors, as in the SDK
    a = np.where(a < 0, a + ANGLE_FULL_Q6, a)
    a = np.where(a >= ANGLE_FULL_Q6, a - ANGLE_FULL_Q6, a)
    return a


# --------------------------------------------------------------------------------------------
# Legacy express capsule (0x82), §6


def encode_legacy_capsule(start_q6: int, new_stream: bool, dist_mm: np.ndarray, dtheta_q3: np.ndarray) -> bytes:
    """84-byte capsule: 32 distances (mm, 0..16383) and 32 unsigned angle compensations (1/8 deg, 0..63)."""
    d = np.asarray(dist_mm, dtype=np.int64)
    t = np.asarray(dtheta_q3, dtype=np.int64)
    if d.shape != (32,) or t.shape != (32,):
        raise RPLidarProtocolError(f"legacy capsule needs 32 distances and 32 dtheta, got {d.shape}, {t.shape}")
    if d.min() < 0 or d.max() > 0x3FFF:
        raise RPLidarProtocolError("legacy capsule distance must be 0..16383 mm")
    if t.min() < 0 or t.max() > 63:
        raise RPLidarProtocolError("legacy capsule dtheta must be 0..63 (1/8 deg)")
    d1, d2, t1, t2 = d[0::2], d[1::2], t[0::2], t[1::2]
    w1 = (d1 << 2) | (t1 >> 4)
    w2 = (d2 << 2) | (t2 >> 4)
    cab = np.empty((16, 5), dtype=np.uint8)
    cab[:, 0], cab[:, 1] = w1 & 0xFF, w1 >> 8
    cab[:, 2], cab[:, 3] = w2 & 0xFF, w2 >> 8
    cab[:, 4] = (t1 & 0xF) | ((t2 & 0xF) << 4)
    body = cab.tobytes()
    return _capsule_header(start_q6, new_stream, body) + body


def decode_legacy_pairs(prev: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    """Decode capsules ``prev`` (K x 84) given the start angle of each one's successor."""
    K = prev.shape[0]
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 32)
    cab = prev[:, 4:].reshape(K, 16, 5).astype(np.int64)
    w1 = cab[:, :, 0] | (cab[:, :, 1] << 8)
    w2 = cab[:, :, 2] | (cab[:, :, 3] << 8)
    dist = np.empty((K, 32), dtype=np.int64)
    dth = np.empty((K, 32), dtype=np.int64)
    dist[:, 0::2], dist[:, 1::2] = w1 >> 2, w2 >> 2
    dth[:, 0::2] = ((w1 & 3) << 4) | (cab[:, :, 4] & 0xF)
    dth[:, 1::2] = ((w2 & 3) << 4) | (cab[:, :, 4] >> 4)
    angle = _finish_angles(raw, dth << 13)  # dtheta is unsigned and subtracted (§6)
    sync = _sync_flags(raw, inc)
    d = dist.reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), (d << 2).astype(np.int32),
                        np.where(d != 0, 188, 0).astype(np.uint8), sync.reshape(-1))


# --------------------------------------------------------------------------------------------
# Dense capsule (0x85), §7


def encode_dense_capsule(start_q6: int, new_stream: bool, dist_mm: np.ndarray) -> bytes:
    d = np.asarray(dist_mm, dtype=np.int64)
    if d.shape != (40,):
        raise RPLidarProtocolError(f"dense capsule needs 40 distances, got {d.shape}")
    if d.min() < 0 or d.max() > 0xFFFF:
        raise RPLidarProtocolError("dense capsule distance must be 0..65535 mm")
    body = d.astype("<u2").tobytes()
    return _capsule_header(start_q6, new_stream, body) + body


def decode_dense_pairs(prev: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    K = prev.shape[0]
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 40)
    body = prev[:, 4:].astype(np.int64)
    dist = body[:, 0::2] | (body[:, 1::2] << 8)
    angle = _finish_angles(raw, np.zeros_like(raw))
    sync = _sync_flags(raw, inc)
    d = dist.reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), (d << 2).astype(np.int32),
                        np.where(d != 0, 188, 0).astype(np.uint8), sync.reshape(K * 40))


# --------------------------------------------------------------------------------------------
# Ultra capsule (0x84), §8


_VBS_SCALED = np.array([3328, 1792, 1280, 512, 0], dtype=np.int64)
_VBS_TARGET = np.array([16384, 4096, 2048, 512, 0], dtype=np.int64)
_VBS_LEVEL = np.array([4, 3, 2, 1, 0], dtype=np.int64)


def varbitscale_decode(scaled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """12-bit major -> (mm, scale level) (§8.1)."""
    s = np.asarray(scaled, dtype=np.int64)
    if s.size and (s.min() < 0 or s.max() > 4095):
        raise RPLidarProtocolError("varbitscale value must be 0..4095")
    idx = np.searchsorted(-_VBS_SCALED, -s, side="left")  # first table row with scaled_base <= s
    lvl = _VBS_LEVEL[idx]
    return _VBS_TARGET[idx] + ((s - _VBS_SCALED[idx]) << lvl), lvl


def varbitscale_encode(mm: np.ndarray) -> np.ndarray:
    """mm -> 12-bit major, truncating the step, capped at 4095 (§8.1)."""
    v = np.asarray(mm, dtype=np.int64)
    if v.size and v.min() < 0:
        raise RPLidarProtocolError("varbitscale distance must be >= 0")
    idx = np.searchsorted(-_VBS_TARGET, -v, side="left")
    lvl = _VBS_LEVEL[idx]
    return np.minimum(_VBS_SCALED[idx] + ((v - _VBS_TARGET[idx]) >> lvl), 4095)


_ULTRA_OFFSET_NEAR_Q16 = int(7.5 * 3.1415926535 * (1 << 16) / 180.0)  # 8578
_ULTRA_OFFSET_BASE_Q16 = int(8 * 3.1415926535 * (1 << 16) / 180)  # 9150


def ultra_angle_offset_q16(dist_q2: np.ndarray) -> np.ndarray:
    """Optical-model angle offset in degrees x 65536, subtracted from the raw angle (§8.3)."""
    d = np.asarray(dist_q2, dtype=np.int64)
    far = d >= 200
    k2 = np.where(far, 98361 // np.where(far, d, 1), 0)
    off_rad = np.where(far, _ULTRA_OFFSET_BASE_Q16 - (k2 << 6) - (k2 * k2 * k2) // 98304, _ULTRA_OFFSET_NEAR_Q16)
    # C: (int)(offset * 180 / 3.14159265) -- integer multiply, double divide, truncation toward 0
    return np.trunc((off_rad * 180) / 3.14159265).astype(np.int64)


def ultra_angle_offset_deg(dist_mm: np.ndarray) -> np.ndarray:
    """The same offset in degrees for a distance in (integer) millimetres."""
    return ultra_angle_offset_q16(np.asarray(dist_mm, dtype=np.int64) * 4) / 65536.0


def _sext10(v: np.ndarray) -> np.ndarray:
    v = v & 0x3FF
    return np.where(v >= 512, v - 1024, v)


def decode_ultra_pairs(prev: np.ndarray, next_first_major: np.ndarray, next_start_q6: np.ndarray) -> Measurements:
    """Decode ultra capsules ``prev`` (K x 132); each one's successor supplies its start angle and
    its cabin 0 major (predict2 of cabin 31 is based on it)."""
    K = prev.shape[0]
    cab = prev[:, 4:].reshape(K, 32, 4).astype(np.int64)
    c = cab[:, :, 0] | (cab[:, :, 1] << 8) | (cab[:, :, 2] << 16) | (cab[:, :, 3] << 24)
    major = c & 0xFFF
    p1 = _sext10(c >> 12)
    p2 = _sext10(c >> 22)
    major_next = np.concatenate([major[:, 1:], np.asarray(next_first_major, dtype=np.int64).reshape(K, 1)], axis=1)
    m1, l1 = varbitscale_decode(major)
    m2, l2 = varbitscale_decode(major_next)
    use_next = (m1 == 0) & (m2 != 0)
    base1 = np.where(use_next, m2, m1)
    lv1 = np.where(use_next, l2, l1)
    d = np.empty((K, 32, 3), dtype=np.int64)
    d[:, :, 0] = m1
    d[:, :, 1] = np.where((p1 == 511) | (p1 == -512), 0, base1 + (p1 << lv1))
    d[:, :, 2] = np.where((p2 == 511) | (p2 == -512), 0, m2 + (p2 << l2))
    dq2 = d.reshape(K, 96) << 2
    raw, inc = capsule_raw_angles_q16(_start_q6(prev), next_start_q6, 96)
    angle = _finish_angles(raw, ultra_angle_offset_q16(dq2))
    sync = _sync_flags(raw, inc)
    # A negative predicted distance is not a measurement (the SDK would wrap it to a huge u32).
    dq2 = np.maximum(dq2, 0).reshape(-1)
    return Measurements(angle.reshape(-1).astype(np.int32), dq2.astype(np.int32),
                        np.where(dq2 != 0, 188, 0).astype(np.uint8), sync.reshape(-1))


@dataclasses.dataclass
class UltraEncoding:
    """An encoded ultra capsule body and the distances a decoder will reconstruct from it."""

    cabins: np.ndarray  # uint32[32]
    decoded_mm: np.ndarray  # int64[96]


def encode_ultra_cabins(dist_mm: np.ndarray, next_first_mm: int) -> UltraEncoding:
    """Encode 96 distances (mm, 0 = invalid) as 32 ultra cabins.

    ``next_first_mm`` is the first distance of the next capsule: predict2 of cabin 31 is relative
    to its major (§8.2). A predicted sample whose difference from its base does not fit the 10-bit
    predictor (or would decode to <= 0) is sent as invalid (+511): the encoding cannot express it.
    Predictions round to the nearest step of the base's scale.
    """
    d = np.ascontiguousarray(dist_mm, dtype=np.int64)
    if d.shape != (96,):
        raise RPLidarProtocolError(f"ultra capsule needs 96 distances, got {d.shape}")
    if d.min() < 0 or int(next_first_mm) < 0:
        raise RPLidarProtocolError("ultra capsule distances must be >= 0 mm")
    cabins = np.empty(32, np.int64)
    decoded = np.empty(96, np.int64)
    _encode_ultra_kernel(d, int(next_first_mm), cabins, decoded)
    return UltraEncoding(cabins.astype(np.uint32), decoded)


@njit(cache=True, nogil=True)
def _vbs_encode1(v):
    if v >= 16384:
        return min(3328 + ((v - 16384) >> 4), 4095)
    if v >= 4096:
        return 1792 + ((v - 4096) >> 3)
    if v >= 2048:
        return 1280 + ((v - 2048) >> 2)
    if v >= 512:
        return 512 + ((v - 512) >> 1)
    return v


@njit(cache=True, nogil=True)
def _predict1(target, base, lvl):
    """(10-bit predictor, the distance it decodes to) for target relative to base at scale lvl."""
    step = np.int64(1) << lvl
    p = (target - base + (step >> 1)) // step  # nearest step (floor division, as numpy's)
    if target <= 0 or p < -511 or p > 510:
        return np.int64(511), np.int64(0)
    dec = base + p * step
    if dec <= 0:
        return np.int64(511), np.int64(0)
    return p, dec


@njit(cache=True, nogil=True)
def _encode_ultra_kernel(d, next_first_mm, cabins, decoded):
    for j in range(32):
        major = _vbs_encode1(d[3 * j])
        major2 = _vbs_encode1(d[3 * j + 3]) if j < 31 else _vbs_encode1(next_first_mm)
        m1, l1 = _vbs_decode1(major)
        m2, l2 = _vbs_decode1(major2)
        b1, lb1 = m1, l1
        if m1 == 0 and m2 != 0:
            b1, lb1 = m2, l2
        p1, dec1 = _predict1(d[3 * j + 1], b1, lb1)
        p2, dec2 = _predict1(d[3 * j + 2], m2, l2)
        cabins[j] = major | ((p1 & 0x3FF) << 12) | ((p2 & 0x3FF) << 22)
        decoded[3 * j] = m1
        decoded[3 * j + 1] = dec1
        decoded[3 * j + 2] = dec2


def encode_ultra_capsule(start_q6: int, new_stream: bool, cabins: np.ndarray) -> bytes:
    cabins = np.asarray(cabins, dtype=np.int64)
    if cabins.shape != (32,):
        raise RPLidarProtocolError(f"ultra capsule needs 32 cabins, got {cabins.shape}")
    if cabins.min() < 0 or cabins.max() > 0xFFFFFFFF:
        raise RPLidarProtocolError("ultra cabin must be a u32")
    body = cabins.astype("<u4").tobytes()
    return _capsule_header(start_q6, new_stream, body) + body


# --------------------------------------------------------------------------------------------
# The compiled decoder of the streaming path. ``decode_*_pairs`` above are the vectorised
# reference (tested against §14 and the real recording); this kernel does the same integer
# arithmetic sample by sample, because a capsule per read is the common case and numpy's per-call
# overhead would dominate (bench/bench_rplidar.py); the tests hold the two equal.


@njit(cache=True, nogil=True)
def _vbs_decode1(s):
    if s >= 3328:
        return 16384 + ((s - 3328) << 4), 4
    if s >= 1792:
        return 4096 + ((s - 1792) << 3), 3
    if s >= 1280:
        return 2048 + ((s - 1280) << 2), 2
    if s >= 512:
        return 512 + ((s - 512) << 1), 1
    return s, 0


@njit(cache=True, nogil=True)
def _ultra_offset1(dq2):
    off = 8578  # int(7.5 deg in rad * 65536)
    if dq2 >= 200:
        k2 = 98361 // dq2
        off = 9150 - (k2 << 6) - (k2 * k2 * k2) // 98304
    return np.int64((off * 180) / 3.14159265)  # C cast: truncation toward zero


@njit(cache=True, nogil=True)
def _emit(i, raw, inc, comp, dq2, angle_out, dist_out, sync_out):
    full16 = 360 << 16
    full6 = 360 << 6
    sync_out[i] = ((raw + inc) % full16) < inc
    a = (raw - comp) >> 10
    if a < 0:
        a += full6
    if a >= full6:
        a -= full6
    angle_out[i] = a
    dist_out[i] = dq2 if dq2 > 0 else 0


@njit(cache=True, nogil=True)
def _capsule_pairs_kernel(fmt, rows, pair_prev, pair_next, angle_out, dist_out, sync_out):
    """Decode rows[pair_prev[k]] using its successor rows[pair_next[k]] (§6-§10)."""
    for k in range(pair_prev.shape[0]):
        P = rows[pair_prev[k]]
        C = rows[pair_next[k]]
        p8 = ((np.int64(P[2]) | (np.int64(P[3]) << 8)) & 0x7FFF) << 2
        c8 = ((np.int64(C[2]) | (np.int64(C[3]) << 8)) & 0x7FFF) << 2
        diff = c8 - p8
        if p8 > c8:
            diff += 360 << 8
        raw = p8 << 8
        if fmt == 0x82:
            inc = diff << 3
            base = k * 32
            for j in range(16):
                o = 4 + 5 * j
                w1 = np.int64(P[o]) | (np.int64(P[o + 1]) << 8)
                w2 = np.int64(P[o + 2]) | (np.int64(P[o + 3]) << 8)
                b4 = np.int64(P[o + 4])
                t1 = ((w1 & 3) << 4) | (b4 & 0xF)
                t2 = ((w2 & 3) << 4) | (b4 >> 4)
                _emit(base + 2 * j, raw, inc, t1 << 13, (w1 >> 2) << 2, angle_out, dist_out, sync_out)
                raw += inc
                _emit(base + 2 * j + 1, raw, inc, t2 << 13, (w2 >> 2) << 2, angle_out, dist_out, sync_out)
                raw += inc
        elif fmt == 0x85:
            inc = (diff << 8) // 40
            base = k * 40
            for j in range(40):
                d = np.int64(P[4 + 2 * j]) | (np.int64(P[5 + 2 * j]) << 8)
                _emit(base + j, raw, inc, 0, d << 2, angle_out, dist_out, sync_out)
                raw += inc
        else:
            inc = (diff << 3) // 3
            base = k * 96
            for j in range(32):
                o = 4 + 4 * j
                c = np.int64(P[o]) | (np.int64(P[o + 1]) << 8) | (np.int64(P[o + 2]) << 16) | (np.int64(P[o + 3]) << 24)
                if j < 31:
                    major2 = np.int64(P[o + 4]) | ((np.int64(P[o + 5]) & 0xF) << 8)
                else:
                    major2 = np.int64(C[4]) | ((np.int64(C[5]) & 0xF) << 8)
                p1 = (c >> 12) & 0x3FF
                if p1 >= 512:
                    p1 -= 1024
                p2 = (c >> 22) & 0x3FF
                if p2 >= 512:
                    p2 -= 1024
                m1, l1 = _vbs_decode1(c & 0xFFF)
                m2, l2 = _vbs_decode1(major2)
                b1, lb1 = m1, l1
                if m1 == 0 and m2 != 0:
                    b1, lb1 = m2, l2
                d0 = m1
                d1 = 0 if (p1 == 511 or p1 == -512) else b1 + (p1 << lb1) if p1 >= 0 else b1 - ((-p1) << lb1)
                d2 = 0 if (p2 == 511 or p2 == -512) else m2 + (p2 << l2) if p2 >= 0 else m2 - ((-p2) << l2)
                for q, d in enumerate((d0, d1, d2)):
                    dq2 = d << 2 if d >= 0 else -((-d) << 2)
                    _emit(base + 3 * j + q, raw, inc, _ultra_offset1(dq2), dq2, angle_out, dist_out, sync_out)
                    raw += inc


@njit(cache=True, nogil=True)
def _ultra_offsets_kernel(dq2, out):
    for i in range(dq2.shape[0]):
        out[i] = _ultra_offset1(dq2[i])


def ultra_offsets_q16(dist_q2: np.ndarray) -> np.ndarray:
    """Compiled ``ultra_angle_offset_q16`` for the emulator's per-sample loop (same values)."""
    d = np.ascontiguousarray(dist_q2, dtype=np.int64)
    out = np.empty(d.shape, np.int64)
    _ultra_offsets_kernel(d.reshape(-1), out.reshape(-1))
    return out


def decode_capsule_pairs(stream: StreamType, rows: np.ndarray, pair_prev: np.ndarray, pair_next: np.ndarray) -> Measurements:
    """Compiled decode of capsule pairs (the streaming path); equal to ``decode_*_pairs``."""
    n = stream.samples_per_packet * pair_prev.shape[0]
    angle = np.empty(n, np.int32)
    dist = np.empty(n, np.int32)
    sync = np.empty(n, np.bool_)
    _capsule_pairs_kernel(int(stream.value), np.ascontiguousarray(rows, dtype=np.uint8),
                          np.ascontiguousarray(pair_prev, dtype=np.int64), np.ascontiguousarray(pair_next, dtype=np.int64),
                          angle, dist, sync)
    return Measurements(angle, dist, np.where(dist != 0, 188, 0).astype(np.uint8), sync)


def warm_up() -> None:
    """Compile (or load from cache) the kernel for every format: call from a service's start()."""
    for st in (StreamType.EXPRESS, StreamType.DENSE, StreamType.ULTRA):
        rows = np.zeros((2, st.packet_size), np.uint8)
        decode_capsule_pairs(st, rows, np.array([0]), np.array([1]))
    encode_ultra_cabins(np.zeros(96, np.int64), 0)


# --------------------------------------------------------------------------------------------
# Streaming capsule decoder


class CapsuleDecoder:
    """Streaming decoder of legacy (0x82), dense (0x85) or ultra (0x84) capsules.

    A capsule is emitted only when its successor arrives (the successor's start angle, and for
    ultra its first major, are needed). The previous capsule is dropped -- no interpolation across
    the gap -- when the successor has the S bit (stream restart, §6), or when a bad packet or
    garbage came in between.
    """

    def __init__(self, stream: StreamType) -> None:
        if stream is StreamType.STANDARD:
            raise RPLidarProtocolError("standard nodes are not capsules: use StandardNodeDecoder")
        self.stream = stream
        self.size = stream.packet_size
        self._buf = bytearray()
        self._prev: bytes | None = None
        self.aligned = False
        self.good = 0
        self.bad = 0
        self.discarded_bytes = 0
        self.stream_restarts = 0

    def reset(self) -> None:
        self._buf.clear()
        self._prev = None
        self.aligned = False

    def feed(self, data: bytes) -> Measurements:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise RPLidarProtocolError(f"feed() takes bytes, got {type(data).__name__}")
        self._buf += data
        buf = self._buf
        size = self.size
        if len(buf) < size:
            return Measurements.empty()
        packets: list[bytes] = []
        breaks: list[bool] = []  # True: the prev capsule must not be paired with this one
        pos = 0
        gap = False
        n = len(buf)
        while n - pos >= size:
            pkt = buf[pos:pos + size]
            if capsule_header_ok(pkt):
                packets.append(bytes(pkt))
                breaks.append(gap)
                gap = False
                self.aligned = True
                self.good += 1
                pos += size
                continue
            if self.aligned:
                self.bad += 1  # lost a packet: corrupted or misaligned
                self.aligned = False
            gap = True
            # search for the next plausible header: sync nibbles, then the checksum
            arr = np.frombuffer(bytes(buf[pos + 1:n - 1]), dtype=np.uint8)
            nxt = np.frombuffer(bytes(buf[pos + 2:n]), dtype=np.uint8)
            cand = np.flatnonzero(((arr & 0xF0) == 0xA0) & ((nxt & 0xF0) == 0x50)) + pos + 1
            found = -1
            for c in cand:
                c = int(c)
                if n - c < size:
                    found = c  # cannot check yet: keep from here
                    break
                if capsule_header_ok(buf[c:c + size]):
                    found = c
                    break
            if found < 0:
                newpos = max(pos + 1, n - 1)  # the last byte could start a header
                self.discarded_bytes += newpos - pos
                pos = newpos
                break
            self.discarded_bytes += found - pos
            pos = found
        del buf[:pos]
        out = self._decode(packets, breaks)
        if gap:  # garbage after the last good capsule: its successor is not the next one we see
            self._prev = None
        return out

    def _decode(self, packets: list[bytes], breaks: list[bool]) -> Measurements:
        if not packets:
            return Measurements.empty()
        have_prev = self._prev is not None
        blob = (self._prev if have_prev else b"") + b"".join(packets)
        rows = np.frombuffer(blob, dtype=np.uint8).reshape(-1, self.size)
        first = 1 if have_prev else 0
        restart = (rows[first:, 3] & 0x80) != 0
        self.stream_restarts += int(restart.sum())
        # pair row i with row i + 1 unless the later one restarts the stream or follows a gap
        cont = ~(restart | np.asarray(breaks, dtype=bool))
        nxt = np.arange(first, rows.shape[0])
        keep = cont & (nxt >= 1)
        self._prev = bytes(rows[-1])  # the newest capsule waits for its successor
        if not keep.any():
            return Measurements.empty()
        return decode_capsule_pairs(self.stream, rows, nxt[keep] - 1, nxt[keep])


def make_stream_decoder(stream: StreamType) -> StandardNodeDecoder | CapsuleDecoder:
    return StandardNodeDecoder() if stream is StreamType.STANDARD else CapsuleDecoder(stream)


__all__ = [
    "RPLidarProtocolError", "Cmd", "AnsType", "ConfType", "SendMode", "HealthStatus", "StreamType",
    "encode_request", "request_express_scan", "request_get_conf", "request_motor_pwm", "request_acc_board_flag",
    "Request", "RequestParser", "Descriptor", "find_descriptor", "DeviceInfo", "HealthInfo", "SampleRate",
    "encode_conf_answer", "decode_conf_payload", "conf_u8", "conf_u16", "conf_u32", "conf_name", "ScanMode",
    "encode_acc_board_flag_answer", "decode_acc_board_flag", "ACC_BOARD_FLAG_MOTOR_CTRL", "reset_banner",
    "Measurements", "encode_standard_nodes", "decode_standard_nodes", "StandardNodeDecoder",
    "capsule_header_ok", "capsule_raw_angles_q16", "encode_legacy_capsule", "decode_legacy_pairs",
    "encode_dense_capsule", "decode_dense_pairs", "varbitscale_decode", "varbitscale_encode",
    "ultra_angle_offset_q16", "ultra_angle_offset_deg", "decode_ultra_pairs", "UltraEncoding",
    "encode_ultra_cabins", "encode_ultra_capsule", "CapsuleDecoder", "make_stream_decoder",
]
