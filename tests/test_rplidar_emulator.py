"""The LiDAR emulator: what a client decodes equals what the emulator sampled (§8.3), the A3
sensor model, and the device behaviour on a real pty (answers, health, RESET banner, motor,
pacing to the link, a reader that stops reading loses data)."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.drivers.serial import open_serial
from amrd.protocol import rplidar as P
from amrd.sim.lidar_emulator import A3_MODES, PacketGenerator, SensorModel, device_deg_to_laser_rad

from conftest import LoopLag, wait_until
from test_rplidar_support import fast_sim_config, noise_sigma_m, room_source, running_emulator

#: Rate windows a timing test may try before it says the machine left none measurable: at a load
#: of 11 on the 2-core machine, all of five stalled in one run of six; twelve of at most 1.5 s
#: each stay far inside the test timeout.
MEASURE_WINDOWS = 12


def ellipse_source(a=6.0, b=1.5, at=(0.3, 0.2)):
    """A room with strongly varying range (0.6..6 m), so the optical offset varies per sample."""
    x0, y0 = at

    def source(bearings, t):
        c, s = np.cos(bearings), np.sin(bearings)
        A = (c / a) ** 2 + (s / b) ** 2
        B = 2 * (x0 * c / a ** 2 + y0 * s / b ** 2)
        C = (x0 / a) ** 2 + (y0 / b) ** 2 - 1
        return (-B + np.sqrt(B * B - 4 * A * C)) / (2 * A)

    return source


def _angle_diff(a, b):
    return np.abs(np.mod(a - b + math.pi, 2 * math.pi) - math.pi)


@pytest.mark.parametrize("mode_id", [0, 1, 3])
def test_decoded_bearing_and_range_equal_what_the_emulator_sampled(mode_id):
    mode = A3_MODES[mode_id]
    cfg = fast_sim_config(noise_pct_near=0.0, noise_pct_mid=0.0, noise_pct_far=0.0)
    rec = []
    src = ellipse_source()
    gen = PacketGenerator(mode, cfg, src, SensorModel(cfg, np.random.default_rng(1)), t0=100.0, phase_deg=12.3,
                          on_samples=lambda b, r, mm, t: rec.append((b.copy(), r.copy(), mm.copy())))
    times, wire = [], []
    for _ in range(400 if mode_id == 0 else 60):
        t, pkt = gen.next_packet()
        times.append(t)
        wire.append(pkt)
    assert all(t1 > t0 for t0, t1 in zip(times, times[1:]))
    m = P.make_stream_decoder(mode.stream_type).feed(b"".join(wire))
    bear = np.concatenate([r[0] for r in rec])[:len(m)]
    valid = m.dist_q2 > 0
    assert valid.mean() > 0.95
    dec_b = device_deg_to_laser_rad(m.angle_deg)
    err = np.degrees(_angle_diff(dec_b, bear))
    # the angle a client decodes is the bearing the world was asked about, to the wire's 1/64 deg
    assert np.quantile(err[valid], 0.99) <= 1 / 64 + 1e-9, np.quantile(err[valid], 0.99)
    assert err[valid].max() < 0.1
    # and the range it decodes is the truth at that decoded bearing (noise off; encoding resolution)
    truth = src(dec_b[valid], 0.0)
    assert np.quantile(np.abs(m.distance_mm[valid] / 1000 - truth), 0.99) < 0.01


def test_capsule_streams_mark_revolutions_from_the_angle_wrap():
    cfg = fast_sim_config(scan_rate_hz=10.0)
    mode = A3_MODES[3]
    gen = PacketGenerator(mode, cfg, room_source(), SensorModel(cfg, np.random.default_rng(2)), 0.0, 0.0)
    seconds = 1.0
    n = int(seconds / (96 * mode.sample_period_s))
    m = P.CapsuleDecoder(P.StreamType.ULTRA).feed(b"".join(gen.next_packet()[1] for _ in range(n)))
    starts = np.flatnonzero(m.start)
    assert len(starts) in (9, 10)  # 10 Hz for ~1 s (one capsule of decoding latency)
    per_rev = np.diff(starts)
    assert np.all(np.abs(per_rev - 1 / (10.0 * mode.sample_period_s)) <= 2)


def test_sensor_model_noise_bands_dropouts_limits_and_blind_sector():
    cfg = fast_sim_config(dropout_prob=0.1, blind_sector_center_rad=math.pi, blind_sector_width_rad=math.radians(60))
    sm = SensorModel(cfg, np.random.default_rng(3))
    n = 40000
    for r in (2.0, 4.0, 10.0):
        true = np.full(n, r)
        bearings = np.zeros(n)
        z, drop = sm.draw(n)
        mm = sm.measure_mm(true, bearings, z, drop, 28656)
        ok = mm > 0
        assert abs((~ok).mean() - 0.1) < 0.01
        sigma = float(noise_sigma_m(np.array([r]), cfg)[0])
        assert abs(np.std(mm[ok] / 1000.0) / sigma - 1.0) < 0.05
        assert abs(np.mean(mm[ok] / 1000.0) - r) < 3 * sigma / math.sqrt(ok.sum()) + 0.0005
    z, drop = np.zeros(5), np.zeros(5, bool)
    out = sm.measure_mm(np.array([0.1, 30.0, np.inf, 1.0, 1.0]), np.array([0, 0, 0, math.pi - 0.4, math.pi - 0.6]), z, drop, 28656)
    assert out.tolist() == [0, 0, 0, 0, 1000]  # too near, too far, no hit, in the blind sector, just outside


def test_emulator_is_seeded():
    cfg = fast_sim_config(dropout_prob=0.05)
    a, b = (PacketGenerator(A3_MODES[3], cfg, room_source(), SensorModel(cfg, np.random.default_rng(9)), 0.0, 0.0) for _ in range(2))
    assert [a.next_packet()[1] for _ in range(5)] == [b.next_packet()[1] for _ in range(5)]


async def _ask(port, packet: bytes, n: int, timeout=10.0) -> bytes:
    """Send ``packet``, then read until ``n`` bytes came (an answer takes milliseconds; the wall
    bound is only for a device that never answers)."""
    port.write(packet)
    return await _read(port, n, timeout)


async def _read(port, n: int, timeout=10.0) -> bytes:
    buf = b""
    deadline = time.monotonic() + timeout
    while len(buf) < n:
        try:
            buf += await asyncio.wait_for(port.read(4096), timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            raise AssertionError(f"{len(buf)} of {n} bytes in {timeout:g} s: {buf!r}") from None
    return buf


async def _drain(port, quiet_s: float = 0.1, timeout=10.0) -> bytes:
    """Read until nothing has come for ``quiet_s``: what was on its way when the device went quiet."""
    buf = b""
    deadline = time.monotonic() + timeout
    while data := await _silence(port, quiet_s):
        buf += data
        assert time.monotonic() < deadline, f"still {len(buf)} bytes after {timeout:g} s"
    return buf


async def _silence(port, seconds: float) -> bytes:
    buf = b""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            buf += await asyncio.wait_for(port.read(4096), timeout=left)
        except TimeoutError:
            break
    return buf


async def test_emulator_answers_like_an_a3_on_a_pty():
    async with running_emulator() as emu:
        with contextlib.closing(await open_serial(emu.path, 256000)) as port:
            info = await _ask(port, P.encode_request(P.Cmd.GET_INFO), 27)
            assert info[:7] == bytes.fromhex("A55A1400000004") and info[7:11] == bytes((0x31, 29, 1, 6))
            assert await _ask(port, P.encode_request(P.Cmd.GET_HEALTH), 10) == bytes.fromhex("A55A03000000 06 000000".replace(" ", ""))
            assert await _ask(port, P.request_acc_board_flag(), 11) == bytes.fromhex("A55A04000000FF01000000")
            assert await _ask(port, P.encode_request(P.Cmd.GET_SAMPLERATE), 11) == bytes.fromhex("A55A0400000015FC007E00")
            got = await _ask(port, P.request_get_conf(0x70), 13)
            assert P.conf_u16(P.decode_conf_payload(got[7:], 0x70), "n") == 5
            got = await _ask(port, P.request_get_conf(0x7C), 13)
            assert P.conf_u16(P.decode_conf_payload(got[7:], 0x7C), "t") == 3
            want = {0: (64512, 0x81, "Standard"), 1: (32256, 0x82, "Express"), 2: (16128, 0x84, "Boost"),
                    3: (16128, 0x84, "Sensitivity"), 4: (25600, 0x84, "Stability")}
            for mode, (us, ans, name) in want.items():
                for sdk1 in (False, True):  # the SDK 2.x 6-byte and SDK 1.x 36-byte forms
                    got = await _ask(port, P.request_get_conf(0x71, mode, sdk1), 15)
                    assert P.conf_u32(P.decode_conf_payload(got[7:], 0x71), "us") == us
                got = await _ask(port, P.request_get_conf(0x74, mode), 15)
                assert P.conf_u32(P.decode_conf_payload(got[7:], 0x74), "d") == 6400
                got = await _ask(port, P.request_get_conf(0x75, mode), 12)
                assert got[-1] == ans
                got = await _ask(port, P.request_get_conf(0x7F, mode), 12 + len(name))
                assert got[11:] == name.encode() + b"\x00"
            # an A3 does not answer conf types it lacks: the client times out
            port.write(P.request_get_conf(0x01))
            assert await _silence(port, 0.2) == b""


async def test_no_scan_data_until_the_motor_spins_then_paced_to_the_mode_and_link():
    async with running_emulator(fast_sim_config(motor_spin_up_s=0.2)) as emu:
        with contextlib.closing(await open_serial(emu.path, 256000)) as port:
            desc = await _ask(port, P.request_express_scan(3), 7)
            assert desc == bytes.fromhex("A55A8400004084")
            assert await _silence(port, 0.3) == b""  # motor stopped: descriptor only
            port.write(P.request_motor_pwm(660))
            assert emu.scanning  # SET_MOTOR_PWM does not end the scan
            await asyncio.sleep(0.25)
            want = 132 / (96 * 63e-6)  # 21.8 kB/s: the sample rate, under the 25.6 kB/s link
            # as in the time-scale test below: a window in which the loaded machine stalled the
            # emulator (it skips ahead) or the reader (the pty overflowed), or whose loop
            # lateness leaves the bound wide, measures the machine; the next is taken, up to
            # MEASURE_WINDOWS
            for _ in range(MEASURE_WINDOWS):
                skips, lost = emu.stats.lag_skips, emu.stats.bytes_lost
                port.reset_input()
                t0 = time.monotonic()
                async with LoopLag() as lag:
                    data = await _silence(port, 1.0)
                window = time.monotonic() - t0
                rate = len(data) / window
                tol = 0.12 + 2 * lag.quantile(1.0) / window
                if emu.stats.lag_skips == skips and emu.stats.bytes_lost == lost and tol < 0.3:
                    break
            else:
                pytest.fail(f"no window the machine left measurable: {emu.stats}, bound {tol:.2f}")
            assert abs(rate / want - 1) < tol, (rate, tol, emu.stats)
            dec = P.CapsuleDecoder(P.StreamType.ULTRA)
            dec.feed(data)
            assert dec.bad == 0 and dec.good >= 140
            port.write(P.encode_request(P.Cmd.STOP))
            await wait_until(lambda: not emu.scanning, 10, lambda: f"the stream to end ({emu.stats})")
            await _drain(port)  # the nodes on their way
            assert await _silence(port, 0.2) == b""


async def test_time_scale_speeds_the_device_up_with_the_clock():
    async with running_emulator(fast_sim_config(motor_spin_up_s=0.0), clock=Clock(2.0)) as emu:
        with contextlib.closing(await open_serial(emu.path, 256000)) as port:
            port.write(P.request_motor_pwm(660))
            await _ask(port, P.request_express_scan(3), 7)
            await asyncio.sleep(0.1)
            # A window in which the loaded machine stalled the emulator beyond its max_lag_s (it
            # skips ahead, counted) or the reader (the pty overflowed, counted) measures the
            # machine, not the device. Within a window the emulator's writes and the reader may
            # each be late by the loop's lateness, so the bound grows by twice its worst over the
            # window; a window where that leaves the bound near the factor 2 under test (a device
            # on the wall clock is off by 0.5) is not taken either: the next one is, up to
            # MEASURE_WINDOWS
            rates, tol = [], 0.0
            for _ in range(MEASURE_WINDOWS):
                skips, lost = emu.stats.lag_skips, emu.stats.bytes_lost
                port.reset_input()  # count only what arrives from now on
                t0 = time.monotonic()
                async with LoopLag() as lag:
                    data = await _silence(port, 1.5)
                window = time.monotonic() - t0
                rates.append(len(data) / window)
                tol = 0.15 + 2 * lag.quantile(1.0) / window
                if emu.stats.lag_skips == skips and emu.stats.bytes_lost == lost and tol < 0.3:
                    break
            else:
                pytest.fail(f"no window the machine left measurable: {emu.stats}, bound {tol:.2f}")
            assert abs(rates[-1] / (2 * 132 / (96 * 63e-6)) - 1) < tol, (rates, tol)


async def test_a_reader_that_stops_reading_loses_data_like_a_real_link():
    async with running_emulator(fast_sim_config(motor_spin_up_s=0.0)) as emu:
        import serial

        host = serial.Serial(emu.path, 256000, timeout=0)  # a host that opens the port and never reads
        try:
            host.write(P.request_motor_pwm(660) + P.encode_request(P.Cmd.SCAN))
            async with asyncio.timeout(10):
                while not emu.scanning:
                    await asyncio.sleep(0.02)
            # ~20 kB of nodes a second; the pty holds 20 kB on this kernel (others hold more, up
            # to a few hundred kB): loss within seconds, later when a loaded machine makes the
            # emulator skip ahead; never would be a link that queues. The bound is in bytes sent,
            # so a kernel with a larger buffer or a slow machine waits longer, not fails.
            deadline = time.monotonic() + 60.0
            while emu.stats.bytes_lost == 0:
                assert emu.stats.bytes_sent < 2_000_000 and time.monotonic() < deadline, emu.stats
                await asyncio.sleep(0.05)
            got = bytearray()
            end = time.monotonic() + 0.6
            while time.monotonic() < end:  # the host reads again: what it finds resynchronises
                chunk = host.read(65536)
                if chunk:
                    got += chunk
                else:
                    await asyncio.sleep(0.01)
            dec = P.StandardNodeDecoder()
            m = dec.feed(bytes(got[7:]))
            assert len(m) > 2000 and dec.good > 2000
        finally:
            host.close()


async def test_health_error_refuses_scans_until_reset_and_reset_prints_the_banner():
    async with running_emulator(fast_sim_config(reset_boot_s=0.2)) as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x8001)
        with contextlib.closing(await open_serial(emu.path, 256000)) as port:
            h = await _ask(port, P.encode_request(P.Cmd.GET_HEALTH), 10)
            assert P.HealthInfo.decode_payload(h[7:]) == P.HealthInfo(P.HealthStatus.ERROR, 0x8001)
            port.write(P.encode_request(P.Cmd.SCAN))
            await wait_until(lambda: emu.stats.scans_refused == 1, 10, lambda: f"the SCAN refused ({emu.stats})")
            assert await _silence(port, 0.2) == b""  # protection stop: ignored
            port.write(P.encode_request(P.Cmd.RESET))
            port.write(P.encode_request(P.Cmd.GET_INFO))  # during the reboot: discarded
            want = b"RP LIDAR System.\r\nFirmware Ver 1.29 - rtm, HW Ver 6\r\nModel: 31\r\n"
            banner = await _read(port, len(want))  # after the reboot, however late the loop got to it
            assert banner + await _silence(port, 0.2) == want  # and no answer to GET_INFO
            h = await _ask(port, P.encode_request(P.Cmd.GET_HEALTH), 10)
            assert P.HealthInfo.decode_payload(h[7:]).status is P.HealthStatus.GOOD
            assert emu.motor_pwm == 0  # a reboot stops the motor


async def test_a_new_request_ends_the_scan_stream():
    async with running_emulator(fast_sim_config(motor_spin_up_s=0.0)) as emu:
        with contextlib.closing(await open_serial(emu.path, 256000)) as port:
            port.write(P.request_motor_pwm(660))
            await _ask(port, P.encode_request(P.Cmd.SCAN), 7)
            await wait_until(lambda: emu.scanning, 10, lambda: f"the scan stream ({emu.stats})")
            port.write(P.encode_request(P.Cmd.GET_HEALTH))
            await wait_until(lambda: not emu.scanning, 10, lambda: f"the stream to end ({emu.stats})")
            await _drain(port)  # the nodes on their way and the health answer
            assert await _silence(port, 0.15) == b""


async def test_a_client_at_the_wrong_baud_rate_gets_no_answer():
    async with running_emulator() as emu:
        with contextlib.closing(await open_serial(emu.path, 115200)) as port:  # the A1 default: wrong for an A3
            assert emu.host_baudrate() == 115200
            port.write(P.encode_request(P.Cmd.GET_INFO))
            assert await _silence(port, 0.3) == b""
            assert emu.stats.wrong_baud_chunks >= 1 and emu.stats.requests == 0


async def test_a_cancelled_emulator_leaves_no_pending_read():
    """Cancelling run() (a daemon's stop) ends its pending pty read too: nothing is left for the
    loop to destroy at exit."""
    async with running_emulator():
        await asyncio.sleep(0.05)
    await asyncio.sleep(0)
    left = [t for t in asyncio.all_tasks() if "PtyDevice.read" in repr(t.get_coro())]
    assert left == []
