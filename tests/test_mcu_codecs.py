"""Fixed-point floats, Table 3.1 I2C messages, Table 3.2 UART frames: exact edge cases, property
round trips, and fuzzing of the stream decoder."""

import math
import random
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.protocol.fixedpoint import (
    I2C_SEED,
    I2C_WIDE,
    UART_SEED,
    FixedPointError,
    i2c_codec,
    seed_text_reconstruction,
)
from amrd.protocol.i2c_messages import (
    FLOAT_ADDRESSES,
    DataAddress,
    EnableMessage,
    FloatMessage,
    I2CCodec,
    I2CDecodeError,
    KeyboardMessage,
)
from amrd.protocol.mcu_logic import McuLogic, McuParams
from amrd.protocol.uart_frames import (
    FRAME_IDS_BY_NAME,
    FRAME_SPECS,
    FrameError,
    UartFrameDecoder,
    UartFrameEncoder,
    decode_payload,
    encode_payload,
    group_frames,
    xor_checksum,
)

from test_mcu_logic import mcu_params

# --- fixed point: exact edge cases -----------------------------------------------------------


@pytest.mark.parametrize(
    "value, expected",
    [
        (0.0, b"\x01\x00\x00"),
        (1.5, b"\x01\x01\x32"),
        (-1.5, b"\xff\x01\x32"),
        (0.999, b"\x01\x01\x00"),  # 99.9 hundredths round to 100: carry into the integer part
        (-0.999, b"\xff\x01\x00"),
        (126.996, b"\x01\x7f\x00"),  # carry up to the last integer
        (-0.5, b"\xff\x00\x32"),  # (-1, 0) keeps its sign with a zero integer part
        (-0.01, b"\xff\x00\x01"),
        (-0.004, b"\x01\x00\x00"),  # rounds to zero: zero has the single encoding +0
        (0.005, b"\x01\x00\x01"),  # half a unit rounds away from zero
        (-0.005, b"\xff\x00\x01"),
        (127.99, b"\x01\x7f\x63"),  # the largest I2C value
        (-127.99, b"\xff\x7f\x63"),
        (127.994, b"\x01\x7f\x63"),
        (127.99499, b"\x01\x7f\x63"),
        (1.115, b"\x01\x01\x0b"),  # the double 1.115 is 1.1149999...: exact rounding gives 1.11
        (1.125, b"\x01\x01\x0d"),  # exactly representable half: away from zero
    ],
)
def test_i2c_seed_encoding_edge_cases(value, expected):
    assert I2C_SEED.encode(value) == expected


@pytest.mark.parametrize("value", [127.995, 127.996, 128.0, -128.99, 1e6, math.nan, math.inf, -math.inf])
def test_i2c_seed_refuses_out_of_range_and_non_finite(value):
    with pytest.raises(FixedPointError) as e:
        I2C_SEED.encode(value)
    msg = str(e.value)
    assert ("out of range" in msg and "127.99" in msg) or "non-finite" in msg


def test_stated_ranges():
    assert I2C_SEED.max_value == pytest.approx(127.99)
    assert UART_SEED.max_value == pytest.approx(255.99)
    assert I2C_WIDE.max_value == pytest.approx(9999.9999)
    assert I2C_WIDE.resolution == pytest.approx(1e-4)
    assert UART_SEED.encode(-255.99) == b"\x01\xff\x63"
    assert UART_SEED.encode(-0.5) == b"\x01\x00\x32"  # UART sign: 1 = negative
    with pytest.raises(FixedPointError):
        UART_SEED.encode(256.0)


