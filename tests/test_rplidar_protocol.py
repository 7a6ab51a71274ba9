"""RPLIDAR protocol codecs: the byte-exact worked examples of rplidar-protocol.md §14, the
real-device capsule recording, and hypothesis round trips of every codec."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.protocol import rplidar as P
from amrd.protocol.rplidar import commands as C
from amrd.protocol.rplidar import kernels as K
from amrd.protocol.rplidar import reference as R

from conftest import TEST_DATA

DATA = TEST_DATA / "rplidar"


def hx(s: str) -> bytes:
    return bytes.fromhex(s.replace(" ", ""))


# --- §14.1 requests ----------------------------------------------------------------------

REQUESTS = [
    (P.encode_request(P.Cmd.STOP), "A5 25"),
    (P.encode_request(P.Cmd.RESET), "A5 40"),
    (P.encode_request(P.Cmd.SCAN), "A5 20"),
    (P.encode_request(P.Cmd.FORCE_SCAN), "A5 21"),
    (P.encode_request(P.Cmd.GET_INFO), "A5 50"),
    (P.encode_request(P.Cmd.GET_HEALTH), "A5 52"),
    (P.encode_request(P.Cmd.GET_SAMPLERATE), "A5 59"),
    (P.request_express_scan(0), "A5 82 05 00 00 00 00 00 22"),
    (P.request_express_scan(1), "A5 82 05 01 00 00 00 00 23"),
    (P.request_express_scan(2), "A5 82 05 02 00 00 00 00 20"),
    (P.request_express_scan(3), "A5 82 05 03 00 00 00 00 21"),
    (P.request_express_scan(4), "A5 82 05 04 00 00 00 00 26"),
    (P.request_get_conf(0x70), "A5 84 04 70 00 00 00 55"),
    (P.request_get_conf(0x7C), "A5 84 04 7C 00 00 00 59"),
    (P.request_get_conf(0x71, 3), "A5 84 06 71 00 00 00 03 00 55"),
    (P.request_get_conf(0x74, 3), "A5 84 06 74 00 00 00 03 00 50"),
    (P.request_get_conf(0x75, 3), "A5 84 06 75 00 00 00 03 00 51"),
    (P.request_get_conf(0x7F, 3), "A5 84 06 7F 00 00 00 03 00 5B"),
    (P.request_get_conf(0x71, 3, sdk1_form=True), "A5 84 24 71 00 00 00 03 00" + " 00" * 30 + " 77"),
    (P.request_motor_pwm(660), "A5 F0 02 94 02 C1"),
    (P.request_motor_pwm(600), "A5 F0 02 58 02 0D"),
    (P.request_motor_pwm(0), "A5 F0 02 00 00 57"),
    (P.request_acc_board_flag(), "A5 FF 04 00 00 00 00 5E"),
]


@pytest.mark.parametrize("got,want", REQUESTS)
def test_requests_are_byte_exact(got, want):
    assert got == hx(want)


def test_request_parser_accepts_every_client_form_and_drops_bad_checksums():
    parser = P.RequestParser()
    wire = b"".join(g for g, _ in REQUESTS)
    bad = bytearray(P.request_motor_pwm(660))
    bad[-1] ^= 0xFF
    stream = b"\x41\x41\x41" + wire[:6] + bytes(bad) + wire[6:]  # autobaud bytes, a corrupted request
    reqs = []
    for i in range(0, len(stream), 3):  # arbitrary chunking
        reqs += parser.feed(stream[i:i + 3])
    assert [P.encode_request(r.cmd, r.payload) for r in reqs] == [g for g, _ in REQUESTS]
    assert parser.bad_checksum == 1
    confs = [r for r in reqs if r.cmd == P.Cmd.GET_LIDAR_CONF]
    assert [r.conf_type_and_mode() for r in confs] == [(0x70, None), (0x7C, None), (0x71, 3), (0x74, 3), (0x75, 3), (0x7F, 3), (0x71, 3)]
    assert [r.express_mode() for r in reqs if r.cmd == P.Cmd.EXPRESS_SCAN] == [0, 1, 2, 3, 4]
    assert [r.motor_pwm() for r in reqs if r.cmd == P.Cmd.SET_MOTOR_PWM] == [660, 600, 0]


def test_request_parser_resynchronises_inside_a_cut_request():
    parser = P.RequestParser()
    # "A5" then a request: A5 A5 F0 ... would claim a 240-byte payload for command 0xA5
    reqs = parser.feed(b"\xa5" + P.request_motor_pwm(660) + P.encode_request(P.Cmd.GET_INFO))
    assert reqs == [P.Request(P.Cmd.SET_MOTOR_PWM, struct.pack("<H", 660)), P.Request(P.Cmd.GET_INFO)]
    assert parser.bad_size == 1


def test_bad_requests_are_refused_with_a_reason():
    with pytest.raises(P.RPLidarProtocolError, match="0..1023"):
        P.request_motor_pwm(1024)
    with pytest.raises(P.RPLidarProtocolError, match="no payload"):
        P.encode_request(P.Cmd.GET_INFO, b"\x00")
    with pytest.raises(P.RPLidarProtocolError, match="at least 4"):
        P.Request(P.Cmd.GET_LIDAR_CONF, b"\x70").conf_type_and_mode()
    with pytest.raises(P.RPLidarProtocolError, match="0..1023"):
        P.Request(P.Cmd.SET_MOTOR_PWM, struct.pack("<H", 2000)).motor_pwm()


# --- §3 descriptors and §14.2 answers ------------------------------------------------------

def test_descriptor_masks_the_30_bit_length():
    d = P.Descriptor.decode(hx("A5 5A 05 00 00 40 81"))
    assert (d.length, d.send_mode, d.data_type) == (5, 1, 0x81)
    assert d.encode() == hx("A5 5A 05 00 00 40 81")
    assert P.Descriptor(0x84, 1, 0x84).encode() == hx("A5 5A 84 00 00 40 84")
    with pytest.raises(P.RPLidarProtocolError, match="A5 5A"):
        P.Descriptor.decode(hx("A5 5B 05 00 00 40 81"))


def test_real_a1m8_answers_decode_as_documented():
    info_bytes = hx("A5 5A 14 00 00 00 04 18 1D 01 07 D9 8A 99 F6 C9 E5 9A D2 C5 E5 9C F7 25 58 34 12")
    d = P.Descriptor.decode(info_bytes[:7])
    assert (d.length, d.send_mode, d.data_type) == (20, 0, 4)
    info = P.DeviceInfo.decode_payload(info_bytes[7:])
    assert (info.model_name, info.firmware_str, info.firmware, info.hardware) == ("A1M8", "1.29", 0x011D, 7)
    assert info.serial_hex == "D98A99F6C9E59AD2C5E59CF725583412"
    assert info.encode_answer() == info_bytes
    health_bytes = hx("A5 5A 03 00 00 00 06 00 00 00")
    assert P.HealthInfo.decode_payload(health_bytes[7:]) == P.HealthInfo(P.HealthStatus.GOOD, 0)
    assert P.HealthInfo(P.HealthStatus.GOOD).encode_answer() == health_bytes
    # little-endian error code (§18.11: two Python clients get this wrong)
    assert P.HealthInfo.decode_payload(hx("02 01 80")).error_code == 0x8001
    ans = hx("A5 5A 08 00 00 00 20 71 00 00 00 00 7F 00 00")
    assert P.conf_u32(P.decode_conf_payload(ans[7:], 0x71), "us") == 32512  # 127.0 us in Q8
    assert P.encode_conf_answer(0x71, struct.pack("<I", 32512)) == ans
    assert P.conf_u32(P.decode_conf_payload(hx("74 00 00 00 00 0C 00 00"), 0x74), "m") >> 8 == 12
    assert P.encode_conf_answer(0x75, b"\x84") == hx("A5 5A 05 00 00 00 20 75 00 00 00 84")
    name_ans = hx("A5 5A 10 00 00 00 20 7F 00 00 00") + b"Sensitivity\x00"
    assert P.encode_conf_answer(0x7F, b"Sensitivity\x00") == name_ans
    assert P.conf_name(P.decode_conf_payload(name_ans[7:], 0x7F)) == "Sensitivity"
    with pytest.raises(P.RPLidarProtocolError, match="echoes type 0x71"):
        P.decode_conf_payload(ans[7:], 0x74)
    with pytest.raises(P.RPLidarProtocolError, match="status"):
        P.HealthInfo.decode_payload(hx("03 00 00"))


def test_reset_banner_is_the_a_series_text():
    info = P.DeviceInfo(0x18, 1, 29, 7, bytes(16))
    assert P.reset_banner(info) == b"RP LIDAR System.\r\nFirmware Ver 1.29 - rtm, HW Ver 7\r\nModel: 18\r\n"
    assert b"Model: 31\r\n" in P.reset_banner(P.DeviceInfo(0x31, 1, 29, 6, bytes(16)))


# --- §14.3 standard nodes ---------------------------------------------------------------

NODES = [
    ("3D 01 2D A0 0F", True, 15, 5760, 4000),
    ("02 FF B3 00 00", False, 0, 23039, 0),
    ("BE 41 5A 11 27", False, 47, 11552, 10001),
    ("3D 07 B0 C1 0D", True, 15, 22531, 3521),
    ("36 37 51 02 06", False, 13, 10395, 1538),
]


@pytest.mark.parametrize("raw,s,q,angle_q6,dist_q2", NODES)
def test_standard_nodes_worked_examples(raw, s, q, angle_q6, dist_q2):
    m = P.decode_standard_nodes(hx(raw))
    assert (bool(m.start[0]), int(m.quality[0]) >> 2, int(m.angle_q6[0]), int(m.dist_q2[0])) == (s, q, angle_q6, dist_q2)
    assert P.encode_standard_nodes(m.angle_q6, m.dist_q2, m.quality >> 2, m.start) == hx(raw)


def test_standard_node_check_bits_are_enforced():
    with pytest.raises(P.RPLidarProtocolError, match="check bits"):
        P.decode_standard_nodes(hx("3F 01 2D A0 0F"))  # S == !S
    with pytest.raises(P.RPLidarProtocolError, match="check bits"):
        P.decode_standard_nodes(hx("3D 00 2D A0 0F"))  # C = 0


# --- §14.4 legacy capsules, §14.5 ultra capsules, §8.1 varbitscale, §8.3 offsets -----------

def test_legacy_capsule_pair_worked_example():
    A = hx("A2 50 80 82") + hx("A0 0F A0 0F 00") * 16
    B = hx("A3 5C C0 03") + hx("A0 0F A0 0F 00") * 16
    assert P.encode_legacy_capsule(640, True, np.full(32, 1000), np.zeros(32, int)) == A
    assert P.encode_legacy_capsule(960, False, np.full(32, 1000), np.zeros(32, int)) == B
    m = R.decode_legacy_pairs(np.frombuffer(A, np.uint8)[None], np.array([960]))
    assert m.angle_q6[[0, 1, 31]].tolist() == [640, 650, 950]
    assert m.angle_z_q14[:4].tolist() == [1820, 1848, 1877, 1905] and int(m.angle_z_q14[31]) == 2702
    assert set(m.dist_q2.tolist()) == {4000} and set(m.quality.tolist()) == {188} and not m.start.any()
    # dtheta 46 (5.75 deg), distance 607 in cabin 0: bytes 7E 09 .., nibble E; unsigned, subtracted
    dist = np.full(32, 1000)
    dist[0] = 607
    dth = np.zeros(32, int)
    dth[0] = 46
    c = P.encode_legacy_capsule(640, True, dist, dth)
    assert c[4:6] == hx("7E 09") and c[8] & 0x0F == 0xE
    m = R.decode_legacy_pairs(np.frombuffer(c, np.uint8)[None], np.array([960]))
    assert int(m.angle_q6[0]) == 272 and int(m.angle_z_q14[0]) == 773
    # the wrap 355 -> 0: only sample 31 (raw 359.84375 deg) starts the revolution
    w = P.encode_legacy_capsule(355 * 64, False, np.full(32, 1000), np.zeros(32, int))
    m = R.decode_legacy_pairs(np.frombuffer(w, np.uint8)[None], np.array([0]))
    assert np.flatnonzero(m.start).tolist() == [31]


def test_ultra_capsule_pair_worked_example():
    U1 = hx("A2 50 00 99 EE 55 40 FF EE 05 00 00 00 20 C0 7F") + hx("EE 05 00 00") * 29
    U2 = hx("AF 51 00 1F") + hx("EE 05 00 00") * 32
    cab = np.array([0xFF4055EE, 0x000005EE, 0x7FC02000] + [0x5EE] * 29)
    assert P.encode_ultra_capsule(6400, True, cab) == U1
    assert P.encode_ultra_capsule(124 * 64, False, np.full(32, 0x5EE)) == U2
    m = R.decode_ultra_pairs(np.frombuffer(U1, np.uint8)[None], np.array([1518]), np.array([124 * 64]))
    assert (m.dist_q2[:9] // 4).tolist() == [3000, 3020, 2988, 3000, 3000, 0, 0, 3008, 0]
    z = m.angle_z_q14.tolist()
    assert (z[0], z[1], z[2], z[5], z[7], z[95]) == (16827, 16873, 16918, 17066, 17146, 21151)
    assert int(m.angle_q6[0]) == 5916
    # U2 decoded with a successor whose majors are 1000 mm: its last sample is based on U3's cabin 0
    U3 = P.encode_ultra_capsule(148 * 64, False, np.full(32, 756))
    dec = P.CapsuleDecoder(P.StreamType.ULTRA)
    out = dec.feed(U1 + U2 + U3)
    assert len(out) == 192 and int(out.dist_q2[191]) // 4 == 1000 and dec.good == 3 and dec.bad == 0


def test_varbitscale_spot_values_and_inverse():
    s = np.array([300, 756, 1000, 1279, 1280, 1518, 1791, 2000, 3327, 3500, 4095])
    mm, lvl = R.varbitscale_decode(s)
    assert mm.tolist() == [300, 1000, 1488, 2046, 2048, 3000, 4092, 5760, 16376, 19136, 28656]
    assert lvl.tolist() == [0, 1, 1, 1, 2, 2, 2, 3, 3, 4, 4]
    assert R.varbitscale_encode(mm).tolist() == s.tolist()
    assert int(R.varbitscale_encode(np.array([40000]))[0]) == 4095


def test_ultra_optical_offsets_match_the_table():
    mm = np.array([0, 200, 500, 1000, 2000, 3000, 5000, 10000, 25000])
    want = [7.4994, 1.1575, 5.2569, 6.6566, 7.3281, 7.5519, 7.7757, 7.8876, 7.9995]
    assert np.allclose(R.ultra_angle_offset_deg(mm), want, atol=1e-4)
    assert int(R.ultra_angle_offset_q16(np.array([12000]))[0]) == 494920


def test_capsule_checksum_and_sync_nibbles():
    U2 = bytearray(hx("AF 51 00 1F") + hx("EE 05 00 00") * 32)
    assert P.capsule_header_ok(U2)
    U2[0] = 0x5A ^ 0x0F  # sync in the low nibble is not sync (§18.3)
    assert not P.capsule_header_ok(U2)


# --- the real device recording (pyrplidar test vector) ----------------------------------

def test_capsule_decoder_reproduces_the_real_device_recording_node_for_node():
    raw = (DATA / "pyrplidar_express_capsules.bin").read_bytes()
    exp = json.loads((DATA / "pyrplidar_express_capsules.expected.json").read_text())
    want = [tuple(n) for e in exp["expected"] for n in e["nodes"]]
    assert len(want) == 128
    for chunk in (420, 1, 7, 84, 100):
        dec = P.CapsuleDecoder(P.StreamType.EXPRESS)
        parts = [dec.feed(raw[i:i + chunk]) for i in range(0, len(raw), chunk)]
        m = P.Measurements.concat(parts)
        got = [(1 if s else 2, int(q), int(z), int(d)) for s, q, z, d in zip(m.start, m.quality, m.angle_z_q14, m.dist_q2)]
        assert got == want, f"chunk size {chunk}"
        assert (dec.good, dec.bad) == (5, 0)
    assert sum(1 for n in want if n[0] == 1) == 1  # the one revolution start, in pair 2 -> 3


# --- hypothesis round trips ---------------------------------------------------------------

u8, u16 = st.integers(0, 255), st.integers(0, 0xFFFF)


@st.composite
def requests(draw):
    cmd = draw(u8)
    if not cmd & 0x80:
        return P.Request(cmd)
    lo, hi = C._PAYLOAD_SIZES.get(cmd, (0, C._MAX_UNKNOWN_PAYLOAD))
    return P.Request(cmd, draw(st.binary(min_size=lo, max_size=hi)))


@given(st.lists(requests(), min_size=1, max_size=8), st.integers(1, 40))
def test_roundtrip_requests_through_the_device_parser(reqs, chunk):
    wire = b"".join(P.encode_request(r.cmd, r.payload) for r in reqs)
    parser = P.RequestParser()
    got = []
    for i in range(0, len(wire), chunk):
        got += parser.feed(wire[i:i + chunk])
    assert got == reqs


@given(length=st.integers(0, (1 << 30) - 1), mode=st.integers(0, 3), dtype=u8)
def test_roundtrip_descriptor(length, mode, dtype):
    d = P.Descriptor(length, mode, dtype)
    assert P.Descriptor.decode(d.encode()) == d


@given(model=u8, fw_major=u8, fw_minor=u8, hw=u8, serial=st.binary(min_size=16, max_size=16),
       status=st.sampled_from(list(P.HealthStatus)), code=u16, std=u16, exp=u16, flags=st.integers(0, 2**32 - 1))
def test_roundtrip_single_answers(model, fw_major, fw_minor, hw, serial, status, code, std, exp, flags):
    info = P.DeviceInfo(model, fw_major, fw_minor, hw, serial)
    assert P.DeviceInfo.decode_payload(info.encode_answer()[7:]) == info
    h = P.HealthInfo(status, code)
    assert P.HealthInfo.decode_payload(h.encode_answer()[7:]) == h
    r = P.SampleRate(std, exp)
    assert P.SampleRate.decode_payload(r.encode_answer()[7:]) == r
    assert P.decode_acc_board_flag(P.encode_acc_board_flag_answer(flags)[7:]) == flags


@given(conf_type=st.integers(0, 2**32 - 1), value=st.binary(min_size=1, max_size=40))
def test_roundtrip_conf_answers(conf_type, value):
    ans = P.encode_conf_answer(conf_type, value)
    d = P.Descriptor.decode(ans[:7])
    assert (d.length, d.send_mode, d.data_type) == (4 + len(value), 0, 0x20)
    assert P.decode_conf_payload(ans[7:], conf_type) == value


node_arrays = st.integers(1, 60).flatmap(lambda n: st.tuples(
    st.lists(st.integers(0, P.ANGLE_FULL_Q6 - 1), min_size=n, max_size=n),
    st.lists(u16, min_size=n, max_size=n),
    st.lists(st.integers(0, 63), min_size=n, max_size=n),
    st.lists(st.booleans(), min_size=n, max_size=n)))


@given(node_arrays, st.integers(1, 23))
def test_roundtrip_standard_nodes_through_the_streaming_decoder(arrays, chunk):
    a, d, q, s = (np.array(x) for x in arrays)
    wire = P.encode_standard_nodes(a, d, q, s)
    dec = P.StandardNodeDecoder(sync_nodes=1)
    m = P.Measurements.concat(dec.feed(wire[i:i + chunk]) for i in range(0, len(wire), chunk))
    assert m.angle_q6.tolist() == a.tolist() and m.dist_q2.tolist() == d.tolist()
    assert (m.quality >> 2).tolist() == q.tolist() and m.start.tolist() == s.tolist()
    assert (dec.good, dec.bad, dec.discarded_bytes) == (len(a), 0, 0)


starts = st.integers(0, P.ANGLE_FULL_Q6 - 1)


@given(w0=starts, w1=starts, dist=st.lists(st.integers(0, 16383), min_size=32, max_size=32),
       dth=st.lists(st.integers(0, 63), min_size=32, max_size=32))
def test_roundtrip_legacy_capsule(w0, w1, dist, dth):
    c = P.encode_legacy_capsule(w0, False, np.array(dist), np.array(dth))
    assert P.capsule_header_ok(c)
    m = R.decode_legacy_pairs(np.frombuffer(c, np.uint8)[None], np.array([w1]))
    assert (m.dist_q2 // 4).tolist() == dist
    raw, _ = P.capsule_raw_angles_q16(np.array([w0]), np.array([w1]), 32)
    assert m.angle_q6.tolist() == (((raw[0] - (np.array(dth) << 13)) >> 10) % P.ANGLE_FULL_Q6).tolist()


@given(w0=starts, w1=starts, dist=st.lists(u16, min_size=40, max_size=40))
def test_roundtrip_dense_capsule(w0, w1, dist):
    c = P.encode_dense_capsule(w0, False, np.array(dist))
    m = R.decode_dense_pairs(np.frombuffer(c, np.uint8)[None], np.array([w1]))
    assert (m.dist_q2 // 4).tolist() == dist


def test_capsule_encoders_refuse_what_does_not_fit_their_words():
    with pytest.raises(P.RPLidarProtocolError, match="dense capsule needs 40 values"):
        P.encode_dense_capsule(0, False, np.zeros(39))
    with pytest.raises(P.RPLidarProtocolError, match=r"dense capsule value must be 0\.\.65535"):
        P.encode_dense_capsule(0, False, np.full(40, 70000))
    with pytest.raises(P.RPLidarProtocolError, match="ultra capsule needs 32 values"):
        P.encode_ultra_capsule(0, False, np.zeros((2, 16)))
    with pytest.raises(P.RPLidarProtocolError, match=r"ultra capsule value must be 0\.\.4294967295"):
        P.encode_ultra_capsule(0, False, np.full(32, -1))


@settings(max_examples=150, deadline=None)
@given(w0=starts, w1=starts, dist=st.lists(st.one_of(st.just(0), st.integers(1, 28000)), min_size=96, max_size=96),
       nxt=st.integers(0, 28000))
def test_roundtrip_ultra_capsule_within_the_encoding_resolution(w0, w1, dist, nxt):
    d = np.array(dist)
    enc = P.encode_ultra_cabins(d, nxt)
    c = P.encode_ultra_capsule(w0, False, enc.cabins)
    first_major = int(R.varbitscale_encode(np.array([nxt]))[0])
    m = R.decode_ultra_pairs(np.frombuffer(c, np.uint8)[None], np.array([first_major]), np.array([w1]))
    got = (m.dist_q2 // 4).astype(np.int64)
    assert got.tolist() == enc.decoded_mm.tolist()  # the encoder knows exactly what a client decodes
    # every sample the encoding can express comes back within half its scale step
    ok = got > 0
    _, lvl = R.varbitscale_decode(R.varbitscale_encode(d))
    assert np.all(np.abs(got[ok] - d[ok]) <= np.maximum(1 << lvl[ok], 16))
    assert np.all(got[d == 0] == 0)
    # majors are never lost: a non-zero first sample of a cabin is always sent
    assert np.all(got[0::3][d[0::3] > 0] > 0)


# --- the compiled streaming kernel equals the vectorised reference ---------------------------

@settings(max_examples=200, deadline=None)
@given(fmt=st.sampled_from([P.StreamType.EXPRESS, P.StreamType.DENSE, P.StreamType.ULTRA]),
       body=st.binary(min_size=260, max_size=260), w0=starts, w1=starts)
def test_compiled_capsule_kernel_equals_the_numpy_reference(fmt, body, w0, w1):
    size = fmt.packet_size
    prev = bytearray(body[:size])
    nxt = bytearray(body[size - 4:2 * size - 4])
    prev[2:4] = struct.pack("<H", w0)
    nxt[2:4] = struct.pack("<H", w1)
    rows = np.frombuffer(bytes(prev) + bytes(nxt), np.uint8).reshape(2, size)
    got = P.decode_capsule_pairs(fmt, rows, np.array([0]), np.array([1]))
    if fmt is P.StreamType.EXPRESS:
        ref = R.decode_legacy_pairs(rows[:1], np.array([w1]))
    elif fmt is P.StreamType.DENSE:
        ref = R.decode_dense_pairs(rows[:1], np.array([w1]))
    else:
        major = (int(rows[1, 4]) | (int(rows[1, 5]) << 8)) & 0xFFF
        ref = R.decode_ultra_pairs(rows[:1], np.array([major]), np.array([w1]))
    for field in ("angle_q6", "dist_q2", "quality", "start"):
        assert getattr(got, field).tolist() == getattr(ref, field).tolist(), field


def test_compiled_optical_offset_equals_the_numpy_one_for_every_distance():
    dq2 = np.arange(-400, 120_000, 7)
    assert [int(K._ultra_offset1(int(d))) for d in dq2] == R.ultra_angle_offset_q16(dq2).tolist()
    s = np.arange(4096)
    mm, lvl = R.varbitscale_decode(s)
    assert [K._vbs_decode1(int(v)) for v in s] == list(zip(mm.tolist(), lvl.tolist()))
