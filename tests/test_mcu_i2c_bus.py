"""I2C bus backends: smbus2 (with the kernel device mocked, the only mock allowed) and the simulated
bus with seeded faults."""

import errno

import pytest
import smbus2

from amrd.config import config_from_dict
from amrd.drivers.i2c import I2CError, SimulatedI2CBus, SMBus2I2CBus, make_i2c_bus


class FakeSMBus:
    """Stands in for /dev/i2c-N: records every i2c_rdwr transaction."""

    instances: list["FakeSMBus"] = []

    def __init__(self, bus):
        self.bus = bus
        self.transactions = []
        self.closed = False
        self.fail_with = None
        FakeSMBus.instances.append(self)

    def i2c_rdwr(self, *msgs):
        if self.fail_with is not None:
            raise OSError(self.fail_with, "Remote I/O error")
        self.transactions.append([(m.addr, m.flags, bytes(m)) for m in msgs])

    def close(self):
        self.closed = True


@pytest.fixture
def fake_smbus(monkeypatch):
    FakeSMBus.instances.clear()
    monkeypatch.setattr(smbus2, "SMBus", FakeSMBus)
    return FakeSMBus


def test_smbus2_backend_writes_one_i2c_rdwr_transaction_per_message(fake_smbus):
    bus = SMBus2I2CBus(1)
    dev = fake_smbus.instances[0]
    assert dev.bus == 1 and bus.blocking
    bus.write(0x08, b"\x01\x01\x02\x32")
    bus.write(0x08, b"\x0b\x01\x01\x00")
    assert dev.transactions == [[(0x08, 0, b"\x01\x01\x02\x32")], [(0x08, 0, b"\x0b\x01\x01\x00")]]
    assert bus.writes == 2 and bus.bytes_written == 8
    bus.close()
    assert dev.closed
    with pytest.raises(I2CError, match="closed"):
        bus.write(0x08, b"\x01")


def test_smbus2_nack_becomes_i2c_error(fake_smbus):
    bus = SMBus2I2CBus(1)
    fake_smbus.instances[0].fail_with = errno.EREMOTEIO
    with pytest.raises(I2CError, match="0x08 failed"):
        bus.write(0x08, b"\x01\x01\x00\x00")
    assert bus.errors == 1


def test_write_argument_checks(fake_smbus):
    bus = SMBus2I2CBus(1)
    with pytest.raises(ValueError, match="address"):
        bus.write(0x80, b"\x01")
    with pytest.raises(ValueError, match="at least one byte"):
        bus.write(0x08, b"")


def test_make_i2c_bus_selects_backend(fake_smbus):
    cfg = config_from_dict({"mcu": {"i2c": {"backend": "smbus2", "bus": 7}}})
    bus = make_i2c_bus(cfg, {})
    assert isinstance(bus, SMBus2I2CBus) and fake_smbus.instances[-1].bus == 7
    sim_cfg = config_from_dict({"mcu": {"i2c": {"backend": "sim"}}})
    with pytest.raises(I2CError, match="no simulated bus"):
        make_i2c_bus(sim_cfg, {})
    sim = SimulatedI2CBus()
    assert make_i2c_bus(sim_cfg, {"i2c_bus": sim}) is sim


def test_smbus2_missing_device_is_a_clear_error():
    with pytest.raises(I2CError, match="/dev/i2c-250"):
        SMBus2I2CBus(250)


class Recorder:
    def __init__(self):
        self.got = []

    def on_i2c_write(self, data, arrival_time):
        self.got.append((data, arrival_time))


def test_simulated_bus_delivers_with_latency_and_nacks_unknown_address():
    t = [100.0]
    bus = SimulatedI2CBus(latency_s=0.25, clock=lambda: t[0])
    rec = Recorder()
    bus.attach(0x08, rec)
    bus.write(0x08, b"\x0b\x01\x00\x00")
    assert rec.got == [(b"\x0b\x01\x00\x00", 100.25)]
    with pytest.raises(I2CError, match="no target ACKs address 0x09"):
        bus.write(0x09, b"\x00")
    with pytest.raises(ValueError, match="already attached"):
        bus.attach(0x08, Recorder())


def test_simulated_bus_faults_are_seeded_and_near_their_rates():
    def run(seed):
        bus = SimulatedI2CBus(corruption_prob=0.1, drop_prob=0.05, seed=seed)
        rec = Recorder()
        bus.attach(0x08, rec)
        for _ in range(4000):
            bus.write(0x08, b"\x01\x01\x02\x03")
        return bus, rec

    bus, rec = run(42)
    bus2, rec2 = run(42)
    assert [d for d, _ in rec.got] == [d for d, _ in rec2.got]  # reproducible
    assert 0.04 < bus.dropped / 4000 < 0.06
    assert len(rec.got) == 4000 - bus.dropped
    changed = sum(a != b for d, _ in rec.got for a, b in zip(d, b"\x01\x01\x02\x03"))
    assert changed == bus.corrupted_bytes  # every corruption really changes the byte
    assert 0.09 < changed / (4 * len(rec.got)) < 0.11
    with pytest.raises(ValueError, match="corruption_prob"):
        SimulatedI2CBus(corruption_prob=1.5)
