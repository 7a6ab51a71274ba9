"""An independent client -- the PyPI ``rplidar`` package 0.9.2 (SkoltechRobotics) -- against the
emulator's pty: device info, health and standard scans whose ranges match the scan source's
truth within the noise model. ``rplidar`` toggles DTR, which a pty cannot do (ENOTTY,
rplidar-protocol.md §16), so pyserial's POSIX DTR update is replaced by a recorder."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
import rplidar  # the third-party client (test extra): a missing one is an error, not a skip

from amrd.protocol import rplidar as P

from test_rplidar_support import fast_sim_config, noise_sigma_m, room_source, running_emulator


@pytest.fixture
def dtr_recorder(monkeypatch):
    import serial.serialposix

    calls: list[bool] = []

    def record(self):
        calls.append(bool(self._dtr_state))

    monkeypatch.setattr(serial.serialposix.Serial, "_update_dtr_state", record)
    return calls


def _client_session(path: str, n_scans: int):
    lidar = rplidar.RPLidar(path, baudrate=256000, timeout=2)
    try:
        info = lidar.get_info()
        health = lidar.get_health()
        scans = []
        for scan in lidar.iter_scans(max_buf_meas=3000):
            scans.append(scan)
            if len(scans) >= n_scans:
                break
        lidar.stop()
        lidar.stop_motor()
        return info, health, scans
    finally:
        lidar.disconnect()


async def test_rplidar_package_reads_info_health_and_scans_matching_the_truth(dtr_recorder):
    cfg = fast_sim_config(dropout_prob=0.01)
    async with running_emulator(cfg) as emu:
        info, health, scans = await asyncio.wait_for(asyncio.to_thread(_client_session, emu.path, 6), 20)
        await asyncio.sleep(0.05)
        assert info == {"model": 0x31, "firmware": (1, 29), "hardware": 6, "serialnumber": emu.info.serial_hex}
        assert health == ("Good", 0)
        src = room_source()
        for scan in scans[1:]:  # the first split may be partial
            q, ang, dist = (np.array(c, dtype=np.float64) for c in zip(*scan))
            bearing = -np.radians(ang)  # the sensor is clockwise, the laser frame counter-clockwise
            truth = src(bearing, 0.0)
            err = np.abs(dist / 1000.0 - truth)
            assert np.mean(err <= 4 * noise_sigma_m(truth, cfg) + 0.01) > 0.995
            # Standard mode: 252 us per sample at 15 Hz -> 264.6 samples per revolution, 1 % dropped
            assert 240 <= len(scan) <= 270
            assert np.all(q > 0)
        wire = [r.hex() for r in emu.requests_seen]
        assert wire[:3] == ["a5f0029402c1", "a550", "a552"]  # PWM 660 from the constructor, info, health
        assert "a520" in wire and wire[-2:] == ["a525", "a5f002000057"]  # stop, PWM 0
        assert emu.motor_pwm == 0 and not emu.scanning
        assert dtr_recorder[:2] == [True, False]  # asserted at open, de-asserted to "start the motor"


async def test_rplidar_package_sees_a_protection_stop(dtr_recorder):
    async with running_emulator() as emu:
        emu.set_health(P.HealthStatus.ERROR, 0x0102)

        def session():
            lidar = rplidar.RPLidar(emu.path, baudrate=256000, timeout=1)
            try:
                return lidar.get_health()
            finally:
                lidar.disconnect()

        status, code = await asyncio.wait_for(asyncio.to_thread(session), 10)
        assert status == "Error"
        # the device sends the code little-endian; rplidar 0.9.2 reads it big-endian (§18.11)
        assert code == 0x0201
