"""Message framework: round trips, and every malformed payload raises DecodeError only."""

from __future__ import annotations

import math
from typing import Annotated

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.messages import (
    Array,
    DecodeError,
    Health,
    KeyboardCommand,
    LaserScan,
    Message,
    OccupancyGridMsg,
    ParticleCloud,
    Path,
    Pose,
    SimTruth,
    Transform,
    decode_any,
    registered_schemas,
)
from amrd.messages import base as _base


def scan(n: int = 16) -> LaserScan:
    return LaserScan(stamp=1.5, angle=np.linspace(-3, 3, n, dtype=np.float32), range=np.full(n, 2.0, np.float32),
                     quality=np.arange(n, dtype=np.uint8), time_offset=np.zeros(n, np.float32))


SAMPLES = [
    scan(),
    Pose(stamp=2.0, frame_id="map", x=1.0, y=-2.0, theta=0.5, covariance=np.eye(3) * 0.01),
    OccupancyGridMsg(stamp=0.0, resolution=0.05, origin_x=-1.6, origin_y=-1.6, data=np.full((4, 5), -1, np.int8)),
    Path(stamp=0.0, points=np.array([[0.0, 0.0], [1.0, 2.0]]), goal_theta=None),
    Health(stamp=0.0, service="lidar", state="running", counters={"scans": 3, "rate_hz": 14.9}),
    KeyboardCommand(stamp=0.0, linear=1, angular=-1),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    back = type(msg).decode(msg.encode())
    for f in msg._fields:
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
        else:
            assert a == b
    assert type(decode_any(msg.encode())) is type(msg)


def wire(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def test_malformed_cases_each_say_what_is_wrong():
    s = wire(scan())
    p = wire(SAMPLES[1])
    cases = {
        "not a msgpack payload": b"\xc1\xff\x00",
        "expected a msgpack map": msgpack.packb([1, 2]),
        "missing schema name": msgpack.packb({"x": 1}),
        "wrong schema: expected 'amrd/LaserScan', got 'amrd/Pose'": msgpack.packb(p),
        "unsupported version 9": msgpack.packb({**s, "_v": 9}),
        "missing field 'range'": msgpack.packb({k: v for k, v in s.items() if k != "range"}),
        "amrd/LaserScan.stamp: must be finite, got nan": msgpack.packb({**s, "stamp": math.nan}),
        "amrd/LaserScan.stamp: expected a number, got str": msgpack.packb({**s, "stamp": "now"}),
        "amrd/LaserScan.range: array must be finite": msgpack.packb({**s, "range": {**s["range"], "b": np.full(16, np.nan, np.float32).tobytes()}}),
        "expected dtype <f4, got <f8": msgpack.packb({**s, "range": {"dt": "<f8", "sh": [16], "b": bytes(128)}}),
        "bytes do not hold shape": msgpack.packb({**s, "range": {**s["range"], "b": bytes(10)}}),
        "expected 1 dimensions": msgpack.packb({**s, "range": {"dt": "<f4", "sh": [4, 4], "b": bytes(64)}}),
        "per-point arrays differ in length": msgpack.packb({**s, "range": {"dt": "<f4", "sh": [4], "b": bytes(16)}}),
        "linear must be -1, 0 or 1, got 5": msgpack.packb({**wire(SAMPLES[5]), "linear": 5}),
    }
    for why, payload in cases.items():
        target = KeyboardCommand if why.startswith("linear") else LaserScan
        with pytest.raises(DecodeError) as ei:
            target.decode(payload)
        assert why in str(ei.value), (why, str(ei.value))


def test_unknown_schema_for_decode_any():
    with pytest.raises(DecodeError, match="unknown schema 'amrd/Teleporter'"):
        decode_any(msgpack.packb({"_s": "amrd/Teleporter", "_v": 1}))
    assert "amrd/LaserScan" in registered_schemas()


@settings(max_examples=120, deadline=None)
@given(st.binary(max_size=256))
def test_random_bytes_raise_decode_error_only(data):
    for target in (LaserScan, Pose, Message):
        try:
            target.decode(data)
        except DecodeError:
            pass


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=12)


@settings(max_examples=120, deadline=None)
@given(st.sampled_from(SAMPLES), st.sampled_from(["stamp", "angle", "range", "x", "covariance", "data", "points", "counters", "linear", "_v"]), msgpack_values)
def test_mutated_fields_raise_decode_error_only(msg, field, value):
    w = wire(msg)
    w[field] = value
    try:
        type(msg).decode(msgpack.packb(w, use_bin_type=True))
    except DecodeError:
        pass


# --- one encoder, one decoder: fixed wire bytes, the same verdict through every entry point --------


MORE_SAMPLES = SAMPLES + [
    scan(1600),
    scan(0),
    Pose(stamp=3, frame_id="odom", x=1, y=2, theta=0),  # ints in float fields, default covariance
    Path(stamp=0.0, points=np.zeros((0, 2)), goal_theta=1.25),
    ParticleCloud(stamp=1.0, poses=np.arange(30, dtype=np.float32).reshape(10, 3), weights=np.full(10, 0.1, np.float32)),
    OccupancyGridMsg(stamp=0.0, resolution=0.05, origin_x=0, origin_y=0, data=np.zeros((600, 600), np.int8)),  # > copy limit
    Transform(stamp=0.0, parent="map", child="odom", x=0.1, y=0.2, theta=3.0),
    SimTruth(stamp=0.0, x=0, y=0, theta=0, v=0, omega=0, wheel_omega_right=0, wheel_omega_left=0, collision=True,
             obstacles=np.array([[0, 2, 1.0, 2.0, 0.5, 0.5, 0.5]])),
]


def reference_wire(msg: Message) -> dict:
    return msg.to_wire()


@pytest.mark.parametrize("msg", MORE_SAMPLES, ids=lambda m: type(m).__name__)
def test_encode_is_msgpack_of_the_wire_map_and_round_trips_to_the_same_bytes(msg):
    assert msg.encode() == msgpack.packb(reference_wire(msg), use_bin_type=True)
    back = type(msg).decode(msg.encode())
    assert back.encode() == msg.encode()


# sha256 (first 16 bytes) of the encoding of each message below, as the codec has written it since
# the recordings began: recordings and remote clients read these bytes, so they must not change.
WIRE_SHA256 = {
    "scan1600": "5aa4a56edaff28dd7624effa1ced09fa",
    "scan0": "81de78ce303910ca9dd3f10e6088cb97",
    "pose": "f8b8df0dc0cdc19d1caf574205ac0b9d",
    "path": "8668f91a02e5465867b1193d42880c58",
    "health": "b48365b2075a28609bdfa1d0c854d4ff",
    "grid": "6ba9b8ca87593c5b40d9312e29f7961a",
    "particles": "0f11d9fbd3db78a8c2fac80163bbed19",
    "keyboard": "d1af01d27ef4688ffb1fd29230d8fea0",
    "transform": "b5eedca80dd7b795ce5fc09c796f590e",
}


def test_wire_bytes_are_unchanged():
    import hashlib

    msgs = {
        "scan1600": scan(1600), "scan0": scan(0),
        "pose": Pose(stamp=3, frame_id="odom", x=1, y=2, theta=0),
        "path": Path(stamp=0.0, points=np.array([[0.0, 0.0], [1.0, 2.0]]), goal_theta=None),
        "health": Health(stamp=0.0, service="lidar", state="running", counters={"scans": 3, "rate_hz": 14.9}),
        "grid": OccupancyGridMsg(stamp=0.0, resolution=0.05, origin_x=0, origin_y=0, data=np.zeros((600, 600), np.int8)),
        "particles": ParticleCloud(stamp=1.0, poses=np.arange(30, dtype=np.float32).reshape(10, 3),
                                   weights=np.full(10, 0.1, np.float32)),
        "keyboard": KeyboardCommand(stamp=0.0, linear=1, angular=-1),
        "transform": Transform(stamp=0.0, parent="map", child="odom", x=0.1, y=0.2, theta=3.0),
    }
    got = {k: hashlib.sha256(m.encode()).hexdigest()[:32] for k, m in msgs.items()}
    assert got == WIRE_SHA256


def test_encoder_converts_like_the_reference():
    odd = LaserScan(stamp=np.float32(2.5), angle=np.linspace(0, 1, 8)[::-1],  # float64, negative stride
                    range=[1.0] * 8, quality=np.arange(8, dtype=np.int64), time_offset=np.zeros(8, ">f4"),
                    range_min=0, scan_time=True)
    assert odd.encode() == msgpack.packb(reference_wire(odd), use_bin_type=True)
    back = LaserScan.decode(odd.encode())
    assert back.angle.dtype == np.float32 and np.allclose(back.angle, np.linspace(0, 1, 8)[::-1])
    assert back.range_min == 0.0 and type(back.range_min) is float and back.scan_time == 1.0


def test_encoder_converts_strided_and_foreign_arrays():
    base = scan(8)
    cases = {"strided float32": np.arange(16, dtype=np.float32)[::2],  # right dtype, not contiguous
             "decoded view": LaserScan.decode(base.encode()).angle,  # read-only, the wire dtype object
             "big-endian": np.arange(8, dtype=">f4"),
             "list": [0.5] * 8}
    for what, angle in cases.items():
        msg = LaserScan(stamp=1.0, angle=angle, range=base.range, quality=base.quality, time_offset=base.time_offset)
        assert msg.encode() == msgpack.packb(reference_wire(msg), use_bin_type=True), what
        assert np.array_equal(LaserScan.decode(msg.encode()).angle, np.asarray(angle, np.float32)), what
    flat = scan(8)
    flat.angle = np.zeros((2, 4), np.float32)  # right dtype, wrong rank: encoded as is, refused on decode
    assert flat.encode() == msgpack.packb(reference_wire(flat), use_bin_type=True)
    with pytest.raises(DecodeError, match="angle: expected 1 dimensions"):
        LaserScan.decode(flat.encode())


def test_decoded_arrays_are_views_and_read_only():
    back = LaserScan.decode(scan(100).encode())
    for a in (back.angle, back.range, back.quality, back.time_offset):
        assert not a.flags.writeable  # a frombuffer view of the payload: consumers must copy to modify
    with pytest.raises(ValueError):
        back.range[0] = 1.0


def test_finite_checks_on_every_float_array_without_warnings():
    import warnings

    big = scan(16)
    big.range = np.full(16, 3.0e38, np.float32)  # finite, but a float32 sum or dot would overflow
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(LaserScan.decode(big.encode()).range, big.range)
        for field in ("angle", "range", "time_offset"):
            for bad in (np.nan, np.inf, -np.inf):
                s = wire(scan(16))
                a = np.zeros(16, np.float32)
                a[7] = bad
                s[field] = {**s[field], "b": a.tobytes()}
                with pytest.raises(DecodeError, match=f"amrd/LaserScan.{field}: array must be finite"):
                    LaserScan.decode(msgpack.packb(s))
        p = wire(Path(stamp=0.0, points=np.zeros((3, 2))))
        p["points"]["b"] = np.array([0, 0, 1, np.nan, 2, 2], np.float64).tobytes()
        with pytest.raises(DecodeError, match="amrd/Path.points: array must be finite"):
            Path.decode(msgpack.packb(p))


def test_defaults_and_dict_subclass_and_undeclared_subclass():
    import collections

    w = wire(scan(4))
    for k in ("frame_id", "range_min", "scan_time"):
        del w[k]
    back = LaserScan.decode(msgpack.packb(w))
    assert (back.frame_id, back.range_min, back.scan_time) == ("laser", 0.2, 0.0)
    h = wire(Health(stamp=0.0, service="x", state="running"))
    del h["counters"]
    assert Health.decode(msgpack.packb(h)).counters == {}
    assert LaserScan.from_wire(collections.OrderedDict(wire(scan(4)))).stamp == 1.5

    class Louder(LaserScan):  # not declared with @message: decodes as its base's schema
        pass

    assert type(Louder.from_wire(wire(scan(4)))) is Louder


def _verdict(fn):
    try:
        return "ok", fn()
    except DecodeError as exc:
        return "error", str(exc)


def _same(a, b) -> bool:
    if a[0] != b[0]:
        return False
    if a[0] == "error":
        return a[1] == b[1]
    x, y = a[1], b[1]
    if type(x) is not type(y):
        return False
    for f in x._fields:
        u, v = getattr(x, f.name), getattr(y, f.name)
        if isinstance(u, np.ndarray):
            if not (isinstance(v, np.ndarray) and u.dtype == v.dtype and u.shape == v.shape and np.array_equal(u, v)):
                return False
        elif not (u == v and type(u) is type(v)):
            return False
    return True


array_headers = st.fixed_dictionaries({
    "dt": st.sampled_from(["<f4", "<f8", "|u1", "|i1", "float32", "f4", ">f4", "<i4", "nonsense", 4]),
    "sh": st.lists(st.integers(-2, 20) | st.sampled_from([2, 3, 16, 2**31, True]), max_size=3) | st.just("16"),
    "b": st.binary(max_size=160) | st.sampled_from([np.zeros(16, np.float32).tobytes(), np.zeros(6, np.float64).tobytes(),
                                                    np.zeros(9, np.float64).tobytes(), bytes(16), "text"]),
}) | st.dictionaries(st.sampled_from(["dt", "sh", "b", "x"]), st.integers(0, 4), max_size=4)


ARRAY_FIELDS = ("angle", "range", "quality", "time_offset", "covariance", "data", "points", "poses", "weights", "obstacles")


@st.composite
def near_miss_array(draw, orig: dict) -> dict:
    """An array map one or two small steps from a valid one (the cases a fast path might get wrong)."""
    dt, sh, b = orig["dt"], list(orig["sh"]), orig["b"]
    n_bytes = len(b)
    out = {"dt": dt, "sh": sh, "b": b}
    for k in draw(st.lists(st.sampled_from(["nan", "dt", "sh", "b"]), max_size=2, unique=True)):
        if k == "nan" and dt in ("<f4", "<f8") and n_bytes:
            a = np.frombuffer(b, dt).copy()
            a[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf, 1e300 if dt == "<f8" else 3e38]))
            out["b"] = a.tobytes()
        elif k == "dt":
            out["dt"] = draw(st.sampled_from(["<f4", "<f8", "|u1", "|i1", "float32", "f4", ">f4", "=f8", "<i4", "nonsense", 4, None]))
        elif k == "sh":
            out["sh"] = draw(st.sampled_from([sh[::-1], sh + [1], sh[:-1], [len(b)], [2**31] + sh[1:], [True] * len(sh),
                                              [-1] + sh[1:], [float(d) for d in sh], tuple(sh), "16", None]))
        elif k == "b":
            out["b"] = draw(st.sampled_from([b[:-1], b + b"\0", "x" * n_bytes, n_bytes, None, b""]))
    if draw(st.booleans()):
        out = draw(st.sampled_from([{**out, "extra": 1}, {k2: v for k2, v in out.items() if k2 != "b"},
                                    {"dt": out["dt"], "sh": out["sh"], "B": out["b"]}, [out["dt"], out["sh"], out["b"]], out]))
    return out


