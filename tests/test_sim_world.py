"""The simulated world: the LiDAR's scan source is the ray cast from the true laser pose,
interpolated in the truth history; prepare() points the daemon at the emulators."""

import math
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest

from amrd.clock import Clock
from amrd.config import config_from_dict
from amrd.geometry import compose
from amrd.maps.io import MapError
from amrd.sim.physics import integrate_arc
from amrd.sim.raycast import RayCaster
from amrd.sim.world import SimWorld, TruthHistory, resolve_data_path

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = Path(__file__).resolve().parents[1]
WORLD_EXTRA = re.compile(r"""extras\s*(\[|\.get\()\s*["']world""")
BEARINGS = np.linspace(-math.pi, math.pi, 720, endpoint=False)


class FixedDutyCycles:
    """Test double of the MCU's motor interface only (what the physics reads each step)."""

    def __init__(self, dc_right, dc_left):
        self.dc = (dc_right, dc_left)
        self.feedback = None

    def motor_command(self):
        return self.dc

    def set_wheel_feedback(self, wr, wl):
        self.feedback = (wr, wl)


def make_world(**sim):
    cfg = config_from_dict({"sim": {"physics": {"wheel_speed_noise_pct": 0.0}, **sim}})
    return cfg, SimWorld(cfg, Clock())


