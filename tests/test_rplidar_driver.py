"""The RPLIDAR driver: revolution assembly, and the real driver on real ptys against the
emulator (every stream format, health Error -> RESET, giving up, a missing mode, unplug and
replug mid-scan)."""

from __future__ import annotations

import asyncio
import math
import os
import tempfile

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.drivers.rplidar import (
    LidarHealthError,
    LidarModeError,
    RevolutionAssembler,
    RPLidarDriver,
    device_to_laser_angle,
)
from amrd.protocol import rplidar as P

from conftest import SIM_OBSTACLE_THRESHOLD, LoopLag, wait_until
from test_rplidar_support import fast_lidar_config, fast_sim_config, noise_sigma_m, room_source, running_emulator

# --- revolution assembly (pure) ----------------------------------------------------------

def _meas(angles_deg, dist_mm, quality=188, start=None):
    n = len(angles_deg)
    return P.Measurements(np.rint(np.asarray(angles_deg) * 64).astype(np.int32), (np.asarray(dist_mm) * 4).astype(np.int32),
                          np.full(n, quality, np.uint8), np.zeros(n, bool) if start is None else np.asarray(start, bool))


def test_device_clockwise_degrees_become_counter_clockwise_laser_radians():
    got = device_to_laser_angle(np.array([0, 90, 180, 270, 359]) * 64)
    assert np.allclose(got, [0.0, -math.pi / 2, math.pi, math.pi / 2, math.radians(1)])


def test_assembler_splits_at_start_flags_drops_invalid_sorts_and_times_points():
    T = 0.001
    asm = RevolutionAssembler(T, 0.2, 10.0, min_points=2, latency_s=0.0, frame_id="laser")
    # a partial revolution (dropped), then a full one, then the start of the next
    ang = [300, 310, 0.5, 90, 180, 200, 270, 355, 1.0]
    dist = [1000, 1000, 1000, 2000, 0, 50000, 3000, 100, 1000]
    start = [0, 0, 1, 0, 0, 0, 0, 0, 1]
    scans = asm.push(_meas(ang, dist, start=start), t_rx=10.0)
    assert len(scans) == 1
    s = scans[0]
    # kept: 0.5 deg (1 m), 90 deg (2 m), 270 deg (3 m); dropped: 0 mm, beyond max, nearer than min
    assert np.all(np.diff(s.angle) >= 0) and s.frame_id == "laser"
    assert np.allclose(s.range, [2.0, 1.0, 3.0])  # sorted CCW: -90 deg, -0.5 deg, +90 deg
    assert np.allclose(s.angle, np.radians([-90.0, -0.5, 90.0]), atol=1e-6)
    # the last sample arrived at t_rx; samples are T apart; the stamp is the revolution's first sample
    assert s.stamp == pytest.approx(10.0 - 6 * T)
    assert np.allclose(s.time_offset, [T, 0.0, 4 * T], atol=1e-7)
    assert s.scan_time == pytest.approx(6 * T)
    # too few valid points: counted, not published
    scans = asm.push(_meas([5, 6, 0.1], [0, 0, 1000], start=[0, 0, 1]), t_rx=10.003)
    assert scans == [] and asm.short_revolutions == 1


def test_assembler_follows_the_device_sample_clock_through_reception_jitter():
    T = 0.0005
    asm = RevolutionAssembler(T, 0.1, 30.0, min_points=1, latency_s=0.0, frame_id="laser")
    stamps, true_stamps = [], []
    rng = np.random.default_rng(1)
    n = 100
    for i in range(40):
        k = np.arange(n) + i * n
        delay = rng.uniform(0, 0.01)  # OS buffering delays each batch by up to 10 ms
        t_rx = (k[-1] + 1) * T + delay  # sample k is measured at (k + 1) T
        for sc in asm.push(_meas(k * 3.6 % 360, np.full(n, 1000), start=k % 100 == 0), t_rx=t_rx):
            stamps.append(sc.stamp)
            true_stamps.append((len(true_stamps) * 100 + 1) * T)
    err = np.array(stamps) - np.array(true_stamps)
    # never earlier than the truth, never later than the jitter, and it only ever gets better
    assert np.all(err >= -1e-9) and np.all(err <= 0.01)
    assert np.all(np.diff(err) <= 1e-9)
    assert err[-1] < 0.002