WITH_ARRAYS = [m for m in MORE_SAMPLES if any(f.kind == "array" for f in m._fields) and not isinstance(m, OccupancyGridMsg)]
WITH_ARRAYS.append(OccupancyGridMsg(stamp=0.0, resolution=0.1, origin_x=0, origin_y=0, data=np.zeros((3, 7), np.int8)))


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(WITH_ARRAYS), st.data())
def test_near_miss_arrays_get_one_verdict_from_every_decoder(msg, data):
    w = wire(msg)
    fields = [f for f in ARRAY_FIELDS if f in w]
    for field in data.draw(st.lists(st.sampled_from(fields), min_size=1, max_size=2, unique=True)):
        w[field] = data.draw(near_miss_array(w[field]) if isinstance(w[field], dict) else st.none())
    payload = msgpack.packb(w, use_bin_type=True)
    typed = _verdict(lambda: type(msg).decode(payload))
    for other in (_verdict(lambda: Message.decode(payload)),
                  _verdict(lambda: type(msg).from_wire(msgpack.unpackb(payload, raw=False, strict_map_key=False)))):
        assert _same(typed, other), (typed, other)


_DROP = object()  # a mutation that removes the field


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MORE_SAMPLES[:9] + MORE_SAMPLES[10:]),
       st.lists(st.tuples(st.sampled_from(["stamp", "angle", "range", "quality", "time_offset", "x", "covariance", "data", "points",
                                           "counters", "linear", "goal_theta", "frame_id", "_v", "_s", "poses", "weights",
                                           "collision", "range_min"]),
                          st.one_of(msgpack_values, array_headers, st.just(_DROP))), min_size=1, max_size=3))