def test_wide_encoding_layout_and_edges():
    assert I2C_WIDE.encode(1234.5678) == bytes([1, 12, 34, 56, 78])
    assert I2C_WIDE.encode(-0.000051) == bytes([0xFF, 0, 0, 0, 1])
    assert I2C_WIDE.encode(99.999951) == bytes([1, 1, 0, 0, 0])  # carry across both fraction digits into the hundreds
    assert I2C_WIDE.decode(bytes([0xFF, 99, 99, 99, 99])) == pytest.approx(-9999.9999)
    with pytest.raises(FixedPointError):
        I2C_WIDE.encode(10000.0)
    assert I2C_WIDE.quantize(math.pi) == pytest.approx(3.1416)  # > pi: see the angle-rule tests
    assert i2c_codec("wide") is I2C_WIDE and i2c_codec("seed") is I2C_SEED
    with pytest.raises(FixedPointError):
        i2c_codec("huge")


@pytest.mark.parametrize(
    "codec, data, what",
    [
        (I2C_SEED, b"\x00\x01\x00", "sign byte"),
        (I2C_SEED, b"\x02\x01\x00", "sign byte"),
        (I2C_SEED, b"\x01\x80\x00", "integer byte"),  # 128 is -128 as int8
        (I2C_SEED, b"\x01\x01\x64", "digit"),  # 100 hundredths
        (I2C_SEED, b"\x01\x01", "expected 3 bytes"),
        (UART_SEED, b"\x02\x00\x00", "sign byte"),
        (UART_SEED, b"\x00\x00\xff", "digit"),
        (I2C_WIDE, bytes([1, 100, 0, 0, 0]), "digit"),
    ],
)
def test_decode_refuses_illegal_bytes(codec, data, what):
    with pytest.raises(FixedPointError, match=what):
        codec.decode(data)


def test_wrong_input_types_raise_the_codec_errors():
    import numpy as np

    assert I2C_SEED.encode(np.float32(1.5)) == b"\x01\x01\x32"
    for bad in ("1.5", None, True):
        with pytest.raises(FixedPointError, match="expected a number"):
            I2C_SEED.encode(bad)
    with pytest.raises(FixedPointError, match="expected bytes"):
        I2C_SEED.decode(3)
    with pytest.raises(I2CDecodeError, match="expected bytes"):
        I2CCodec().decode(4)


def test_seed_text_reconstruction_is_wrong_for_negatives():
    # the seed's sentence read literally: sign * integer + hundredths / 100
    assert seed_text_reconstruction(-1, 0, 50) == pytest.approx(0.5)  # sign lost
    assert seed_text_reconstruction(-1, 1, 50) == pytest.approx(-0.5)  # wrong magnitude
    assert I2C_SEED.decode(b"\xff\x00\x32") == -0.5
    assert I2C_SEED.decode(b"\xff\x01\x32") == -1.5


def _round_trip(codec, v: float, half_step: float) -> bytes:
    """``codec``'s bytes of ``v``, checked: they decode to within half a step of ``v``, and are
    canonical (decoding then encoding gives the same bytes)."""
    b = codec.encode(v)
    back = codec.decode(b)
    assert abs(back - v) <= half_step + 1e-9
    assert codec.encode(back) == b
    return b


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-127.99, max_value=127.99, allow_nan=False))
def test_i2c_seed_round_trip(v):
    b = _round_trip(I2C_SEED, v, 0.005)
    assert b[1] <= 127 and b[2] <= 99 and b[0] in (0x01, 0xFF)


@settings(max_examples=300, deadline=None)
@given(st.floats(min_value=-9999.9999, max_value=9999.9999, allow_nan=False))
def test_i2c_wide_round_trip(v):
    _round_trip(I2C_WIDE, v, 0.00005)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from([I2C_SEED, I2C_WIDE, UART_SEED]), st.binary(min_size=3, max_size=5))
def test_any_bytes_decode_or_fixedpoint_error(codec, data):
    try:
        v = codec.decode(data)
    except FixedPointError:
        return
    assert codec.encode(v) == data or v == 0.0  # -0 decodes to 0.0 and re-encodes as +0


# --- I2C messages --------------------------------------------------------------------------------