def test_assembler_stamps_never_go_back_after_a_reader_stall():
    """A reader stalled for 80 ms (a loaded machine) takes the first batch after it for a gap in
    the data and stamps it late; the batches buffered behind it arrive at once. Stamps and point
    times must still increase (the scan matcher refuses a scan older than the previous one), and
    the estimate must come back to the device clock."""
    T = 0.0005
    asm = RevolutionAssembler(T, 0.1, 30.0, min_points=1, latency_s=0.0, frame_id="laser")
    n = 100
    scans, times = [], []
    for i in range(60):
        k = np.arange(n) + i * n
        t_rx = (k[-1] + 1) * T
        if i == 20:
            t_rx += 0.08  # the stall: this batch is read 80 ms late
        elif 20 < i < 36:
            t_rx = max(t_rx, (20 * n + n) * T + 0.08 + (i - 20) * 1e-4)  # the backlog, read at once
        for sc in asm.push(_meas(k * 3.6 % 360, np.full(n, 1000), start=k % 100 == 0), t_rx=t_rx):
            scans.append(sc)
            times.append(sc.stamp + sc.time_offset.astype(np.float64))
    stamps = np.array([s.stamp for s in scans])
    assert np.all(np.diff(stamps) > 0), np.diff(stamps).min()
    assert all(a.max() < b.min() for a, b in zip(times[:-1], times[1:]))  # (points are in angle order)
    true_last = ((len(stamps) - 1) * 100 + 1) * T
    assert abs(stamps[-1] - true_last) < 0.002  # back on the device clock once the backlog is read


# --- the driver against the emulator on a pty ---------------------------------------------

async def _collect(driver: RPLidarDriver, n: int, timeout: float = 10.0) -> list:
    out = []
    gen = driver.scans()
    try:
        async def take():
            async for scan in gen:
                out.append(scan)
                if len(out) >= n:
                    return
        await asyncio.wait_for(take(), timeout)
    finally:
        await gen.aclose()
    return out


def _check_scans_against_truth(scans, cfg, expected_points: float):
    for scan in scans:
        truth = room_source()(scan.angle.astype(np.float64), 0.0)
        err = np.abs(scan.range - truth)
        sigma = noise_sigma_m(truth, cfg)
        assert np.mean(err <= 4 * sigma + 0.01) > 0.995, float(np.max(err / sigma))
        assert np.all(np.diff(scan.angle) >= 0) and scan.angle.min() > -math.pi - 1e-6 and scan.angle.max() <= math.pi + 1e-6
        assert scan.time_offset.min() >= -1e-6 and scan.time_offset.max() <= scan.scan_time + 1e-3
    # counts and durations from the median revolution: on a loaded machine the emulator may
    # skip ahead (a stream restart) and shorten one revolution
    assert abs(np.median([len(s.range) for s in scans]) / expected_points - 1) < 0.05
    assert abs(np.median([s.scan_time for s in scans]) - 1 / 15.0) < 0.004


@pytest.mark.parametrize("mode,period_us", [("Sensitivity", 63), ("Express", 126), ("Standard", 252), ("typical", 63)])
async def test_driver_streams_every_a3_format_with_ranges_matching_the_truth(mode, period_us):
    cfg = fast_sim_config()
    async with running_emulator(cfg) as emu:
        driver = RPLidarDriver(fast_lidar_config(emu.path, scan_mode=mode), Clock())
        try:
            scans = await _collect(driver, 5)
        finally:
            await driver.close()
        _check_scans_against_truth(scans[1:], cfg, 1 / (15.0 * period_us * 1e-6))
        await asyncio.sleep(0.05)  # let the emulator read the STOP and PWM 0 sent on close
        st = driver.status
        assert (st.model, st.firmware, st.hardware, st.health) == ("A3M1", "1.29", 6, "Good")
        assert st.mode == ("Sensitivity" if mode == "typical" else mode)
        assert st.revolutions == 5 and st.bad_packets == 0 and abs(st.rate_hz - 15.0) < 1.5
        assert emu.motor_pwm == 0 and not emu.scanning  # close() stopped the scan and the motor
        want_cmd = "a520" if mode == "Standard" else P.request_express_scan({"Express": 1}.get(mode, 3)).hex()
        assert want_cmd in [r.hex() for r in emu.requests_seen]