def test_mutated_maps_get_one_verdict_from_every_decoder(msg, mutations):
    w = wire(msg)
    for field, value in mutations:
        if value is _DROP:
            w.pop(field, None)
        else:
            w[field] = value
    payload = msgpack.packb(w, use_bin_type=True)
    obj = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    typed = _verdict(lambda: type(msg).decode(payload))
    if typed[0] == "ok" or "wrong schema" not in typed[1]:
        assert _same(typed, _verdict(lambda: Message.decode(payload))), (mutations, typed)
    assert _same(typed, _verdict(lambda: type(msg).from_wire(obj))), (mutations, typed)


@_base.message("test/Float64Vector", 1)
class _Float64Vector(Message):  # a 1-D float64 field: no shared message has one
    values: Annotated[np.ndarray, Array("float64", ndim=1)]


def _bits_array(draw, dtype: str, n: int) -> np.ndarray:
    """An array of arbitrary bit patterns, with the float specials and the near-specials (top
    byte 0x7f/0xff but finite, e.g. 2**127)."""
    u = np.dtype(dtype.replace("f", "u"))
    # hypothesis draws the seed, numpy the bytes: drawing the 64 kB of a 16385-point scan with
    # st.binary made this test three times as long (38 s against 13 s, loaded machine), and at
    # that size hypothesis shrinks no better than random bytes; the specials below are the edge cases
    rng = np.random.default_rng(draw(st.integers(0, 2**64 - 1)))
    bits = np.frombuffer(rng.bytes(n * u.itemsize), u).copy()
    f = np.dtype(dtype)
    specials = np.array([np.nan, -np.nan, np.inf, -np.inf, 2.0**127, -(2.0**127), np.finfo(f).max, np.finfo(f).min,
                         2.0**127 * 1.5, 0.0, -0.0, 1.0], dtype=f).view(u)
    specials = np.concatenate([specials, np.array([0x7F800001, 0xFFC00001, 0x7FFFFFFF] if u.itemsize == 4 else
                                                  [0x7FF0000000000001, 0xFFF8000000000001], u)])
    for _ in range(draw(st.integers(0, 3))):
        if n:
            bits[draw(st.integers(0, n - 1))] = specials[draw(st.integers(0, len(specials) - 1))]
    if draw(st.booleans()):  # mostly-finite data, like a real scan
        bits = np.where(np.isfinite(bits.view(f)), bits, np.zeros(1, f).view(u))
        if n:
            bits[draw(st.integers(0, n - 1))] = specials[draw(st.integers(0, len(specials) - 1))]
    return bits.view(f)


