"""The seed's fixed-point float encoding (seed §3.1.2 for I2C, §3.2.2 for UART).

A float travels as a sign byte followed by base-100 digit bytes of its magnitude:

  seed (I2C, Table 3.1)   sign, integer part, hundredths            -> 3 bytes
  seed (UART, Table 3.2)  sign, integer part, hundredths            -> 3 bytes
  wide (I2C, §3.1.2 proposal, both extensions together)
                          sign, hundreds, units, hundredths, ten-thousandths -> 5 bytes

Exact rules (the seed leaves them implicit; these are what the firmware must do too):

* The magnitude is rounded half away from zero to the resolution (0.01 or 0.0001) *before* it is
  split, so a rounding that reaches 100 hundredths carries into the integer part:
  0.999 -> (+, 1, 0), never (+, 0, 100). The rounding is exact on the binary value received (the
  double nearest 1.115 is 1.11499999..., so it encodes as 1.11).
* The sign is that of the rounded value: -0.5 -> (-, 0, 50) keeps its sign although its integer
  part is 0; anything that rounds to zero is encoded as +0 (one encoding for zero).
* I2C bytes are int8: the sign is -1 (0xFF) or +1 (0x01) and the integer part is a non-negative
  int8, i.e. 0..127. The seed states a range of +-128.99, but 128 does not fit in an int8; the
  real range is +-127.99. UART bytes are uint8: the sign is 1 (negative) or 0 (positive) and
  the integer part is 0..255, so the range is +-255.99.
* Digit bytes of the wide form are 0..99 each: +-9999.9999 at 0.0001.
* NaN, inf and anything whose rounded magnitude does not fit are refused with
  ``FixedPointError`` (never wrapped or clamped). Decoding refuses a sign byte other than the two
  legal values, an integer byte out of range and a digit byte above 99.

Reconstruction is ``sign * (integer + hundredths / 100)``. The seed's text says "multiply the
integer part by the sign and add the fractional part / 100", which taken literally gives +0.5 for
-0.5 and -0.5 for -1.5; ``seed_text_reconstruction`` reproduces that reading for comparison only.

Pure: no I/O.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal
from typing import Literal


class FixedPointError(ValueError):
    """A value that cannot be encoded, or bytes that are not a valid encoding."""


@dataclass(frozen=True)
class FloatCodec:
    """One fixed-point layout. Use the module constants (``I2C_SEED`` ...) rather than building one."""

    name: str
    signed_bytes: bool  # True: int8 bytes, sign -1/+1 (I2C); False: uint8, sign 1/0 (UART)
    int_digits: int  # 1: one integer byte (0..int_byte_max); 2: hundreds and units, 0..99 each
    frac_digits: int  # base-100 fractional digit bytes: 1 -> 0.01, 2 -> 0.0001

    @property
    def size(self) -> int:
        """Bytes of one encoded float, sign included."""
        return 1 + self.int_digits + self.frac_digits

    @property
    def int_byte_max(self) -> int:
        return 127 if self.signed_bytes else 255

    @property
    def scale(self) -> int:
        """Encoded units per 1.0 (100 or 10000)."""
        return 100**self.frac_digits

    @property
    def resolution(self) -> float:
        return 1.0 / self.scale

    @property
    def max_int_part(self) -> int:
        return self.int_byte_max if self.int_digits == 1 else 100**self.int_digits - 1

    @property
    def max_value(self) -> float:
        """Largest magnitude that encodes (e.g. 127.99 for the seed's I2C layout)."""
        return self.max_units / self.scale

    @property
    def max_units(self) -> int:
        return (self.max_int_part + 1) * self.scale - 1

    # --- encoding -------------------------------------------------------------------------
    def quantize_units(self, value: float) -> int:
        """The signed integer number of resolution units ``value`` rounds to (half away from zero)."""
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise FixedPointError(f"{self.name}: expected a number, got {type(value).__name__}")
        v = float(value)
        if not math.isfinite(v):
            raise FixedPointError(f"{self.name}: cannot encode non-finite value {v}")
        # Exact decimal arithmetic on the binary value: abs(v) * scale in floating point can land
        # on .5 for a value just below a half unit (1.115 * 100 == 111.5, but the double 1.115
        # is 1.11499999...), which floor(x + 0.5) would round the wrong way.
        units = int((Decimal(abs(v)) * self.scale).to_integral_value(rounding=ROUND_HALF_UP))
        if units > self.max_units:
            raise FixedPointError(
                f"{self.name}: {v!r} is out of range: the encodable range is "
                f"+-{self.max_value:.{2 * self.frac_digits}f}"
            )
        return -units if v < 0 else units

    def quantize(self, value: float) -> float:
        """The value the receiver reconstructs from ``encode(value)``."""
        return self.quantize_units(value) / self.scale

    def encode(self, value: float) -> bytes:
        units = self.quantize_units(value)
        negative = units < 0
        mag = -units if negative else units
        int_part, frac = divmod(mag, self.scale)
        digits: list[int] = []
        if self.int_digits == 1:
            digits.append(int_part)
        else:
            digits.extend(_base100(int_part, self.int_digits))
        digits.extend(_base100(frac, self.frac_digits))
        if self.signed_bytes:
            sign = 0xFF if negative else 0x01
        else:
            sign = 0x01 if negative else 0x00
        return bytes([sign, *digits])

    # --- decoding -------------------------------------------------------------------------
    def decode(self, data: bytes | bytearray | memoryview) -> float:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise FixedPointError(f"{self.name}: expected bytes, got {type(data).__name__}")
        b = bytes(data)
        if len(b) != self.size:
            raise FixedPointError(f"{self.name}: expected {self.size} bytes, got {len(b)}")
        sign_byte = b[0]
        if self.signed_bytes:
            if sign_byte == 0x01:
                negative = False
            elif sign_byte == 0xFF:
                negative = True
            else:
                raise FixedPointError(f"{self.name}: sign byte must be 0x01 (+1) or 0xFF (-1), got 0x{sign_byte:02X}")
        else:
            if sign_byte > 1:
                raise FixedPointError(f"{self.name}: sign byte must be 0 or 1, got {sign_byte}")
            negative = sign_byte == 1
        pos = 1
        if self.int_digits == 1:
            int_part = b[1]
            if int_part > self.int_byte_max:
                raise FixedPointError(f"{self.name}: integer byte must be 0..{self.int_byte_max}, got {int_part}")
            pos = 2
        else:
            int_part = _from_base100(self.name, "integer", b[1 : 1 + self.int_digits])
            pos = 1 + self.int_digits
        frac = _from_base100(self.name, "fraction", b[pos:])
        mag = (int_part * self.scale + frac) / self.scale
        return -mag if negative else mag


def _base100(n: int, count: int) -> list[int]:
    out = [0] * count
    for i in range(count - 1, -1, -1):
        n, out[i] = divmod(n, 100)
    return out


def _from_base100(codec: str, what: str, digits: bytes) -> int:
    n = 0
    for d in digits:
        if d > 99:
            raise FixedPointError(f"{codec}: {what} digit byte must be 0..99, got {d}")
        n = n * 100 + d
    return n


I2C_SEED = FloatCodec("i2c-seed", signed_bytes=True, int_digits=1, frac_digits=1)
I2C_WIDE = FloatCodec("i2c-wide", signed_bytes=True, int_digits=2, frac_digits=2)
UART_SEED = FloatCodec("uart-seed", signed_bytes=False, int_digits=1, frac_digits=1)

I2CEncoding = Literal["seed", "wide"]
_I2C_CODECS = {"seed": I2C_SEED, "wide": I2C_WIDE}


def i2c_codec(encoding: str) -> FloatCodec:
    """The I2C float layout selected by ``mcu.i2c.encoding``."""
    try:
        return _I2C_CODECS[encoding]
    except KeyError:
        raise FixedPointError(f"unknown I2C float encoding {encoding!r}; one of {sorted(_I2C_CODECS)}") from None


def seed_text_reconstruction(sign: int, int_part: int, hundredths: int) -> float:
    """The seed's reconstruction read literally ("integer times sign, plus hundredths / 100").
    Wrong for negative values; kept only so tests can show where it differs."""
    return sign * int_part + hundredths / 100.0
