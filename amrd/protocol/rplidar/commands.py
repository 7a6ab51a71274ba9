"""Requests (host -> device) with their checksums (§2, §4), and ``RequestParser``, the device side,
which accepts every client's form (4/6/36-byte GET_LIDAR_CONF payloads, SDK 1.x and 2.x express
requests)."""

from __future__ import annotations

import dataclasses
import struct

from .constants import SYNC_REQUEST, Cmd, RPLidarProtocolError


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
_PAYLOAD_SIZES: dict[int, tuple[int, int]] = {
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