@settings(max_examples=300, deadline=None)
@given(st.data(), st.sampled_from([0, 1, 7, 1600, 16385]))
def test_finiteness_check_agrees_with_numpy_on_any_bit_pattern(data, n):
    s = wire(scan(n))
    field = data.draw(st.sampled_from(["angle", "range", "time_offset"]))
    a = _bits_array(data.draw, "<f4", n)
    s[field] = {**s[field], "b": a.tobytes()}
    verdict = _verdict(lambda: LaserScan.decode(msgpack.packb(s)))
    assert verdict[0] == ("ok" if np.isfinite(a).all() else "error"), verdict
    if verdict[0] == "ok":
        assert np.array_equal(getattr(verdict[1], field).view(np.uint32), a.view(np.uint32))
    else:
        assert verdict[1] == f"amrd/LaserScan.{field}: array must be finite"
    v = _bits_array(data.draw, "<f8", min(n, 9000))
    got = _verdict(lambda: _Float64Vector.decode(_Float64Vector(values=v).encode()))
    assert got[0] == ("ok" if np.isfinite(v).all() else "error"), got


def test_an_old_version_with_an_upgrade_still_decodes():
    """NavStatus v1 (the controller's tracking state, in recordings from before the navigator)
    decodes as v2 with its state mapped; what does not upgrade, or an unknown version, is refused."""
    from amrd.messages.types import NavStatus

    old = msgpack.packb({"_s": "amrd/NavStatus", "_v": 1, "stamp": 3.5, "goal_id": 2, "state": "reached",
                         "distance_left_m": 0.1, "speed_mps": 0.2, "reason": ""})
    st = NavStatus.decode(old)
    assert (st.stamp, st.goal_id, st.state, st.distance_left_m) == (3.5, 2, "succeeded", 0.1) and st.final
    assert Message.decode(old) == st
    bad = msgpack.packb({"_s": "amrd/NavStatus", "_v": 1, "stamp": 3.5, "goal_id": 2, "state": "flying"})
    with pytest.raises(DecodeError, match="version 1 payload does not upgrade: state 'flying'"):
        NavStatus.decode(bad)
    with pytest.raises(DecodeError, match="unsupported version 3"):
        NavStatus.decode(msgpack.packb({"_s": "amrd/NavStatus", "_v": 3, "stamp": 1.0, "goal_id": 1, "state": "idle"}))


