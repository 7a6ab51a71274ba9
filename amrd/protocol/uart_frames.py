"""UART feedback frames from the MCU to the computer (seed Table 3.2, §3.2).

A frame is ``start sequence | message id | payload [| checksum]``. The start sequence comes from
config (``mcu.uart.start_sequence``, default AA 55); the payload length is fixed by the id; all
bytes are uint8 and a float is sign (0 = +, 1 = -), integer part (0..255) and hundredths (0..99).
The seed's frames end there (no end marker, no check); ``checksum=True`` appends one byte, the
XOR of the id and payload bytes, which the emulated MCU can also produce.

  id   name          payload                                              values
  1-3  loc_x/y/theta sign, integer, hundredths                            value (float)
  5,6  path_x/y      sign, integer, hundredths                            value
  10   drive         keyboard enable, forward, reverse, left, right       booleans
  11   enable        LRB, PRB                                             lrb, prb (bool)
  12   omega_wheels  right float, left float                              omega_right, omega_left (rad/s)
  13   dc_motor      |DCr| as integer, |DCl| as integer, motor enable     dc_right, dc_left (int %), motor_enable
  14   motor_dir     motor enable, direction right, direction left        booleans (direction 1 = forward)
  15   i2c_bytes     the three value bytes of the last I2C write          b1, b2, b3 (int)
  16   dc_right      sign, integer, hundredths                            value (%)
  17   dc_left       sign, integer, hundredths                            value (%)

Table 3.2 labels both integer DC bytes of message 13 "DCr": the second is DCl. Message 13
carries magnitudes (a uint8 cannot hold a sign); the directions are message 14.

``UartFrameDecoder`` takes bytes in chunks of any size, finds start sequences, resynchronises
after garbage (a bad candidate frame only costs its first byte, so a real frame starting inside
it is still found) and counts good frames, bad frames and skipped bytes. Without a checksum a
frame is bad when its id is unknown or a payload byte is illegal (a boolean not 0/1, a sign not
0/1, hundredths above 99). ``feed`` never raises on content; ``FrameError`` is for misuse.

Pure: no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .fixedpoint import UART_SEED, FixedPointError


class FrameError(ValueError):
    """A value that cannot be framed, or bytes that are not a valid frame."""


_F = "float"
_B = "bool"
_U = "uint8"


@dataclass(frozen=True)
class FrameSpec:
    msg_id: int
    name: str
    fields: tuple[tuple[str, str], ...]  # (name, kind); a float takes 3 bytes, the others 1

    @property
    def payload_length(self) -> int:
        return sum(3 if k == _F else 1 for _, k in self.fields)


FRAME_SPECS: dict[int, FrameSpec] = {
    s.msg_id: s
    for s in (
        FrameSpec(1, "loc_x", (("value", _F),)),
        FrameSpec(2, "loc_y", (("value", _F),)),
        FrameSpec(3, "loc_theta", (("value", _F),)),
        FrameSpec(5, "path_x", (("value", _F),)),
        FrameSpec(6, "path_y", (("value", _F),)),
        FrameSpec(10, "drive", (("keyboard_enable", _B), ("forward", _B), ("reverse", _B), ("left", _B), ("right", _B))),
        FrameSpec(11, "enable", (("lrb", _B), ("prb", _B))),
        FrameSpec(12, "omega_wheels", (("omega_right", _F), ("omega_left", _F))),
        FrameSpec(13, "dc_motor", (("dc_right", _U), ("dc_left", _U), ("motor_enable", _B))),
        FrameSpec(14, "motor_dir", (("motor_enable", _B), ("dir_right", _B), ("dir_left", _B))),
        FrameSpec(15, "i2c_bytes", (("b1", _U), ("b2", _U), ("b3", _U))),
        FrameSpec(16, "dc_right", (("value", _F),)),
        FrameSpec(17, "dc_left", (("value", _F),)),
    )
}
FRAME_IDS_BY_NAME: dict[str, int] = {s.name: i for i, s in FRAME_SPECS.items()}
FRAME_SPECS_BY_NAME: dict[str, FrameSpec] = {s.name: s for s in FRAME_SPECS.values()}
_FIELD_NAMES: dict[str, frozenset[str]] = {s.name: frozenset(f for f, _ in s.fields) for s in FRAME_SPECS.values()}
MAX_PAYLOAD = max(s.payload_length for s in FRAME_SPECS.values())


@dataclass(frozen=True)
class UartFrame:
    msg_id: int
    name: str
    values: dict[str, Any]


def xor_checksum(data: bytes | bytearray | memoryview) -> int:
    c = 0
    for b in data:
        c ^= b
    return c


def _check_start(start_sequence: Sequence[int]) -> bytes:
    try:
        start = bytes(start_sequence)
    except (TypeError, ValueError):
        raise FrameError(f"start sequence must be bytes 0..255, got {start_sequence!r}") from None
    if not start:
        raise FrameError("start sequence must have at least one byte")
    return start


def encode_payload(msg_id: int, values: dict[str, Any]) -> bytes:
    spec = FRAME_SPECS.get(msg_id)
    if spec is None:
        raise FrameError(f"unknown UART message id {msg_id!r}")
    out = bytearray()
    for name, kind in spec.fields:
        if name not in values:
            raise FrameError(f"{spec.name} (id {msg_id}): missing value {name!r}")
        v = values[name]
        if kind == _F:
            try:
                out += UART_SEED.encode(v)
            except FixedPointError as exc:
                raise FrameError(f"{spec.name}.{name}: {exc}") from None
        elif kind == _B:
            if v not in (0, 1):  # True/False and 0/1
                raise FrameError(f"{spec.name}.{name}: expected a boolean, got {v!r}")
            out.append(int(v))
        else:
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 255:
                raise FrameError(f"{spec.name}.{name}: expected an integer 0..255, got {v!r}")
            out.append(v)
    extra = set(values) - {n for n, _ in spec.fields}
    if extra:
        raise FrameError(f"{spec.name} (id {msg_id}): unknown values {sorted(extra)}")
    return bytes(out)


def decode_payload(msg_id: int, payload: bytes) -> UartFrame:
    spec = FRAME_SPECS.get(msg_id)
    if spec is None:
        raise FrameError(f"unknown UART message id {msg_id}")
    if len(payload) != spec.payload_length:
        raise FrameError(f"{spec.name} (id {msg_id}): expected {spec.payload_length} payload bytes, got {len(payload)}")
    values: dict[str, Any] = {}
    pos = 0
    for name, kind in spec.fields:
        if kind == _F:
            try:
                values[name] = UART_SEED.decode(payload[pos : pos + 3])
            except FixedPointError as exc:
                raise FrameError(f"{spec.name}.{name}: {exc}") from None
            pos += 3
        elif kind == _B:
            b = payload[pos]
            if b > 1:
                raise FrameError(f"{spec.name}.{name}: boolean byte must be 0 or 1, got {b}")
            values[name] = bool(b)
            pos += 1
        else:
            values[name] = payload[pos]
            pos += 1
    return UartFrame(msg_id, spec.name, values)


def check_decoded_values(name: str, values: Any) -> None:
    """Raise ``FrameError`` naming what is wrong unless ``values`` are what ``decode_payload``
    gives for the frame called ``name``: exactly its fields, a float finite and within the UART's
    range, a boolean a bool, a uint8 an int 0..255 (a bus message carrying frames is checked with
    this, so a consumer can trust a frame it reads). Runs on every decode of a 50 Hz message in
    each subscriber: exact type tests and comparisons (NaN fails them), no per-field calls."""
    spec = FRAME_SPECS_BY_NAME.get(name) if type(name) is str else None
    if spec is None:
        raise FrameError(f"unknown UART frame {name!r}; one of {', '.join(FRAME_SPECS_BY_NAME)}")
    if type(values) is not dict:
        raise FrameError(f"{name}: values must be a map of its fields, got {type(values).__name__}")
    if values.keys() != _FIELD_NAMES[name]:
        raise FrameError(f"{name}: fields must be {[f for f, _ in spec.fields]}, got {sorted(map(str, values))}")
    top = UART_SEED.max_value
    for field_name, kind in spec.fields:
        v = values[field_name]
        t = type(v)
        if kind == _F:
            ok = (t is float or t is int) and -top <= v <= top
        elif kind == _B:
            ok = t is bool
        else:
            ok = t is int and 0 <= v <= 255
        if not ok:
            raise FrameError(f"{name}.{field_name}: expected {'a finite number' if kind == _F else 'a boolean' if kind == _B else 'an integer 0..255'}, got {v!r}")


def group_frames(frames: Sequence[UartFrame]) -> list[dict[str, dict[str, Any]]]:
    """Frames in arrival order -> rounds, each ``{name: values}``: a frame whose name the current
    round already has starts the next round (the MCU sends each frame once per feedback period),
    so no value is overwritten and a read that brought two periods gives two rounds."""
    rounds: list[dict[str, dict[str, Any]]] = []
    current: dict[str, dict[str, Any]] = {}
    for f in frames:
        if f.name in current:
            rounds.append(current)
            current = {}
        current[f.name] = f.values
    if current:
        rounds.append(current)
    return rounds


class UartFrameEncoder:
    """Builds frames as the MCU sends them (used by the MCU emulator and tests)."""

    def __init__(self, start_sequence: Sequence[int] = (0xAA, 0x55), checksum: bool = False) -> None:
        self.start = _check_start(start_sequence)
        self.checksum = bool(checksum)

    def encode(self, msg_id: int, values: dict[str, Any]) -> bytes:
        body = bytes([msg_id]) + encode_payload(msg_id, values)
        if self.checksum:
            body += bytes([xor_checksum(body)])
        return self.start + body

    def encode_frame(self, frame: UartFrame) -> bytes:
        return self.encode(frame.msg_id, frame.values)


@dataclass
class DecoderCounters:
    good: int = 0
    bad: int = 0  # candidate frames (start sequence found) that failed a check
    skipped_bytes: int = 0  # bytes discarded while looking for a start sequence or after a bad frame
    bytes_in: int = 0
    bad_by_reason: dict[str, int] = field(default_factory=dict)


class UartFrameDecoder:
    """Streaming decoder: ``feed(chunk) -> [UartFrame, ...]``."""

    def __init__(self, start_sequence: Sequence[int] = (0xAA, 0x55), checksum: bool = False) -> None:
        self.start = _check_start(start_sequence)
        self.checksum = bool(checksum)
        self.counters = DecoderCounters()
        self._buf = bytearray()
        self._overhead = len(self.start) + 1 + (1 if self.checksum else 0)

    def reset(self) -> None:
        """Forget a partial frame (after the port reconnects)."""
        self._buf.clear()

    def _bad(self, reason: str) -> None:
        self.counters.bad += 1
        self.counters.bad_by_reason[reason] = self.counters.bad_by_reason.get(reason, 0) + 1

    def feed(self, data: bytes | bytearray | memoryview) -> list[UartFrame]:
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise FrameError(f"feed() takes bytes, got {type(data).__name__}")
        self.counters.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[UartFrame] = []
        start = self.start
        ns = len(start)
        pos = 0
        n = len(buf)
        while True:
            i = buf.find(start, pos)
            if i < 0:
                # keep a tail that may be the beginning of a start sequence
                keep_from = max(pos, n - (ns - 1))
                self.counters.skipped_bytes += keep_from - pos
                pos = keep_from
                break
            self.counters.skipped_bytes += i - pos
            pos = i
            if n - pos < ns + 1:
                break  # need the id
            msg_id = buf[pos + ns]
            spec = FRAME_SPECS.get(msg_id)
            if spec is None:
                self._bad("unknown_id")
                pos += 1
                self.counters.skipped_bytes += 1
                continue
            total = self._overhead + spec.payload_length
            if n - pos < total:
                break  # wait for the rest
            body_end = pos + ns + 1 + spec.payload_length
            if self.checksum and xor_checksum(buf[pos + ns : body_end]) != buf[body_end]:
                self._bad("checksum")
                pos += 1
                self.counters.skipped_bytes += 1
                continue
            try:
                frame = decode_payload(msg_id, bytes(buf[pos + ns + 1 : body_end]))
            except FrameError:
                self._bad("payload")
                pos += 1
                self.counters.skipped_bytes += 1
                continue
            out.append(frame)
            self.counters.good += 1
            pos += total
        if pos:
            del buf[:pos]
        return out