def test_i2c_messages_table_3_1_bytes():
    c = I2CCodec("seed")
    assert c.localization(1.25, -0.5, 3.14) == [b"\x01\x01\x01\x19", b"\x02\xff\x00\x32", b"\x03\x01\x03\x0e"]
    assert c.path_point(2.0, 0.07) == [b"\x05\x01\x02\x00", b"\x06\x01\x00\x07"]
    assert c.encode_keyboard(1, -1) == b"\x0a\x01\xff\x00"
    assert c.encode_enable(1, 0) == b"\x0b\x01\x00\x00"
    assert c.duty_cycles(-35.5, 100.0) == [b"\x10\xff\x23\x32", b"\x11\x01\x64\x00"]
    w = I2CCodec("wide")
    assert w.encode_float(DataAddress.LOC_X, -1234.5) == bytes([0x01, 0xFF, 12, 34, 50, 0])
    assert w.encode_enable(0, 1) == b"\x0b\x00\x01\x00"  # non-float messages keep 4 bytes


@pytest.mark.parametrize(
    "data, what",
    [
        (b"", "empty"),
        (b"\x04\x01\x00\x00", "unknown data address 0x04"),
        (b"\x01\x01\x00", "expected 4 bytes"),
        (b"\x0b\x01\x00\x00\x00", "expected 4 bytes"),
        (b"\x01\x05\x00\x00", "sign byte"),
        (b"\x10\x01\x00\x99", "digit"),
    ],
)
def test_i2c_decode_errors_name_the_problem(data, what):
    with pytest.raises(I2CDecodeError, match=what):
        I2CCodec("seed").decode(data)


def test_i2c_encode_refuses_bad_commands():
    c = I2CCodec()
    with pytest.raises(ValueError, match="linear"):
        c.encode_keyboard(2, 0)
    with pytest.raises(ValueError, match="PRB"):
        c.encode_enable(1, 2)
    with pytest.raises(FixedPointError):
        c.encode_float(DataAddress.LOC_X, 200.0)
    with pytest.raises(ValueError, match="does not carry a float"):
        c.encode_float(DataAddress.ENABLE, 1.0)


def test_i2c_decode_returns_raw_enable_and_keyboard_bytes():
    c = I2CCodec()
    assert c.decode(b"\x0b\x07\x01\x00") == EnableMessage(7, 1)  # the MCU logic decides what 7 means
    assert c.decode(b"\x0a\xff\x05\x00") == KeyboardMessage(-1, 5)


messages = st.one_of(
    st.builds(FloatMessage, st.sampled_from([a for a in DataAddress if a not in (DataAddress.KEYBOARD, DataAddress.ENABLE)]), st.floats(-127.99, 127.99).map(I2C_SEED.quantize)),
    st.builds(KeyboardMessage, st.sampled_from([-1, 0, 1]), st.sampled_from([-1, 0, 1])),
    st.builds(EnableMessage, st.sampled_from([0, 1]), st.sampled_from([0, 1])),
)


wide_messages = st.one_of(
    st.builds(FloatMessage, st.sampled_from(sorted(FLOAT_ADDRESSES)), st.floats(-9999.9999, 9999.9999).map(I2C_WIDE.quantize)),
    st.builds(KeyboardMessage, st.sampled_from([-1, 0, 1]), st.sampled_from([-1, 0, 1])),
    st.builds(EnableMessage, st.sampled_from([0, 1]), st.sampled_from([0, 1])),
)


@settings(max_examples=300, deadline=None)
@given(st.one_of(messages.map(lambda m: ("seed", m)), wide_messages.map(lambda m: ("wide", m))))
def test_i2c_message_round_trip(enc_msg):
    encoding, msg = enc_msg
    c = I2CCodec(encoding)
    back = c.decode(c.encode(msg))
    if isinstance(msg, FloatMessage):
        assert back.address == msg.address and back.value == pytest.approx(msg.value, abs=1e-9)
    else:
        assert back == msg