async def test_driver_resets_a_device_in_error_and_then_scans():
    async with running_emulator() as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x8001, clears_on_reset=True)
        driver = RPLidarDriver(fast_lidar_config(emu.path), Clock())
        try:
            scans = await _collect(driver, 2)
        finally:
            await driver.close()
        assert len(scans) == 2 and driver.status.resets == 1 and emu.stats.resets == 1
        assert driver.status.health == "Good"


async def test_driver_gives_up_on_a_device_that_stays_in_error():
    async with running_emulator() as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x8002, clears_on_reset=False)
        driver = RPLidarDriver(fast_lidar_config(emu.path, health_error_resets=2), Clock())
        with pytest.raises(LidarHealthError, match=r"code 0x8002, still after 2 RESET"):
            await _collect(driver, 1)
        await driver.close()
        assert driver.status.health == "Error" and driver.status.health_code == 0x8002
        assert emu.stats.resets == 2 and emu.stats.scans_started == 0


async def test_driver_names_the_modes_when_the_configured_one_is_missing():
    async with running_emulator() as emu:
        driver = RPLidarDriver(fast_lidar_config(emu.path, scan_mode="Turbo"), Clock())
        with pytest.raises(LidarModeError, match=r"'Turbo'.*Standard \(id 0, 0x81\).*Stability \(id 4, 0x84\)"):
            await _collect(driver, 1)
        assert driver.status.state == "mode_error"
        await driver.close()


async def test_driver_waits_for_a_missing_device_and_picks_it_up():
    with tempfile.TemporaryDirectory() as d:
        link = os.path.join(d, "rplidar")
        driver = RPLidarDriver(fast_lidar_config(link), Clock())
        task = asyncio.get_running_loop().create_task(_collect(driver, 2, timeout=60))
        await wait_until(lambda: driver.status.open_failures >= 2, 20, lambda: f"failed opens ({driver.status})")
        assert driver.status.state in ("disconnected", "connecting")
        async with running_emulator(link=link):
            scans = await asyncio.wait_for(task, 60)
        await driver.close()
        assert len(scans) == 2
        assert driver.status.reconnects == 0 and driver.status.link_losses == 0  # never lost, only late


@pytest.mark.parametrize("how", ["emulator", "pty"])
async def test_driver_survives_unplug_and_replug_mid_scan(how):
    with tempfile.TemporaryDirectory() as d:
        link = os.path.join(d, "rplidar")
        async with running_emulator(link=link) as emu:
            driver = RPLidarDriver(fast_lidar_config(link), Clock())
            got: list = []
            gen = driver.scans()

            async def consume():
                async for scan in gen:
                    got.append((scan.stamp, driver.status.reconnects))

            task = asyncio.get_running_loop().create_task(consume())
            try:
                await wait_until(lambda: len(got) >= 3, 20, lambda: f"3 scans, got {len(got)} ({driver.status})")
                # pull the cable in the middle of a revolution
                await asyncio.sleep(0.02)
                if how == "emulator":
                    emu.unplug()
                else:
                    emu.pty.unplug()  # the device vanishes behind the emulator's back
                await wait_until(lambda: driver.status.state in ("disconnected", "connecting")
                                 and ("went away" in driver.status.last_error or "cannot open" in driver.status.last_error),
                                 20, lambda: f"the link loss noticed ({driver.status})")
                n_before = len(got)
                if how == "emulator":
                    emu.replug()
                else:
                    emu.pty.replug()
                await wait_until(lambda: len(got) >= n_before + 3, 30,
                                 lambda: f"3 scans after the replug, got {len(got) - n_before} ({driver.status})")
                st = driver.status
                # one resumed session; a loaded machine may need more than one attempt to get it
                assert st.reconnects == 1 and st.link_losses >= 1 and st.state == "scanning"
                assert got[-1][1] >= 1
                stamps = [g[0] for g in got]
                assert all(b > a for a, b in zip(stamps, stamps[1:]))
                assert emu.stats.power_cycles == 1
            finally:
                task.cancel()  # cancelling the consumer closes the generator it iterates
                await asyncio.wait({task}, timeout=3)
                await driver.close()


