"""Protocol constants: sync bytes, commands, answer and configuration types, send modes, health
status, the four measurement stream formats; ``RPLidarProtocolError``, the decoders' only error."""

from __future__ import annotations

import enum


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
