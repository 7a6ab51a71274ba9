"""Fuzzing the streaming decoders: random and mutated inputs in random chunks never raise
anything but ``RPLidarProtocolError``, never hang, and the decoders recover alignment after
garbage; bad checksums and bad check bits are rejected and counted."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amrd.protocol import rplidar as P

N_INPUTS = 10_000


def _valid_stream(kind: str, rng: np.random.Generator, packets: int) -> bytes:
    if kind == "standard":
        n = packets
        return P.encode_standard_nodes(rng.integers(0, P.ANGLE_FULL_Q6, n), rng.integers(0, 65536, n),
                                       rng.integers(0, 64, n), rng.random(n) < 0.05)
    out = []
    w = int(rng.integers(0, P.ANGLE_FULL_Q6))
    for i in range(packets):
        if kind == "express":
            out.append(P.encode_legacy_capsule(w, i == 0, rng.integers(0, 16384, 32), rng.integers(0, 64, 32)))
        elif kind == "dense":
            out.append(P.encode_dense_capsule(w, i == 0, rng.integers(0, 65536, 40)))
        else:
            enc = P.encode_ultra_cabins(rng.integers(0, 25000, 96), int(rng.integers(0, 25000)))
            out.append(P.encode_ultra_capsule(w, i == 0, enc.cabins))
        w = (w + int(rng.integers(200, 700))) % P.ANGLE_FULL_Q6
    return b"".join(out)


def _mutate(data: bytes, rng: np.random.Generator) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        op = int(rng.integers(0, 5))
        if not b:
            b += rng.bytes(8)
        pos = int(rng.integers(0, len(b)))
        if op == 0:
            b[pos] ^= 1 << int(rng.integers(0, 8))  # bit flip
        elif op == 1:
            b[pos] = int(rng.integers(0, 256))  # byte replace
        elif op == 2:
            del b[pos:pos + int(rng.integers(1, 9))]  # lost bytes (overrun)
        elif op == 3:
            b[pos:pos] = rng.bytes(int(rng.integers(1, 9)))  # inserted garbage
        else:
            b[pos:pos] = b"\xa5\x5a" if rng.random() < 0.5 else bytes((0xA0 | int(rng.integers(16)), 0x50 | int(rng.integers(16))))
    return bytes(b)


def _make_decoder(kind: str):
    if kind == "requests":
        return P.RequestParser()
    return P.make_stream_decoder(P.StreamType.from_name(kind))


KINDS = ["standard", "express", "dense", "ultra"]


@pytest.mark.parametrize("kind", KINDS + ["requests"])
def test_streaming_decoder_survives_random_and_mutated_inputs(kind):
    rng = np.random.default_rng(hash(kind) & 0xFFFF)
    dec = _make_decoder(kind)
    base = {k: _valid_stream(k, rng, 6) for k in KINDS}
    base["requests"] = b"".join(P.encode_request(c) for c in (0x25, 0x50, 0x52)) + P.request_get_conf(0x71, 3) + P.request_motor_pwm(660)
    seed_stream = base[kind]
    cpu0 = time.process_time()  # the decoder's own time: a loaded machine stretches the wall time only
    own_errors = 0
    produced = 0
    for i in range(N_INPUTS):
        if i % 3 == 0:
            data = rng.bytes(int(rng.integers(0, 300)))  # pure garbage
        elif i % 3 == 1:
            data = _mutate(seed_stream, rng)  # a mutated valid stream
        else:
            data = _mutate(base[KINDS[i % 4]], rng)  # another format's bytes, mutated
        if i % 500 == 0:
            dec = _make_decoder(kind)  # fresh state now and then
        pos = 0
        while pos < len(data):
            step = int(rng.integers(1, 200))
            try:
                out = dec.feed(data[pos:pos + step])
            except P.RPLidarProtocolError:
                own_errors += 1
            else:
                produced += len(out)
            pos += step
    cpu_s = time.process_time() - cpu0
    assert cpu_s < 40, f"{kind}: {N_INPUTS} inputs took {cpu_s:.1f} s of CPU (no input may make it crawl)"
    assert produced > 0  # the mutated valid streams do decode
    buffered = len(dec._buf)
    assert buffered < 4096, f"{kind}: the decoder holds {buffered} bytes: it does not discard garbage"


@pytest.mark.parametrize("kind", KINDS)
def test_decoder_rejects_every_single_corruption_and_counts_it(kind):
    rng = np.random.default_rng(7)
    stream = _valid_stream(kind, rng, 20)
    size = P.StreamType.from_name(kind).packet_size
    clean = _make_decoder(kind)
    want = clean.feed(stream)
    for trial in range(60):
        b = bytearray(stream)
        k = int(rng.integers(5, 18))  # corrupt one packet in the middle (after alignment is trusted)
        off = k * size + (int(rng.integers(0, size)) if kind != "standard" else int(rng.integers(0, 2)))
        if kind == "standard":
            b[off] ^= 0x01  # S == !S, or C = 0: a detectable error
        else:
            b[off] ^= 1 << int(rng.integers(0, 8))
        dec = _make_decoder(kind)
        got = dec.feed(bytes(b))
        assert dec.bad >= 1, f"{kind} trial {trial}: corruption at byte {off} not detected"
        if kind == "standard":
            continue  # nodes have no checksum: only check-bit failures are detectable
        # capsules: the corrupted packet and its predecessor are lost; nothing else is wrong
        assert dec.good == 19
        spp = P.StreamType.from_name(kind).samples_per_packet
        # packets 0 .. k-2 decode exactly as in the clean stream (k-1 lost its successor)
        n_before = (k - 1) * spp
        assert got.angle_q6[:n_before].tolist() == want.angle_q6[:n_before].tolist()
        assert got.dist_q2[:n_before].tolist() == want.dist_q2[:n_before].tolist()
        assert len(got) == len(want) - 2 * spp


@pytest.mark.parametrize("kind", KINDS)
def test_decoder_finds_alignment_after_leading_garbage(kind):
    rng = np.random.default_rng(11)
    stream = _valid_stream(kind, rng, 12)
    clean = _make_decoder(kind).feed(stream)
    garbage = bytes(rng.integers(0, 256, 333, dtype=np.uint8))
    dec = _make_decoder(kind)
    got = P.Measurements.concat(dec.feed(c) for c in [garbage[:100], garbage[100:] + stream[:50], stream[50:]])
    # after resync the tail of the clean decode is reproduced exactly
    tail = min(len(got), len(clean)) - 40 if kind != "standard" else len(clean) - 8
    assert tail > 0
    assert got.angle_q6[-tail:].tolist() == clean.angle_q6[-tail:].tolist()
    assert got.dist_q2[-tail:].tolist() == clean.dist_q2[-tail:].tolist()
    assert dec.discarded_bytes >= (250 if kind == "standard" else 300)  # random bytes can pass as a few nodes


def test_standard_decoder_needs_several_valid_nodes_before_trusting_alignment():
    # bytes that pass the check bits at one offset for fewer than sync_nodes nodes, then real nodes
    real = P.encode_standard_nodes(np.arange(10) * 100, np.full(10, 4000), np.full(10, 15), np.zeros(10, bool))
    fake = bytes([0x01, 0x01, 0xFF, 0xFF, 0xFF]) * 2  # two "valid" nodes of junk
    dec = P.StandardNodeDecoder(sync_nodes=4)
    m = dec.feed(b"\x00\x00\x00" + fake[:7] + real)
    assert m.angle_q6.tolist()[-8:] == (np.arange(10) * 100).tolist()[-8:]
    assert 0xFFFF not in m.dist_q2.tolist() and 0x7FFF not in m.angle_q6.tolist()


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=64), conf_type=st.integers(0, 2**32 - 1))
def test_single_answer_decoders_raise_only_their_own_error(data, conf_type):
    decoders = [
        P.Descriptor.decode, P.DeviceInfo.decode_payload, P.HealthInfo.decode_payload, P.SampleRate.decode_payload,
        P.decode_acc_board_flag, P.decode_standard_nodes, P.conf_name,
        lambda d: P.decode_conf_payload(d, conf_type),
        lambda d: P.conf_u8(d, "x"), lambda d: P.conf_u16(d, "x"), lambda d: P.conf_u32(d, "x"),
        lambda d: P.Request(0x84, d).conf_type_and_mode(), lambda d: P.Request(0xF0, d).motor_pwm(),
        lambda d: P.Request(0x82, d).express_mode(),
    ]
    for dec in decoders:
        try:
            dec(data)
        except P.RPLidarProtocolError as exc:
            assert str(exc)  # every refusal says what was wrong


def test_streaming_decoders_refuse_non_bytes_with_their_own_error():
    for kind in KINDS:
        with pytest.raises(P.RPLidarProtocolError, match="takes bytes"):
            _make_decoder(kind).feed("A5 5A")  # type: ignore[arg-type]
