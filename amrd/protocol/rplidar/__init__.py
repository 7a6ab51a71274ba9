"""RPLIDAR A-series serial protocol (A3 focus), both directions, pure: bytes in, values out.

Reference: ``../shared/docs/rplidar-protocol.md`` (section numbers below refer to it). Used by the
host driver (``amrd.drivers.rplidar``) and by the device emulator (``amrd.sim.lidar_emulator``),
so the two cannot disagree about a bit.

Modules (everything public is re-exported here, ``from amrd.protocol import rplidar as P``):
  * ``constants``: commands, answer/configuration types, send modes, stream formats, the error;
  * ``commands``: requests (host -> device) with checksums, and ``RequestParser`` (device side)
    that accepts every client's form (4/6/36-byte GET_LIDAR_CONF payloads, SDK 1.x and 2.x
    express requests);
  * ``responses``: response descriptors (30-bit length + 2-bit send mode) and the single-response
    payloads (GET_INFO, GET_HEALTH, GET_SAMPLERATE, GET_LIDAR_CONF, GET_ACC_BOARD_FLAG), the RESET
    banner;
  * measurement formats: ``measurements`` (the decoded batch), ``standard`` (nodes, 0x81),
    ``capsules`` (legacy express 0x82, dense 0x85, ultra 0x84: encoders for the emulator and the
    compiled decoder, ``kernels``), decoded with exactly the Slamtec SDK's fixed-point arithmetic
    (§6-§10); ``stream``: streaming decoders that take arbitrary chunks, resynchronise after
    garbage and count good and bad packets;
  * ``reference``: the vectorised numpy decoder the compiled one is tested against (not
    re-exported: nothing on the robot uses it).

Decoded measurements keep the device's own units and angle sense: degrees clockwise seen from
above (``angle_q6`` = degrees x 64), distance in millimetres x 4 (``dist_q2``), quality on the
SDK's 0..255 scale (raw 6-bit quality x 4; capsules carry none, the SDK synthesises 188).
Conversion to the robot's counter-clockwise radians happens in the driver.

Every malformed input raises ``RPLidarProtocolError`` and nothing else.
"""

from .capsules import (
    UltraEncoding,
    capsule_header_ok,
    capsule_raw_angles_q16,
    decode_capsule_pairs,
    encode_dense_capsule,
    encode_legacy_capsule,
    encode_ultra_cabins,
    encode_ultra_capsule,
    ultra_offsets_q16,
    warm_up,
)
from .commands import (
    Request,
    RequestParser,
    encode_request,
    request_acc_board_flag,
    request_express_scan,
    request_get_conf,
    request_motor_pwm,
)
from .constants import (
    ANGLE_FULL_Q6,
    ANGLE_FULL_Q16,
    DESCRIPTOR_SIZE,
    SYNC_DESCRIPTOR,
    SYNC_REQUEST,
    AnsType,
    Cmd,
    ConfType,
    HealthStatus,
    RPLidarProtocolError,
    SendMode,
    StreamType,
)
from .measurements import Measurements
from .responses import (
    ACC_BOARD_FLAG_MOTOR_CTRL,
    Descriptor,
    DeviceInfo,
    HealthInfo,
    SampleRate,
    ScanMode,
    conf_name,
    conf_u8,
    conf_u16,
    conf_u32,
    decode_acc_board_flag,
    decode_conf_payload,
    encode_acc_board_flag_answer,
    encode_conf_answer,
    find_descriptor,
    reset_banner,
)
from .standard import StandardNodeDecoder, decode_standard_nodes, encode_standard_nodes
from .stream import CapsuleDecoder, make_stream_decoder

__all__ = [
    "RPLidarProtocolError",
    "Cmd",
    "AnsType",
    "ConfType",
    "SendMode",
    "HealthStatus",
    "StreamType",
    "encode_request",
    "request_express_scan",
    "request_get_conf",
    "request_motor_pwm",
    "request_acc_board_flag",
    "Request",
    "RequestParser",
    "Descriptor",
    "find_descriptor",
    "DeviceInfo",
    "HealthInfo",
    "SampleRate",
    "encode_conf_answer",
    "decode_conf_payload",
    "conf_u8",
    "conf_u16",
    "conf_u32",
    "conf_name",
    "ScanMode",
    "encode_acc_board_flag_answer",
    "decode_acc_board_flag",
    "ACC_BOARD_FLAG_MOTOR_CTRL",
    "reset_banner",
    "Measurements",
    "encode_standard_nodes",
    "decode_standard_nodes",
    "StandardNodeDecoder",
    "capsule_header_ok",
    "capsule_raw_angles_q16",
    "encode_legacy_capsule",
    "encode_dense_capsule",
    "UltraEncoding",
    "encode_ultra_cabins",
    "encode_ultra_capsule",
    "CapsuleDecoder",
    "make_stream_decoder",
    "SYNC_REQUEST",
    "SYNC_DESCRIPTOR",
    "DESCRIPTOR_SIZE",
    "ANGLE_FULL_Q6",
    "ANGLE_FULL_Q16",
    "ultra_offsets_q16",
    "decode_capsule_pairs",
    "warm_up",
]
