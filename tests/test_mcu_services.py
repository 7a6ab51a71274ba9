"""The MCU link end to end: i2c_writer -> simulated I2C bus -> MCU emulator -> real pty -> uart_reader.

Until ``amrd.bus`` is in, the services talk through ``FakeBus`` below (the same API as
docs/architecture.md, payloads really encoded and decoded); the zenoh test at the end runs once
the bus lands.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import math
import os
import tempfile

import pytest
import structlog

from amrd.bus import Bus
from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.control import controller
from amrd.drivers.i2c import SimulatedI2CBus
from amrd.messages.types import McuFeedback, Pose, TrackerTarget, VelocityCommand
from amrd.protocol.fixedpoint import I2C_SEED
from amrd.protocol.uart_frames import FRAME_IDS_BY_NAME
from amrd.service import HealthCounters, ServiceContext
from amrd.services.i2c_writer import I2CWriterService
from amrd.services.uart_reader import UartReaderService
from amrd.sim.mcu_emulator import McuEmulator

from conftest import free_tcp_port

TIME_SCALE = 4.0  # sim seconds per wall second: the whole link runs faster than real time


class FakeSub:
    def __init__(self, typ, maxsize):
        self.typ = typ
        self.q = collections.deque(maxlen=maxsize)
        self._latest = None
        self._event = asyncio.Event()
        self.closed = False
        self.errors = 0

    def _put(self, payload):
        msg = self.typ.decode(payload)
        self.q.append(msg)
        self._latest = msg
        self._event.set()

    def latest(self):
        return self._latest

    async def get(self, timeout=None):
        async def wait():
            while not self.q:
                self._event.clear()
                await self._event.wait()
            return self.q.popleft()

        return await asyncio.wait_for(wait(), timeout)

    def __aiter__(self):
        return self

    async def __anext__(self):
        if self.closed:
            raise StopAsyncIteration
        return await self.get()

    def close(self):
        self.closed = True


class FakeBus:
    def __init__(self):
        self.subs = collections.defaultdict(list)
        self.published = collections.defaultdict(list)

    def publish(self, topic, msg):
        payload = msg.encode()
        self.published[topic].append(msg)
        for s in self.subs[topic]:
            if not s.closed:
                s._put(payload)

    def subscribe(self, topic, typ, maxsize=2, local_only=False, remote_only=False):
        s = FakeSub(typ, maxsize)
        self.subs[topic].append(s)
        return s

    def close(self):
        pass


def make_config(**mcu):
    sim_mcu = mcu.pop("sim_mcu", {})
    # a loaded CI machine can stall the pose feeder for a while: only the frozen-pose test uses
    # a tight stale_pose_s
    m = {"i2c": {"backend": "sim"}, "control_mode": "computer", "writer": {"stale_pose_s": 3.0}}
    m.update(mcu)
    return config_from_dict({"mcu": m, "sim": {"seed": 3, "mcu": sim_mcu}})


def make_ctx(name, config, bus, clock, extras):
    return ServiceContext(name=name, config=config, bus=bus, clock=clock, log=structlog.get_logger(name), health=HealthCounters(), extras=extras)


@contextlib.asynccontextmanager
async def mcu_link(config, bus=None, link=None, with_writer=True, reader_config=None):
    """Emulator + reader (+ writer) running; on exit the writer stops first so its safe state is
    echoed by a still-running MCU and reader."""
    clock = Clock(TIME_SCALE)
    i2c = SimulatedI2CBus.from_sim_config(config.sim.mcu, config.sim.seed, clock.now)
    emu = McuEmulator(config, i2c, clock, link=link)
    bus = bus or FakeBus()
    extras = {"i2c_bus": i2c, "mcu_uart_port": emu.uart_path}
    reader = UartReaderService(make_ctx("uart_reader", reader_config or config, bus, clock, extras))
    writer = I2CWriterService(make_ctx("i2c_writer", config, bus, clock, extras)) if with_writer else None
    tasks = [asyncio.create_task(emu.run())]
    await reader.start()
    tasks.append(asyncio.create_task(reader.run()))
    if writer is not None:
        await writer.start()
        wtask = asyncio.create_task(writer.run())
    rig = type("Rig", (), dict(clock=clock, i2c=i2c, emu=emu, bus=bus, reader=reader, writer=writer, pose=None, safe=None))

    async def feed_pose():  # localization keeps publishing, as AMCL does
        while True:
            if rig.pose is not None:
                bus.publish("pose", Pose(stamp=clock.now(), frame_id="map", x=rig.pose[0], y=rig.pose[1], theta=rig.pose[2]))
            if rig.safe is not None:  # the collision monitor's output, as the chain sends it
                v, w, source = rig.safe
                bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=v, omega_radps=w, source=source))
            await clock.sleep(0.05)

    tasks.append(asyncio.create_task(feed_pose()))
    try:
        yield rig
    finally:
        crashed = [t for t in tasks + ([wtask] if writer is not None else []) if t.done() and not t.cancelled() and t.exception()]
        if writer is not None:
            wtask.cancel()
            await asyncio.gather(wtask, return_exceptions=True)
            await asyncio.wait_for(writer.stop(), 10)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await reader.stop()
        emu.close()
        if crashed:
            raise crashed[0].exception()


async def wait_for(cond, timeout=10.0, what="condition"):
    async def poll():
        while not cond():
            await asyncio.sleep(0.01)

    try:
        await asyncio.wait_for(poll(), timeout)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what() if callable(what) else what}") from None


def publish_pose(rig, x, y, th):
    rig.pose = (x, y, th)
    rig.bus.publish("pose", Pose(stamp=rig.clock.now(), frame_id="map", x=x, y=y, theta=th))


# --- uart_reader on a real pty ---------------------------------------------------------------


async def test_uart_reader_publishes_feedback_and_survives_unplug_replug():
    with tempfile.TemporaryDirectory() as d:
        link = os.path.join(d, "mcu-uart")
        config = make_config(uart={"port": link})
        async with mcu_link(config, link=link, with_writer=False) as rig:
            sub = rig.bus.subscribe("mcu/feedback", McuFeedback, maxsize=100)
            fb = await sub.get(timeout=5)
            assert fb.frames["enable"] == {"lrb": False, "prb": False}
            assert rig.reader.health.counters["connects"] == 1
            rig.emu.pty.unplug()
            await wait_for(lambda: rig.reader.health.counters["disconnects"] == 1, what="disconnect")
            assert rig.reader.health.degraded_reason
            # the link is gone while unplugged: the reader's reopening fails
            await wait_for(lambda: rig.reader.health.counters["open_failures"] >= 1,
                           what=lambda: f"a failed reopen while unplugged (counters {rig.reader.health.counters})")
            rig.emu.pty.replug()
            await wait_for(lambda: rig.reader.health.counters["connects"] == 2, what="reconnect")
            rig.emu.logic.lrb = 1
            while True:
                fb = await sub.get(timeout=5)
                if fb.frame("enable") is not None and fb.frames["enable"]["lrb"]:
                    break
            assert not rig.reader.health.degraded_reason
            assert set(rig.bus.published) == {"mcu/feedback"}  # one topic, every frame of a read in one message
            published = rig.bus.published["mcu/feedback"]
            # the emulator writes a whole round at once: a message is normally all 13 frames
            whole = [m for m in published if set(m.frames) == set(FRAME_IDS_BY_NAME)]
            assert len(whole) >= 0.8 * len(published), [sorted(m.frames) for m in published if m not in whole][:5]
            frames = sum(len(m.frames) for m in published)
            assert rig.reader.health.counters["frames"] == frames > 20


async def test_uart_reader_counts_corrupted_frames():
    config = make_config(uart={"checksum": True}, sim_mcu={"uart_corruption_prob": 0.02})
    async with mcu_link(config, with_writer=False) as rig:
        await wait_for(lambda: rig.reader.health.counters["frames"] > 300, what="frames")
        c = rig.reader.health.counters
        assert c["bad_frames"] > 0
        # with the checksum on, nothing wrong gets through: every published loc_x is the true 0.0,
        # and a round that lost frames to the corruption still carries the others
        published = rig.bus.published["mcu/feedback"]
        assert all(m.frames["loc_x"] == {"value": 0.0} for m in published if "loc_x" in m.frames)
        assert sum(len(m.frames) for m in published) == c["frames"]
        assert any(len(m.frames) < len(FRAME_IDS_BY_NAME) for m in published)


async def test_uart_reader_flags_a_checksum_mismatch():
    config = make_config()  # the MCU sends the seed's frames without checksum
    reader_config = make_config(uart={"checksum": True})
    async with mcu_link(config, with_writer=False, reader_config=reader_config) as rig:
        await wait_for(lambda: "no valid frame" in rig.reader.health.degraded_reason, 10, "misconfiguration flagged")
        assert "checksum" in rig.reader.health.degraded_reason


# --- i2c_writer + MCU emulator ----------------------------------------------------------------


async def test_writer_ramps_localization_acks_and_drives_in_computer_mode():
    config = make_config()
    async with mcu_link(config) as rig:
        emu, w = rig.emu, rig.writer
        publish_pose(rig, 3.0, -2.0, 2.5)
        await wait_for(lambda: emu.logic.loc == pytest.approx([3.0, -2.0, 2.5]), what="MCU locked on the pose")
        await wait_for(lambda: w.loc_state == "streaming", what="ramp done")
        assert w.health.counters["ramps"] == 1 and w.health.counters["ramp_steps"] == 2 * 7  # ceil(3.0 / 0.44) steps, each twice
        assert sum(emu.logic.counters.rejected.values()) == 0
        # the robot moves: the MCU follows
        publish_pose(rig, 3.05, -1.98, 2.6)
        await wait_for(lambda: emu.logic.loc == pytest.approx([3.05, -1.98, 2.6]), what="MCU follows")
        # a path point: sent, echoed, acked; PRB follows
        rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=4.25, y=-1.5, index=1, final=False))
        await wait_for(lambda: w.path_ack.state == "acked" and emu.logic.path == [4.25, -1.5], what="path ack")
        await wait_for(lambda: (emu.logic.lrb, emu.logic.prb) == (1, 1) and w.enable_ack.state == "acked", what="enable bits")
        # computer mode: (v, omega) from cmd/vel/safe reach the motors as duty cycles (at the
        # control rate: a step from 0 is applied when the next write confirms it)
        drive = VelocityCommand(stamp=rig.clock.now(), v_mps=0.3, omega_radps=-1.0)
        want = w.duty_cycles_for(drive)
        assert want[0] != want[1] and min(want) > 0
        rig.safe = (drive.v_mps, drive.omega_radps, "nav")
        await wait_for(lambda: emu.motor_command() == pytest.approx(want, abs=0.01), what="duty cycles")
        written = rig.bus.published["cmd/wheels"][-1]  # what was written, for monitoring
        assert (written.dc_right, written.dc_left, written.enabled) == (pytest.approx(want[0]), pytest.approx(want[1]), True)
        assert w.health.counters["given_up"] == 0
        # a stop is taken at once, though zero is a step larger than the outlier threshold
        rig.safe = None
        rig.bus.publish("cmd/vel/safe", VelocityCommand(stamp=rig.clock.now(), v_mps=0.0, omega_radps=0.0, enabled=False, reason="stop"))
        await wait_for(lambda: emu.logic.dc_applied == [0.0, 0.0], timeout=0.3, what="stop applied at once")
        # silence upstream: the writer's command timeout writes zero duty cycles
        rig.safe = (drive.v_mps, drive.omega_radps, "nav")
        await wait_for(lambda: emu.motor_command() == pytest.approx(want, abs=0.01), what="driving again")
        rig.safe = None
        t0 = rig.clock.now()
        await wait_for(lambda: emu.logic.dc_applied == [0.0, 0.0], what="command timeout")
        assert rig.clock.now() - t0 < config.mcu.writer.command_timeout_s + 0.3
        assert w.health.counters["command_timeouts"] >= 1
    # stop(): zero duty cycles and cleared enables, seen by the MCU
    assert emu.logic.dc_received == [0.0, 0.0]
    assert (emu.logic.lrb, emu.logic.prb) == (0, 0)
    assert w.health.counters["stop_sends"] >= 1


async def test_prb_drops_when_the_final_point_is_reached():
    config = make_config()
    async with mcu_link(config) as rig:
        publish_pose(rig, 1.0, 1.0, 0.0)
        rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=2.0, y=1.0, index=3, final=True))
        await wait_for(lambda: rig.emu.logic.prb == 1, what="PRB set")
        publish_pose(rig, 1.95, 1.0, 0.0)  # within goal_tolerance_m of the final point
        await wait_for(lambda: rig.emu.logic.prb == 0 and rig.emu.logic.lrb == 1, what="PRB cleared")


@pytest.mark.parametrize(
    "checksum, uart_corruption",
    [(True, 0.0), (False, 0.01)],
    ids=["uart-checksum", "seed-uart-1pct-corrupt"],
)
async def test_every_path_point_and_enable_bit_arrives_with_10_percent_i2c_corruption(capsys, checksum, uart_corruption):
    """Also with the seed's unchecked UART frames corrupted: a corrupted echo can fake an ack,
    the next true echo disagrees and re-arms the value."""
    config = make_config(sim_mcu={"i2c_corruption_prob": 0.10, "uart_corruption_prob": uart_corruption}, uart={"checksum": checksum})
    async with mcu_link(config) as rig:
        emu, w = rig.emu, rig.writer
        publish_pose(rig, 0.0, 0.0, 0.0)
        await wait_for(lambda: w.loc_state == "streaming", what="localization streaming")
        n_points = 16
        points = [(0.5 * k - 3.0, 2.0 - 0.37 * k) for k in range(n_points)]
        delivered = 0
        enable_changes = 0
        for k, (x, y) in enumerate(points):
            final = k % 2 == 1
            # odd points are final and at the robot: PRB must drop; even points set it again
            if final:
                publish_pose(rig, x, y, 0.0)
            rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=x, y=y, index=k, final=final))
            want = [I2C_SEED.quantize(x), I2C_SEED.quantize(y)]
            await wait_for(lambda: w.path_ack.state == "acked" and emu.logic.path == pytest.approx(want, abs=1e-9), 20, f"path point {k}")
            want_prb = 0 if final else 1
            await wait_for(lambda: w.enable_ack.state == "acked" and emu.logic.prb == want_prb and emu.logic.lrb == 1, 20, f"enable bits after point {k}")
            delivered += 1
            enable_changes += 1
        c = w.health.counters
        with capsys.disabled():  # the retries it took are part of the result: always shown
            print(
                f"\n10 % I2C byte corruption, UART checksum {'on' if checksum else 'off'}, UART corruption {uart_corruption:.0%}: {delivered} path points and {enable_changes} enable states delivered; "
                f"sent {c['sent']}, resent {c['resent']}, re-armed {c['rearmed']}, acked {c['acked']}, given up {c['given_up']}; "
                f"bus corrupted {rig.i2c.corrupted_writes} of {rig.i2c.writes} writes; MCU dropped {emu.logic.counters.decode_errors} undecodable writes"
            )
        assert delivered == n_points
        # A value is given up after max_retries resends without its echo: a budget in writes, not
        # seconds (at most one resend a writer tick, none while the loop stalls, each answered by
        # the emulator on the same loop), so only corruption spends it: 10 % of the bytes cost
        # 12-14 resends for ~42 values at load 8, against 50 allowed for each value.
        assert c["given_up"] == 0, dict(c)
        assert c["resent"] + c["rearmed"] > 0  # the corruption really cost retries
        assert rig.i2c.corrupted_writes > 50


async def test_writer_ignores_poses_and_targets_outside_the_map_frame():
    config = make_config()
    async with mcu_link(config) as rig:
        rig.bus.publish("pose", Pose(stamp=rig.clock.now(), frame_id="odom", x=0.3, y=0.0, theta=0.0))
        rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), frame_id="odom", x=1.0, y=0.0, index=0, final=False))
        await wait_for(lambda: rig.writer.health.counters["wrong_frame"] >= 2,
                       what=lambda: f"both messages counted (counters {rig.writer.health.counters})")
        assert rig.writer.health.counters["wrong_frame"] == 2
        assert rig.writer.loc_state == "waiting_pose" and rig.writer.path_ack.state == "idle"
        assert rig.emu.logic.counters.accepted == {"x": 0, "y": 0, "theta": 0}


async def test_lrb_drops_when_the_pose_freezes():
    config = make_config(writer={"stale_pose_s": 0.5})
    async with mcu_link(config) as rig:
        publish_pose(rig, 1.0, 1.0, 0.0)
        await wait_for(lambda: rig.emu.logic.lrb == 1, what="LRB set")
        rig.pose = None  # localization stops publishing
        await wait_for(lambda: rig.emu.logic.lrb == 0, what="LRB cleared on a frozen pose")
        publish_pose(rig, 1.0, 1.0, 0.0)
        await wait_for(lambda: rig.emu.logic.lrb == 1, what="LRB set again")


async def test_writer_locks_through_a_lagging_mcu():
    """The seed's MCU processed its I2C input seconds late; the writer still locks (echo matched
    against the poses it sent in the last echo_window_s) and its acks arrive late, not never."""
    config = make_config(sim_mcu={"cycle_lag_s": 1.0})
    async with mcu_link(config) as rig:
        publish_pose(rig, 1.2, 0.4, -1.0)
        rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=2.0, y=0.5, index=1, final=False))
        t0 = rig.clock.now()
        await wait_for(lambda: rig.writer.path_ack.state == "acked", 15, "path ack through the lag")
        assert rig.clock.now() - t0 >= 1.0
        await wait_for(lambda: rig.emu.logic.loc == pytest.approx([1.2, 0.4, -1.0]), 15, "lagged lock")
        assert rig.writer.health.counters["relocks"] == 0
        assert rig.writer.health.counters["resent"] > 0  # resends while the MCU had not caught up


async def test_writer_relocks_when_the_mcu_loses_the_pose():
    config = make_config()
    async with mcu_link(config) as rig:
        publish_pose(rig, 2.0, 2.0, 1.0)
        await wait_for(lambda: rig.emu.logic.loc == pytest.approx([2.0, 2.0, 1.0]), what="lock")
        rig.emu.logic.loc = [0.0, 0.0, 0.0]  # e.g. an MCU reset
        await wait_for(lambda: rig.writer.health.counters["relocks"] >= 1, what="relock detected")
        await wait_for(lambda: rig.emu.logic.loc == pytest.approx([2.0, 2.0, 1.0]), what="locked again")


async def test_writer_ramps_across_a_relocalization_jump():
    config = make_config()
    async with mcu_link(config) as rig:
        publish_pose(rig, 0.3, 0.0, 0.0)
        await wait_for(lambda: rig.writer.loc_state == "streaming", what="streaming")
        publish_pose(rig, 5.0, -3.0, math.pi - 0.01)
        await wait_for(lambda: rig.emu.logic.loc == pytest.approx([5.0, -3.0, 3.13]), what="jump followed")
        assert rig.writer.health.counters["ramps"] == 2
        assert sum(rig.emu.logic.counters.rejected.values()) == 0


# --- the same link over a real zenoh session ------------------------------------------------------


async def test_mcu_link_over_zenoh_loopback():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = config_from_dict(
        {
            "mcu": {"i2c": {"backend": "sim"}},
            "sim": {"seed": 3},
            "bus": {"listen": [endpoint], "multicast_scouting": False},
        }
    )
    daemon_bus = Bus(config)
    client = None
    try:
        client = Bus.client(endpoint)
        enable_sub = client.subscribe("mcu/feedback", McuFeedback, maxsize=50)
        async with mcu_link(config, bus=daemon_bus) as rig:
            emu, w = rig.emu, rig.writer

            async def drive():
                while True:
                    client.publish("pose", Pose(stamp=rig.clock.now(), frame_id="map", x=-1.5, y=2.25, theta=-2.0))
                    client.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=-1.0, y=3.0, index=0, final=False))
                    await asyncio.sleep(0.05)

            feeder = asyncio.create_task(drive())
            try:
                await wait_for(lambda: emu.logic.loc == pytest.approx([-1.5, 2.25, -2.0]) and (emu.logic.lrb, emu.logic.prb) == (1, 1), 20, "lock and enables over zenoh")
                while True:  # the uart_reader's feedback reaches a remote client
                    fb = await enable_sub.get(timeout=5)
                    if fb.frame("enable") == {"lrb": True, "prb": True}:
                        break
                assert w.path_ack.state == "acked"
            finally:
                feeder.cancel()
                await asyncio.gather(feeder, return_exceptions=True)
        assert (emu.logic.lrb, emu.logic.prb) == (0, 0)  # stop() cleared them
    finally:
        if client is not None:
            client.close()
        daemon_bus.close()


async def test_mcu_mode_the_emulated_mcu_runs_the_daemon_controller():
    config = make_config(control_mode="mcu")
    async with mcu_link(config) as rig:
        emu = rig.emu
        rig.safe = (0.2, 0.0, "nav")  # the collision monitor lets the nav command through
        publish_pose(rig, 0.5, -0.5, 0.2)
        rig.bus.publish("tracker/target", TrackerTarget(stamp=rig.clock.now(), x=1.5, y=0.5, index=0, final=True))
        await wait_for(lambda: emu.logic.motor_enable and emu.logic.path == [1.5, 0.5], what="MCU driving")
        await wait_for(lambda: emu.logic.loc == pytest.approx([0.5, -0.5, 0.2]), what="MCU pose")
        c, r = config.controller, config.robot
        v, w = controller.control_command((0.5, -0.5, 0.2), (1.5, 0.5), c.kv, c.kw, c.max_linear_speed_mps, c.max_angular_speed_radps)
        wr, wl = controller.wheel_speeds(v, w, r.wheel_radius_m, r.axle_length_m)
        want = controller.duty_cycles(wr, wl, r.wheel_radius_m, r.duty_cycle.m, r.duty_cycle.q, r.duty_cycle.dc_min_pct, r.duty_cycle.dc_max_pct)
        await wait_for(lambda: emu.motor_command() == pytest.approx(tuple(want)), what="the controller's duty cycles")
        # the collision monitor stops it: PRB drops and the MCU stops; clear again: it drives on
        rig.safe = None
        rig.bus.publish("cmd/vel/safe", VelocityCommand(stamp=rig.clock.now(), v_mps=0.0, omega_radps=0.0, enabled=False,
                                                        reason="collision monitor: stop zone"))
        await wait_for(lambda: emu.logic.prb == 0 and emu.motor_command() == (0.0, 0.0), what="PRB cleared by the stop")
        rig.safe = (0.2, 0.0, "nav")
        await wait_for(lambda: emu.logic.prb == 1 and emu.motor_command() == pytest.approx(tuple(want)), what="PRB set again")
        # silence from the collision monitor is a stop too
        rig.safe = None
        await wait_for(lambda: emu.logic.prb == 0, what="PRB cleared by silence")
        rig.safe = (0.2, 0.0, "nav")
        # the robot reaches the final point: PRB drops, the MCU stops the motors
        publish_pose(rig, 1.45, 0.48, 0.9)
        await wait_for(lambda: emu.motor_command() == (0.0, 0.0) and emu.logic.prb == 0, what="stopped at the goal")


async def test_writer_cancels_keyboard_motion_it_did_not_ask_for():
    """A corrupted write can land on data address 0x0A with legal bytes; the drive echo shows it
    and the writer stops it long before its second is over."""
    config = make_config(control_mode="mcu")
    async with mcu_link(config) as rig:
        publish_pose(rig, 0.0, 0.0, 0.0)
        await wait_for(lambda: rig.writer.loc_state == "streaming", what="streaming")
        rig.i2c.write(0x08, b"\x0a\x01\x00\x00")  # as if a localization write had been corrupted
        await wait_for(lambda: rig.emu.logic.counters.keyboard_unconfirmed == 1, what="unconfirmed keyboard write")
        assert not rig.emu.logic.keyboard_active()  # one corrupted write alone does not move the MCU
        # two in a row (the MCU's keyboard confirmation beaten): the writer's echo check catches it
        for _ in range(2):
            rig.i2c.write(0x08, b"\x0a\x01\x00\x00")
        t0 = rig.clock.now()
        await wait_for(
            lambda: rig.writer.health.counters["spurious_keyboard"] == 1 and rig.emu.logic.keyboard == (0, 0) and not rig.emu.logic.keyboard_active(),
            what="spurious motion seen and cancelled",
        )
        # cancelled, not expired: a command that ran out would leave (1, 0) with the timer over
        assert rig.clock.now() - t0 < 1.0
        assert rig.writer.health.counters["spurious_keyboard"] == 1
        # a real key press (teleop, in mcu mode the MCU's keyboard command) is not cancelled
        rig.safe = (0.0, 0.5, "teleop")
        await wait_for(lambda: rig.writer.keyboard_ack.state == "acked", what="keyboard ack")
        await asyncio.sleep(0.1)
        assert rig.emu.logic.keyboard_active() and rig.writer.health.counters["spurious_keyboard"] == 1
