"""I2C messages from the computer to the MCU (seed Table 3.1, §3.1).

Every message goes to the target address 0x08 and is written as one I2C write (smbus2
``i2c_msg.write(0x08, data)``) whose first data byte is the *data address* naming the message:

  0x01, 0x02, 0x03   localization x (m), y (m), theta (rad)     sign, integer, hundredths
  0x05, 0x06         next path point x, y (m)                   sign, integer, hundredths
  0x0A               keyboard command                           linear, angular, unused
  0x0B               enable bits                                LRB, PRB, unused
  0x10, 0x11         duty cycle right, left (%)                 sign, integer, hundredths

The seed uses four data bytes for every message; unused bytes are sent as 0x00. With the wide
float encoding (``mcu.i2c.encoding: wide``) float messages carry 5 value bytes (6 in total) and
the keyboard/enable messages keep their four bytes. Keyboard commands are int8 (-1 = 0xFF).

Decoding is strict about layout (known data address, exact length, legal float bytes) and raises
``I2CDecodeError`` only. It deliberately does *not* judge the content of the keyboard and enable
bytes: the MCU logic must keep its old enable value on anything but 0/1 (seed §3.1.2), so those
bytes are returned as received (keyboard bytes as int8).

Pure: no I/O.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from ..geometry import wrap_angle
from .fixedpoint import FixedPointError, FloatCodec, i2c_codec

MCU_I2C_ADDRESS = 0x08


class I2CDecodeError(ValueError):
    """Bytes that are not a valid Table 3.1 message."""


class DataAddress(enum.IntEnum):
    LOC_X = 0x01
    LOC_Y = 0x02
    LOC_THETA = 0x03
    PATH_X = 0x05
    PATH_Y = 0x06
    KEYBOARD = 0x0A
    ENABLE = 0x0B
    DC_RIGHT = 0x10
    DC_LEFT = 0x11


FLOAT_ADDRESSES = frozenset(
    {DataAddress.LOC_X, DataAddress.LOC_Y, DataAddress.LOC_THETA, DataAddress.PATH_X, DataAddress.PATH_Y, DataAddress.DC_RIGHT, DataAddress.DC_LEFT}
)
LOCALIZATION_ADDRESSES = (DataAddress.LOC_X, DataAddress.LOC_Y, DataAddress.LOC_THETA)
PATH_ADDRESSES = (DataAddress.PATH_X, DataAddress.PATH_Y)
SEED_MESSAGE_LENGTH = 4  # data address + 3 bytes (Table 3.1)


@dataclass(frozen=True)
class FloatMessage:
    """Localization coordinate, path point coordinate or duty cycle."""

    address: DataAddress
    value: float


@dataclass(frozen=True)
class KeyboardMessage:
    """Raw keyboard bytes as int8; legal values are -1, 0, 1 (the MCU ignores anything else)."""

    linear: int
    angular: int

    address = DataAddress.KEYBOARD


@dataclass(frozen=True)
class EnableMessage:
    """Raw LRB/PRB bytes; legal values are 0 and 1 (the MCU keeps its old value otherwise)."""

    lrb: int
    prb: int

    address = DataAddress.ENABLE


I2CMessage = FloatMessage | KeyboardMessage | EnableMessage


def _int8(b: int) -> int:
    return b - 256 if b >= 128 else b


class I2CCodec:
    """Encoder/decoder for one float encoding (``mcu.i2c.encoding``)."""

    def __init__(self, encoding: str = "seed") -> None:
        try:
            self.floats: FloatCodec = i2c_codec(encoding)
        except FixedPointError as exc:
            raise ValueError(str(exc)) from None
        self.encoding = encoding

    def message_length(self, address: int) -> int:
        if address in FLOAT_ADDRESSES:
            return 1 + self.floats.size
        return SEED_MESSAGE_LENGTH

    # --- encoding -------------------------------------------------------------------------
    def encode_float(self, address: DataAddress | int, value: float) -> bytes:
        """Raises ``FixedPointError`` (a ValueError) for a value the encoding cannot carry."""
        addr = DataAddress(address)
        if addr not in FLOAT_ADDRESSES:
            raise ValueError(f"data address 0x{int(addr):02X} ({addr.name}) does not carry a float")
        return bytes([addr]) + self.floats.encode(value)

    def encode_keyboard(self, linear: int, angular: int) -> bytes:
        for name, v in (("linear", linear), ("angular", angular)):
            if isinstance(v, bool) or v not in (-1, 0, 1):
                raise ValueError(f"keyboard {name} command must be -1, 0 or 1, got {v!r}")
        return bytes([DataAddress.KEYBOARD, linear & 0xFF, angular & 0xFF, 0x00])

    def encode_enable(self, lrb: bool | int, prb: bool | int) -> bytes:
        for name, v in (("LRB", lrb), ("PRB", prb)):
            if v not in (0, 1):
                raise ValueError(f"enable bit {name} must be 0 or 1, got {v!r}")
        return bytes([DataAddress.ENABLE, int(lrb), int(prb), 0x00])

    def encode(self, msg: I2CMessage) -> bytes:
        if isinstance(msg, FloatMessage):
            return self.encode_float(msg.address, msg.value)
        if isinstance(msg, KeyboardMessage):
            return self.encode_keyboard(msg.linear, msg.angular)
        if isinstance(msg, EnableMessage):
            return self.encode_enable(msg.lrb, msg.prb)
        raise TypeError(f"not an I2C message: {type(msg).__name__}")

    def heading_for_wire(self, theta: float) -> float:
        """``theta`` wrapped to (-pi, pi] and, if its rounding would leave [-pi, pi] (pi rounds to
        3.1416 at 0.0001), moved to the nearest encodable value inside: the seed's MCU refuses
        headings outside [-pi, pi], which would freeze its heading while the robot faces +-pi."""
        t = wrap_angle(float(theta))
        q = self.floats.quantize(t)
        if abs(q) > math.pi:
            inside = math.floor(math.pi * self.floats.scale) / self.floats.scale
            t = math.copysign(inside, t)
        return t

    def localization(self, x: float, y: float, theta: float) -> list[bytes]:
        """The three localization writes; theta goes through ``heading_for_wire``."""
        return [self.encode_float(a, v) for a, v in zip(LOCALIZATION_ADDRESSES, (x, y, self.heading_for_wire(theta)))]

    def path_point(self, x: float, y: float) -> list[bytes]:
        return [self.encode_float(a, v) for a, v in zip(PATH_ADDRESSES, (x, y))]

    def duty_cycles(self, dc_right: float, dc_left: float) -> list[bytes]:
        return [self.encode_float(DataAddress.DC_RIGHT, dc_right), self.encode_float(DataAddress.DC_LEFT, dc_left)]

    # --- decoding -------------------------------------------------------------------------
    def decode(self, data: bytes | bytearray | memoryview) -> I2CMessage:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise I2CDecodeError(f"expected bytes, got {type(data).__name__}")
        b = bytes(data)
        if not b:
            raise I2CDecodeError("empty I2C write")
        try:
            addr = DataAddress(b[0])
        except ValueError:
            raise I2CDecodeError(f"unknown data address 0x{b[0]:02X}") from None
        want = self.message_length(addr)
        if len(b) != want:
            raise I2CDecodeError(f"{addr.name} (0x{int(addr):02X}): expected {want} bytes, got {len(b)}")
        if addr in FLOAT_ADDRESSES:
            try:
                return FloatMessage(addr, self.floats.decode(b[1:]))
            except FixedPointError as exc:
                raise I2CDecodeError(f"{addr.name} (0x{int(addr):02X}): {exc}") from None
        if addr is DataAddress.KEYBOARD:
            return KeyboardMessage(_int8(b[1]), _int8(b[2]))
        return EnableMessage(b[1], b[2])