def test_scan_source_at_rest_is_the_ray_cast_from_the_laser_mount():
    cfg, world = make_world()
    rc = RayCaster(world.grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    mount = (cfg.robot.laser.x_m, cfg.robot.laser.y_m, cfg.robot.laser.theta_rad)
    assert mount == (0.10, 0.0, 0.0)
    for pose in [(0.0, 0.0, 0.0), (3.8, 2.8, 2.0), (0.5, 2.9, -1.2)]:
        world.teleport(pose)
        got = world.scan_source(BEARINGS, world.time)
        want = rc.scan(compose(pose, mount), BEARINGS, cfg.sim.lidar.range_max_m)
        np.testing.assert_array_equal(got, want)
        assert np.isfinite(got).all()  # a closed room: every beam hits a wall
        assert got.min() > 0.05
    # the bearing is in the laser frame: from the start, straight ahead is the right wall at x = 4.5
    world.teleport((0.0, 0.0, 0.0))
    ahead = world.scan_source(np.array([0.0]), world.time)[0]
    assert ahead == pytest.approx(4.5 - 0.10, abs=1e-9)


def test_scan_source_follows_the_robot_during_a_sweep():
    _cfg, world = make_world()
    world.mcu = FixedDutyCycles(35.0, 25.0)  # an arc to the left
    t0 = world.time
    for k in range(1, 101):
        world.advance_to(t0 + 0.01 * k)
    assert world.mcu.feedback is not None and world.mcu.feedback[0] > world.mcu.feedback[1] > 0
    hist = world.history.array()
    assert len(hist) == 1 + 200  # one sample per 5 ms step after the start sample
    assert hist[-1, 0] == pytest.approx(t0 + 1.0)
    rc = RayCaster(world.grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    mount = (0.10, 0.0, 0.0)
    # at a step time: exactly the recorded pose; between two steps: the linear interpolation
    i = 120
    t_mid = 0.5 * (hist[i, 0] + hist[i + 1, 0])
    exact = tuple(hist[i, 1:4])
    mid = tuple(0.5 * (hist[i, 1:4] + hist[i + 1, 1:4]))
    assert world.pose_at(hist[i, 0]) == pytest.approx(exact, abs=1e-12)
    assert world.pose_at(t_mid) == pytest.approx(mid, abs=1e-6)  # stamps near 1.7e9 s: 0.24 us ulp
    np.testing.assert_array_equal(world.scan_source(BEARINGS, t_mid), rc.scan(compose(world.pose_at(t_mid), mount), BEARINGS, 25.0))
    np.testing.assert_allclose(world.scan_source(BEARINGS, t_mid), rc.scan(compose(mid, mount), BEARINGS, 25.0), atol=1e-4)
    # a revolution's samples at different times see different poses
    early, late = world.scan_source(BEARINGS, t0 + 0.2), world.scan_source(BEARINGS, t0 + 0.9)
    assert np.abs(early - late).max() > 0.05
    # ahead of the physics: extrapolated along the current arc, capped
    st = world.state
    ahead = world.pose_at(st.t + 0.05)
    assert ahead == pytest.approx(integrate_arc(st.x, st.y, st.theta, st.v, st.omega, 0.05), abs=1e-6)
    assert world.pose_at(st.t + 10.0) == pytest.approx(integrate_arc(st.x, st.y, st.theta, st.v, st.omega, 0.25), abs=1e-12)
    # before the history: the oldest sample
    assert world.pose_at(t0 - 5.0) == pytest.approx((0.0, 0.0, 0.0))
    assert world.summary()["distance_m"] == pytest.approx(world.history.path_length(), rel=1e-9)


def test_teleport_restarts_the_history_and_refuses_walls():
    _cfg, world = make_world()
    world.mcu = FixedDutyCycles(30.0, 30.0)
    world.advance_to(world.time + 0.5)
    before = world.time
    world.teleport((3.0, 3.0, math.pi / 2))
    assert world.teleports == 1 and len(world.history) == 1
    assert world.pose_at(before - 0.25) == pytest.approx((3.0, 3.0, math.pi / 2))
    assert world.state.v == 0.0
    with pytest.raises(ValueError, match="obstacle"):
        world.teleport((2.0, 1.5, 0.0))  # inside the central obstacle
    assert world.state.pose == pytest.approx((3.0, 3.0, math.pi / 2))


def test_driving_into_the_central_obstacle_is_stopped_and_counted():
    _cfg, world = make_world()
    world.teleport((0.7, 1.5, 0.0))  # facing the central obstacle's left face at x = 1.5
    world.mcu = FixedDutyCycles(30.0, 30.0)
    assert world.clearance() == pytest.approx(1.5 - 0.7 - 0.38, abs=1e-9)
    for _k in range(1, 301):
        world.advance_to(world.time + 0.01)
    assert world.physics.collision_events == 1
    assert world.state.x + 0.38 <= 1.5 and world.clearance() < 0.01
    assert world.history.array()[:, 6].any()
    truth = world.truth()
    assert truth.collision and truth.x == world.state.x


def test_truth_history_growth_trimming_and_order():
    h = TruthHistory(max_samples=10_000)
    for k in range(25_000):
        h.append(k * 0.01, k * 0.001, 0.0, 0.0, 0.0, 0.0, False)
    assert len(h) <= 10_000 and h.dropped == 25_000 - len(h)
    arr = h.array()
    assert arr[-1, 0] == pytest.approx(249.99) and np.all(np.diff(arr[:, 0]) > 0)
    assert h.pose_at(249.985) == pytest.approx((24.9985, 0.0, 0.0))
    assert h.pose_at(300.0) is None
    with pytest.raises(ValueError, match="time order"):
        h.append(1.0, 0, 0, 0, 0, 0, False)
    # theta is interpolated the short way across +-pi
    h2 = TruthHistory(max_samples=16)
    h2.append(0.0, 0, 0, math.pi - 0.1, 0, 0, False)
    h2.append(1.0, 0, 0, -math.pi + 0.1, 0, 0, False)
    assert abs(abs(h2.pose_at(0.5)[2]) - math.pi) < 1e-12
    with pytest.raises(ValueError, match="at least 16"):
        TruthHistory(3)


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="'sim' section"):
        SimWorld(config_from_dict({}), Clock())
    with pytest.raises(MapError, match="no_such_map"):
        make_world(map_file="etc/maps/no_such_map.yaml")
    with pytest.raises(ValueError, match="obstacle cell"):
        make_world(start={"x_m": 2.0, "y_m": 1.5, "theta_rad": 0.0})


def test_resolve_data_path_finds_repo_files_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert Path(resolve_data_path("etc/maps/seed_room.yaml")).resolve() == (REPO / "etc/maps/seed_room.yaml").resolve()
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc/mine.yaml").write_text("x")
    assert resolve_data_path("etc/mine.yaml") == "etc/mine.yaml"  # the working directory wins
    assert resolve_data_path("/abs/path.yaml") == "/abs/path.yaml"


def test_prepare_points_the_daemon_config_at_the_emulators():
    cfg, world = make_world()
    try:
        assert cfg.mcu.i2c.backend == "smbus2"
        extras = world.prepare(cfg)
        assert extras == {"world": world, "i2c_bus": world.i2c_bus}
        assert cfg.mcu.i2c.backend == "sim"
        assert cfg.lidar.port == world.lidar.path and cfg.mcu.uart.port == world.mcu.uart_path
        for p in (cfg.lidar.port, cfg.mcu.uart.port):
            assert stat.S_ISCHR(os.stat(p).st_mode)  # the link resolves to a pty slave
        assert cfg.lidar.port != cfg.mcu.uart.port
        pty_dir = os.path.dirname(cfg.lidar.port)
    finally:
        world.close()
    assert not os.path.exists(pty_dir)


def test_no_navigation_service_reads_the_ground_truth():
    """sim/truth is for evaluation only: nothing under amrd/services but sim_world may touch it,
    nor may any navigation code import the world."""
    offenders = []
    for path in (REPO / "amrd/services").glob("*.py"):
        if path.name == "sim_world.py":
            continue
        text = path.read_text()
        if "sim/truth" in text or "SimTruth" in text or "sim.world" in text or WORLD_EXTRA.search(text):
            offenders.append(path.name)
    for sub in ("slam", "amcl", "planning", "control"):
        for path in (REPO / "amrd" / sub).glob("**/*.py"):
            text = path.read_text()
            if "sim/truth" in text or "SimTruth" in text or "sim.world" in text:
                offenders.append(str(path.relative_to(REPO)))
    assert offenders == []


def test_a_stalled_process_drives_on_only_until_the_mcu_watchdog():
    """This process stalled (a loaded machine: the daemon, its collision monitor and the MCU
    emulator did not run for 3 s): the real MCU is a processor of its own, so its DC watchdog
    stops the motors command_timeout_s after the last write; the world integrating the gap must
    not drive on for all of it at the last duty cycle."""
    from amrd.protocol.i2c_messages import I2CCodec
    from amrd.protocol.mcu_logic import McuLogic, McuParams

    class McuMotors:
        """The MCU emulator's motor interface (amrd.sim.mcu_emulator), on the real MCU program."""

        def __init__(self, logic):
            self.logic = logic

        def motor_command(self):
            return self.logic.motor_command()

        def motor_command_until(self):
            return self.logic.motor_command_until()

        def set_wheel_feedback(self, wr, wl):
            self.logic.set_wheel_feedback(wr, wl)

    cfg, world = make_world()
    codec = I2CCodec(cfg.mcu.i2c.encoding)
    world.teleport((0.0, 0.0, 0.0))
    logic = McuLogic(McuParams.from_config(cfg))
    world.mcu = McuMotors(logic)
    timeout_s = cfg.mcu.firmware.command_timeout_s
    t0 = world.time
    for k in range(3):  # confirmed writes (the outlier filter) at 0.1 s steps, a cycle after each
        for d in codec.duty_cycles(35.0, 35.0):
            logic.on_i2c(d, t0 + 0.1 * k)
        logic.step(t0 + 0.1 * k)
        world.advance_to(t0 + 0.1 * k)
    assert world.mcu.motor_command() == (35.0, 35.0)
    last_write = t0 + 0.2
    assert world.mcu.motor_command_until() == pytest.approx(last_write + timeout_s)
    x_before, v = world.state.x, world.state.v
    assert v > 0.1
    world.advance_to(last_write + 3.0)  # the gap, in one call: nothing else ran
    assert world.watchdog_gaps == 1
    # at most the watchdog's time at the speed it had (plus the motors' run-up), then rest
    assert world.state.x - x_before <= (timeout_s + 0.2) * (v + 0.2)
    assert world.state.x - x_before >= 0.5 * timeout_s * v
    assert abs(world.state.v) < 0.01
    logic.step(last_write + 3.0)  # the MCU's next cycle agrees: its watchdog stopped the motors
    assert world.mcu.motor_command() == (0.0, 0.0) and world.mcu.motor_command_until() == math.inf


def test_static_clearance_is_the_true_distance_down_a_hospital_corridor_not_a_cap():
    # the middle of a 2.6 m corridor: the footprint's true distance to the walls is about 1.07 m;
    # the figure measured only up to 0.5 m read exactly 0.5 on every hospital drive
    cfg, world = make_world(map_file="etc/maps/hospital_floor.yaml", start={"x_m": 30.0, "y_m": 18.0, "theta_rad": 0.0})
    true = world.physics.contact(margin_m=5.0).clearance_m
    assert 1.0 < true < cfg.sim.physics.clearance_margin_m
    assert world.clearance() == pytest.approx(true, abs=1e-9)
    assert world.summary()["min_clearance_static_m"] == pytest.approx(true, abs=1e-9)
