"""The MCU emulator's own mechanics, driven cycle by cycle (no event loop): the lag queue, the
UART pacing and corruption, the physics interface."""

import os

import pytest

from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.drivers.i2c import SimulatedI2CBus
from amrd.protocol.i2c_messages import I2CCodec
from amrd.protocol.uart_frames import UartFrameDecoder
from amrd.sim.mcu_emulator import McuEmulator

C = I2CCodec()


def make(sim_mcu=None, uart=None, **kw):
    cfg = config_from_dict({"mcu": {"i2c": {"backend": "sim"}, "uart": uart or {}}, "sim": {"seed": 5, "mcu": sim_mcu or {}}})
    t = [0.0]
    bus = SimulatedI2CBus.from_sim_config(cfg.sim.mcu, cfg.sim.seed, lambda: t[0])
    emu = McuEmulator(cfg, bus, Clock(), **kw)
    return emu, bus, t


def read_slave(emu):
    fd = os.open(emu.pty.slave_name, os.O_RDONLY | os.O_NONBLOCK)
    try:
        chunks = []
        while True:
            try:
                b = os.read(fd, 65536)
            except BlockingIOError:
                break
            if not b:
                break
            chunks.append(b)
        return b"".join(chunks)
    finally:
        os.close(fd)


def test_cycle_lag_delays_processing_by_the_configured_time():
    emu, bus, t = make({"cycle_lag_s": 2.0, "i2c_latency_s": 0.1})
    try:
        t[0] = 10.0
        bus.write(0x08, C.encode_enable(1, 1))
        emu.cycle(12.05)
        assert (emu.logic.lrb, emu.logic.prb) == (0, 0) and emu.backlog == 1  # arrives at 10.1, due at 12.1
        emu.cycle(12.1)
        assert (emu.logic.lrb, emu.logic.prb) == (1, 1) and emu.backlog == 0
    finally:
        emu.close()


def test_motor_command_and_wheel_feedback_interface():
    emu, bus, t = make()
    try:
        for _ in range(2):  # a step from 0 to 40 % is applied once the next write confirms it
            for d in C.duty_cycles(-40.0, 40.0):
                bus.write(0x08, d)
        emu.cycle(0.0)
        assert emu.motor_command() == (-40.0, 40.0)
        emu.set_wheel_feedback(-7.5, 7.5)
        assert emu.logic.feedback_values(12) == {"omega_right": -7.5, "omega_left": 7.5}
        emu.cycle(1.0)  # no duty cycle for 1 s: the MCU watchdog stops the motors
        assert emu.motor_command() == (0.0, 0.0)
    finally:
        emu.close()


@pytest.mark.parametrize("baud", [115200, 9600])
def test_uart_output_is_paced_like_the_link(baud):
    emu, bus, t = make(uart={"baudrate": baud})
    try:
        emu._uart_last = 0.0
        for k in range(1, 51):  # one second of MCU cycles at 50 Hz feedback
            emu.cycle(k * 0.02)
        data = read_slave(emu)
        assert len(data) <= baud / 10.0 * 1.0 + 1  # never more than the link carries
        d = UartFrameDecoder()
        frames = d.feed(data)
        assert d.counters.bad == 0 and frames
        if baud == 9600:
            assert emu.counters["frames_skipped"] > 0  # 13 ids at 50 Hz do not fit in 960 B/s
        else:
            assert emu.counters["frames_skipped"] == 0 and len(frames) >= 49 * 13
    finally:
        emu.close()


def test_uart_corruption_is_seeded_and_counted():
    emu, bus, t = make({"uart_corruption_prob": 0.05})
    try:
        emu._uart_last = 0.0
        for k in range(1, 51):
            emu.cycle(k * 0.02)
        data = read_slave(emu)
        assert emu.counters["uart_bytes_corrupted"] > 0.02 * len(data)
        d = UartFrameDecoder()
        d.feed(data)
        assert d.counters.bad > 0 and d.counters.good > 0
    finally:
        emu.close()


def test_unknown_feedback_ids_refused():
    with pytest.raises(ValueError, match="unknown UART feedback ids"):
        make(feedback_ids=[1, 4])