# --- the refusal every queryable sends ---------------------------------------------------------

def test_a_request_error_names_its_field_for_the_refusal():
    from amrd.messages.queries import GoalRequest, InitialPoseRequest, StopRequest

    cases = ((GoalRequest, {"op": "set", "x": "one", "y": 0.0}, "x", "bad_request"),
             (GoalRequest, {"op": "set", "x": 1.0}, "y", "bad_request"),  # its own check (__post_init__)
             (GoalRequest, {"x": 1.0}, "op", "bad_request"),  # missing
             (StopRequest, {"op": "halt"}, "op", "bad_request"),
             (StopRequest, {"op": "status", "typo": 1}, "typo", "bad_request"),  # unknown key
             (InitialPoseRequest, {"x": 0.0, "y": 0.0, "theta": float("inf")}, "theta", "not_a_number"),
             (InitialPoseRequest, {"x": 0.0, "y": 0.0, "theta": 0.0, "cov": [1.0] * 4}, "cov", "bad_request"))
    for request_type, wire, field, reason in cases:
        with pytest.raises(DecodeError) as err:
            request_type.from_wire(wire)
        assert (err.value.field, err.value.reason) == (field, reason), (wire, str(err.value))
        assert str(err.value).startswith(request_type._schema) and field in str(err.value)


def test_a_refusal_is_one_typed_message_and_a_plain_one_reads_as_it():
    from amrd.messages.queries import Refusal

    refusal = Refusal(error="goal (12.0, 0.0) is outside the map", reason="off_map", detail={"kept": "seed_room"})
    wire = msgpack.unpackb(msgpack.packb(refusal.to_reply()), raw=False)
    assert wire["ok"] is False and wire["_s"] == "amrd/Refusal" and wire["_v"] == 1
    assert Refusal.of(wire) == refusal == Refusal.from_wire(wire)
    # an older daemon's or an untyped handler's plain map: its extra keys become the detail
    plain = Refusal.of({"ok": False, "error": "no map named 'x'", "name": "x", "kept": "seed_room"})
    assert plain == Refusal(error="no map named 'x'", reason="refused", detail={"name": "x", "kept": "seed_room"})
    assert Refusal.of({"ok": False}).error == "refused without a reason"
    # a refusal whose typed fields are broken still reads as a refusal, saying so
    broken = Refusal.of({"_s": "amrd/Refusal", "_v": 1, "ok": False, "error": 3})
    assert broken.reason == "malformed_refusal" and "Refusal.error" in broken.error