def test_i2c_decoder_fuzz_raises_only_its_error():
    rng = random.Random(3)
    c = I2CCodec("seed")
    w = I2CCodec("wide")
    valid = [c.encode_float(DataAddress.LOC_X, 1.23), c.encode_enable(1, 1), c.encode_keyboard(-1, 0)]
    mcus = [McuLogic(McuParams()), McuLogic(mcu_params(angle_rule="seed", encoding="wide"))]
    for i in range(10_000):
        if i % 2:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 8)))
        else:
            data = bytearray(rng.choice(valid))
            data[rng.randrange(len(data))] = rng.randrange(256)
        for codec in (c, w):
            try:
                codec.decode(bytes(data))
            except I2CDecodeError:
                pass
        for mcu in mcus:  # the MCU program takes any write without raising
            mcu.on_i2c(bytes(data), i * 0.001)
            mcu.step(i * 0.001)
    for mcu in mcus:
        assert mcu.counters.decode_errors > 1000
        assert all(math.isfinite(v) and abs(v) < 128 for v in mcu.loc + mcu.path)
        assert mcu.lrb in (0, 1) and mcu.prb in (0, 1)


# --- UART frames -------------------------------------------------------------------------------


def test_uart_frame_bytes_table_3_2():
    e = UartFrameEncoder([0xAA, 0x55])
    assert e.encode(1, {"value": -1.5}) == b"\xaa\x55\x01\x01\x01\x32"
    assert e.encode(10, {"keyboard_enable": True, "forward": True, "reverse": False, "left": False, "right": True}) == b"\xaa\x55\x0a\x01\x01\x00\x00\x01"
    assert e.encode(13, {"dc_right": 35, "dc_left": 20, "motor_enable": True}) == b"\xaa\x55\x0d\x23\x14\x01"
    assert e.encode(12, {"omega_right": 13.75, "omega_left": -13.75}) == b"\xaa\x55\x0c\x00\x0d\x4b\x01\x0d\x4b"
    ec = UartFrameEncoder([0xAA, 0x55], checksum=True)
    f = ec.encode(11, {"lrb": True, "prb": False})
    assert f == b"\xaa\x55\x0b\x01\x00" + bytes([0x0B ^ 0x01])
    assert {s.msg_id: s.payload_length for s in FRAME_SPECS.values()} == {1: 3, 2: 3, 3: 3, 5: 3, 6: 3, 10: 5, 11: 2, 12: 6, 13: 3, 14: 3, 15: 3, 16: 3, 17: 3}


@pytest.mark.parametrize(
    "msg_id, values, what",
    [
        (4, {"value": 1.0}, "unknown UART message id"),
        (1, {}, "missing value 'value'"),
        (1, {"value": 300.0}, "out of range"),
        (11, {"lrb": 2, "prb": 0}, "expected a boolean"),
        (15, {"b1": 256, "b2": 0, "b3": 0}, "0..255"),
        (11, {"lrb": 1, "prb": 0, "x": 1}, "unknown values"),
    ],
)
def test_uart_encode_errors(msg_id, values, what):
    with pytest.raises(FrameError, match=what):
        encode_payload(msg_id, values)


def test_uart_decoder_resyncs_and_counts():
    e = UartFrameEncoder()
    good = e.encode(1, {"value": 2.5}) + e.encode(11, {"lrb": True, "prb": True})
    d = UartFrameDecoder()
    # garbage, a start sequence with an unknown id, a frame with an illegal boolean, then good frames
    stream = b"\x00\x13\xaa" + b"\xaa\x55\x04" + b"\xaa\x55\x0b\x02\x00" + good
    frames = d.feed(stream)
    assert [f.name for f in frames] == ["loc_x", "enable"]
    assert frames[0].values == {"value": 2.5}
    assert d.counters.good == 2 and d.counters.bad == 2
    assert d.counters.bad_by_reason == {"unknown_id": 1, "payload": 1}


def test_uart_decoder_finds_a_frame_inside_a_bad_candidate():
    e = UartFrameEncoder()
    real = e.encode(2, {"value": 1.0})
    # a false start (AA 55 01) whose payload would swallow the real frame's start
    d = UartFrameDecoder()
    frames = d.feed(b"\xaa\x55\x01\x05" + real)
    assert [f.values for f in frames] == [{"value": 1.0}]
    assert d.counters.bad == 1


