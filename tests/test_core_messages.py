"""Message framework: round trips, and every malformed payload raises DecodeError only."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.messages import (DecodeError, Health, KeyboardCommand, LaserScan, Message, OccupancyGridMsg, Path, Pose,
                           decode_any, registered_schemas)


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