@pytest.mark.parametrize("mode", ["Sensitivity", "Standard"])
async def test_driver_point_times_match_when_the_emulator_measured_them(mode):
    records = []  # (per-sample times, bearings) as the emulator measured them
    async with running_emulator() as emu:
        T = {"Sensitivity": 63e-6, "Standard": 252e-6}[mode]

        def on_samples(bearings, true_m, mm, t):
            k = np.arange(len(bearings)) - len(bearings) // 2
            records.append((t + k * T, bearings.copy()))

        emu.on_samples = on_samples
        driver = RPLidarDriver(fast_lidar_config(emu.path, scan_mode=mode), Clock())
        try:
            async with LoopLag() as lag:
                scans = await _collect(driver, 8)
        finally:
            await driver.close()
    times = np.concatenate([r[0] for r in records])
    bearings = np.concatenate([r[1] for r in records])
    errs = []
    for scan in scans[3:]:  # the stamp estimate has settled to the lowest reception delay
        for i in range(0, len(scan.range), 25):
            t_i = scan.stamp + float(scan.time_offset[i])
            near = np.flatnonzero(np.abs(times - t_i) < 0.02)  # well inside half a revolution
            j = near[np.argmin(np.abs(np.angle(np.exp(1j * (bearings[near] - scan.angle[i])))))]
            errs.append(t_i - times[j])
    errs = np.abs(np.array(errs))
    # 2 ms / 5 ms on a quiet machine; a loaded one delays both the emulator's writes and the
    # driver's reads (two hops on this loop), and the driver cannot tell a late read from a late sample
    med_bound, p95_bound = 0.002 + 2 * lag.quantile(0.5), 0.005 + 2 * lag.quantile(0.95)
    print("time error median/p95", np.median(errs), np.quantile(errs, 0.95), "bounds", med_bound, p95_bound)
    assert np.median(errs) < med_bound and np.quantile(errs, 0.95) < p95_bound, (np.median(errs), np.quantile(errs, 0.95))


class _StallingReads:
    """A real serial port whose reader can be held (a loaded machine that does not get to the
    LiDAR's task): the device goes on streaming into the port's buffers meanwhile, and the held
    revolutions come out together once the reader goes on."""

    def __init__(self, port) -> None:
        self._port = port
        self.running = asyncio.Event()
        self.running.set()

    def __getattr__(self, name):  # name, write, drain, reset_input, bytes_waiting, close, is_open
        return getattr(self._port, name)

    async def read(self, max_bytes: int = 4096) -> bytes:
        await self.running.wait()
        return await self._port.read(max_bytes)


async def _stalled_reader_run(mode: str, stall_s: float):
    """Scans of a driver whose reader is held ``stall_s`` after its fourth scan, each with the
    clock time it was yielded; the time the reader went on; the emulator; the loop's lateness."""
    from amrd.drivers.serial import open_serial

    clock = Clock()
    ports: list[_StallingReads] = []

    async def open_stalling(path: str, baudrate: int):
        ports.append(_StallingReads(await open_serial(path, baudrate)))
        return ports[-1]

    # the emulator bursts what it is late with instead of skipping ahead, so that its revolutions
    # stay a period apart (the truth the stamps are checked against) through short loop stalls
    async with running_emulator(fast_sim_config(max_lag_s=5.0)) as emu, LoopLag() as lag:
        driver = RPLidarDriver(fast_lidar_config(emu.path, scan_mode=mode), clock, open_port=open_stalling)
        got: list[tuple[float, object]] = []
        resumed_at = math.nan
        gen = driver.scans()
        try:
            async with asyncio.timeout(20):
                async for scan in gen:
                    got.append((clock.now(), scan))
                    if len(got) == 4:  # streaming: the reader is held for stall_s
                        ports[-1].running.clear()
                        await clock.sleep(stall_s)
                        resumed_at = clock.now()
                        ports[-1].running.set()
                    if math.isfinite(resumed_at) and got[-1][0] - resumed_at > 0.5:
                        break
        finally:
            await gen.aclose()
            await driver.close()
    return got, resumed_at, emu, lag, driver.status