def test_uart_checksum_rejects_corruption_the_plain_frames_accept():
    plain, summed = UartFrameEncoder(), UartFrameEncoder(checksum=True)
    f = bytearray(summed.encode(1, {"value": 1.25}))
    f[4] = 0x02  # integer part 1 -> 2: still a legal float
    d = UartFrameDecoder(checksum=True)
    assert d.feed(bytes(f)) == [] and d.counters.bad_by_reason == {"checksum": 1}
    g = bytearray(plain.encode(1, {"value": 1.25}))
    g[4] = 0x02
    assert UartFrameDecoder().feed(bytes(g))[0].values["value"] == 2.25  # the seed's frames cannot tell


def test_uart_custom_start_sequence():
    e = UartFrameEncoder([0x7E], checksum=True)
    d = UartFrameDecoder([0x7E], checksum=True)
    data = e.encode(16, {"value": -42.0}) + e.encode(17, {"value": 42.0})
    out = []
    for b in data:
        out += d.feed(bytes([b]))
    assert [(f.msg_id, f.values["value"]) for f in out] == [(16, -42.0), (17, 42.0)]
    with pytest.raises(FrameError):
        UartFrameDecoder([])
    with pytest.raises(FrameError):
        d.feed("text")  # type: ignore[arg-type]


def _values_for(spec, draw):
    out = {}
    for name, kind in spec.fields:
        if kind == "float":
            out[name] = UART_SEED.quantize(draw(st.floats(-255.99, 255.99)))
        elif kind == "bool":
            out[name] = draw(st.booleans())
        else:
            out[name] = draw(st.integers(0, 255))
    return out


@st.composite
def frames(draw):
    spec = FRAME_SPECS[draw(st.sampled_from(sorted(FRAME_SPECS)))]
    return spec.msg_id, _values_for(spec, draw)


@settings(max_examples=200, deadline=None)
@given(st.lists(frames(), min_size=1, max_size=12), st.booleans(), st.lists(st.integers(1, 9), min_size=1, max_size=5))
def test_uart_stream_round_trip_any_chunking(fs, checksum, chunks):
    e = UartFrameEncoder(checksum=checksum)
    d = UartFrameDecoder(checksum=checksum)
    stream = b"".join(e.encode(i, v) for i, v in fs)
    out = []
    pos = k = 0
    while pos < len(stream):
        n = chunks[k % len(chunks)]
        out += d.feed(stream[pos : pos + n])
        pos += n
        k += 1
    assert [(f.msg_id, f.values) for f in out] == [(i, {**v}) for i, v in fs]
    assert d.counters.bad == 0


def test_uart_decoder_fuzz_10000_inputs():
    rng = random.Random(11)
    for checksum in (False, True):
        e = UartFrameEncoder(checksum=checksum)
        valid = b"".join(e.encode(i, decode_payload(i, bytes(FRAME_SPECS[i].payload_length)).values) for i in FRAME_SPECS)
        d = UartFrameDecoder(checksum=checksum)
        for i in range(10_000):
            if i % 3 == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 64)))
            else:  # mutated valid streams: flips, insertions, deletions, start sequences everywhere
                data = bytearray(valid)
                for _ in range(rng.randrange(1, 8)):
                    op = rng.randrange(4)
                    j = rng.randrange(len(data))
                    if op == 0:
                        data[j] = rng.randrange(256)
                    elif op == 1:
                        data.insert(j, rng.choice([0xAA, 0x55, rng.randrange(256)]))
                    elif op == 2 and len(data) > 1:
                        del data[j]
                    else:
                        data[j:j] = b"\xaa\x55"
                data = bytes(data)
            try:
                for frame in d.feed(data):
                    assert frame.msg_id in FRAME_SPECS
                    # whatever passed the checks re-encodes (it is a legal frame)
                    encode_payload(frame.msg_id, frame.values)
            except FrameError:
                pass
            assert len(d._buf) < 64  # bounded buffer: no growth on garbage
        assert d.counters.good > 1000 and d.counters.bad > 0


