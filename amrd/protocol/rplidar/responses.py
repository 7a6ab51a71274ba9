"""Response descriptors (30-bit length + 2-bit send mode, §3) and the single-response payloads
(GET_INFO, GET_HEALTH, GET_SAMPLERATE, GET_LIDAR_CONF, GET_ACC_BOARD_FLAG, §4.2-§4.4), the RESET
banner."""

from __future__ import annotations

import dataclasses
import struct

from .constants import (
    DESCRIPTOR_SIZE,
    SYNC_DESCRIPTOR,
    AnsType,
    HealthStatus,
    RPLidarProtocolError,
    SendMode,
    StreamType,
)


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