@pytest.mark.parametrize("mode", ["Sensitivity", "Standard"])
async def test_driver_stamps_a_backlog_by_the_device_timing_not_its_arrival(mode):
    """After a stall the revolutions buffered behind the reader arrive at once; each keeps the
    time the device measured it, a revolution period after the one before, so the collision
    monitor, the scan matcher and AMCL see how old they are. (Stamped at their arrival, the
    first read's revolutions came out as fresh as the last byte, the ones behind squeezed after
    them.)"""
    period_s = 1.0 / 15.0  # the emulated A3's revolution
    stall_s = 0.6          # about nine revolutions
    tries = []
    for _attempt in range(3):
        got, resumed_at, emu, lag, status = await _stalled_reader_run(mode, stall_s)
        # the truth holds only while the emulated device streamed without a gap: on a machine so
        # loaded that this loop stalled, the emulator lost bytes at the pty or skipped ahead (an
        # emulator on a shared loop, not the driver): measure again
        tries.append(f"lag p99 {lag.quantile(0.99):.3f} s, {emu.stats.bytes_lost} bytes lost, {emu.stats.lag_skips} skips")
        if emu.stats.bytes_lost == 0 and emu.stats.lag_skips == 0:
            break
    else:
        pytest.fail(f"the emulator could not stream without a gap in three runs (this machine's load): {tries}")
    ref = got[3][1]  # the last one before the stall
    after = got[4:]
    backlog = [s for t, s in after if t > resumed_at and s.stamp + s.scan_time < resumed_at - 0.5 * period_s]
    err = np.array([s.stamp - (ref.stamp + (j + 1) * period_s) for j, (_, s) in enumerate(after)])
    bound = 0.1 * period_s + 2 * lag.quantile(0.99)
    what = (f"{len(backlog)} of {len(after)} scans after the stall ended before it; stamp errors against the device's "
            f"revolutions {np.round(err, 4)} (bound {bound:.4f} s); ages at arrival "
            f"{[round(t - s.stamp - s.scan_time, 3) for t, s in after]}; short revolutions {status.short_revolutions}; "
            f"runs {tries}; emulator {emu.stats}")
    assert status.short_revolutions == 0, what  # one scan a revolution
    assert len(backlog) >= 5, what
    assert np.all(np.abs(err) < bound), what
    assert np.all(np.diff([s.stamp for _, s in got]) > 0), what


async def test_driver_scans_of_the_shipped_room_match_the_ray_cast_truth():
    from pathlib import Path

    from amrd.paths import resolve_data_path
    from amrd.sim.lidar_scenes import map_scene_source

    room = Path(resolve_data_path("etc/maps/seed_room.yaml"))  # shipped in the package
    pose = (0.4, 0.3, 0.7)  # a yawed laser: a sign error in the angle convention cannot hide
    truth_of = map_scene_source(str(room), pose, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    cfg = fast_sim_config(dropout_prob=0.0)
    async with running_emulator(cfg, source=truth_of) as emu:
        driver = RPLidarDriver(fast_lidar_config(emu.path), Clock())
        try:
            scans = await _collect(driver, 3)
        finally:
            await driver.close()
    for scan in scans[1:]:
        truth = truth_of(scan.angle.astype(np.float64), 0.0)
        ok = np.isfinite(truth)
        err = np.abs(scan.range[ok] - truth[ok])
        sigma = noise_sigma_m(truth[ok], cfg)
        # at depth edges the sampled and the decoded bearing straddle the edge: allow a few
        assert np.mean(err <= 4 * sigma + 0.02) > 0.98
        assert ok.mean() > 0.98 and len(scan.range) > 900


async def test_driver_rides_through_a_noisy_link():
    cfg = fast_sim_config(byte_error_prob=2e-4)  # ~4 corrupted bytes per second at 21.8 kB/s
    async with running_emulator(cfg, seed=8) as emu:
        driver = RPLidarDriver(fast_lidar_config(emu.path, scan_mode="Sensitivity"), Clock())
        try:
            scans = await _collect(driver, 20, timeout=15)
        finally:
            await driver.close()
        assert emu.stats.bytes_corrupted > 0
    st = driver.status
    assert st.bad_packets > 0 and st.link_losses == 0  # checksums catch it; the link stays up
    # a corrupted capsule costs its samples and its predecessor's: revolutions stay nearly full
    full = 1 / (15.0 * 63e-6)
    assert np.median([len(s.range) for s in scans]) > 0.95 * full
    for scan in scans[1:]:
        truth = room_source()(scan.angle.astype(np.float64), 0.0)
        assert np.mean(np.abs(scan.range - truth) <= 4 * noise_sigma_m(truth, cfg) + 0.01) > 0.995