def test_xor_checksum():
    assert xor_checksum(b"\x01\x02\x04") == 7
    assert xor_checksum(b"") == 0


# --- the bus message of a feedback round (McuFeedback v2) --------------------------------------


def _round() -> dict:
    return {s.name: decode_payload(i, bytes(s.payload_length)).values for i, s in FRAME_SPECS.items()}


def test_frames_of_a_read_group_into_rounds_split_where_a_frame_repeats():
    e, d = UartFrameEncoder(), UartFrameDecoder()
    one = b"".join(e.encode(i, v) for i, v in [(12, {"omega_right": 1.5, "omega_left": -0.25}), (11, {"lrb": True, "prb": False})])
    rounds = group_frames(d.feed(one + one + one[:5]))  # two whole rounds and the start of a third
    assert rounds == [{"omega_wheels": {"omega_right": 1.5, "omega_left": -0.25}, "enable": {"lrb": True, "prb": False}}] * 2
    assert group_frames(d.feed(one[5:])) == [rounds[0]]  # the rest of the third in the next read
    assert group_frames([]) == []


def test_a_feedback_round_crosses_the_bus_as_one_checked_message():
    import msgpack

    from amrd.messages import DecodeError, McuFeedback

    whole = McuFeedback(stamp=3.5, frames=_round())
    back = McuFeedback.decode(whole.encode())
    assert back.frames == whole.frames and back.stamp == 3.5 and set(back.frames) == set(FRAME_IDS_BY_NAME)
    assert back.frame("omega_wheels") == {"omega_right": 0.0, "omega_left": 0.0} and McuFeedback(stamp=0.0, frames={}).frame("enable") is None
    # every frame is checked: a consumer can index its fields
    bad = {
        "unknown frame": ({"wheels": {"value": 1.0}}, "unknown UART frame 'wheels'"),
        "missing field": ({"omega_wheels": {"omega_right": 1.0}}, "omega_wheels: fields must be"),
        "extra field": ({"enable": {"lrb": True, "prb": False, "x": 1}}, "enable: fields must be"),
        "not a number": ({"omega_wheels": {"omega_right": "1", "omega_left": 0.0}}, "omega_wheels.omega_right: expected a finite number"),
        "NaN": ({"loc_x": {"value": math.nan}}, "loc_x.value: expected a finite number"),
        "out of the UART's range": ({"loc_x": {"value": 300.0}}, "loc_x.value"),
        "not a boolean": ({"enable": {"lrb": 1, "prb": False}}, "enable.lrb: expected a boolean"),
        "not a byte": ({"i2c_bytes": {"b1": 256, "b2": 0, "b3": 0}}, "i2c_bytes.b1: expected an integer 0..255"),
        "values not a map": ({"loc_x": [1.0]}, "loc_x: values must be a map"),
    }
    for frames, text in bad.values():
        payload = msgpack.packb({"_s": "amrd/McuFeedback", "_v": 2, "stamp": 1.0, "frames": frames})
        with pytest.raises(DecodeError, match=re.escape(text)):
            McuFeedback.decode(payload)
        with pytest.raises(ValueError, match=re.escape(text)):
            McuFeedback(stamp=1.0, frames=frames)
    # a recording made before (one frame a message, v1) reads as a round of that one frame
    v1 = msgpack.packb({"_s": "amrd/McuFeedback", "_v": 1, "stamp": 2.0, "name": "enable", "msg_id": 11, "values": {"lrb": True, "prb": True}})
    assert McuFeedback.decode(v1).frames == {"enable": {"lrb": True, "prb": True}}
    with pytest.raises(DecodeError, match="does not upgrade"):
        McuFeedback.decode(msgpack.packb({"_s": "amrd/McuFeedback", "_v": 1, "stamp": 2.0, "values": {}}))
