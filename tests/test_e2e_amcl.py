"""AMCL's recovery criteria (issue 5) through the whole simulated robot, not on synthetic data:
LiDAR emulator -> pty -> RPLIDAR driver -> scan matcher (virtual odometry) -> AMCL, the motors
driven by ``cmd/vel/safe`` -> i2c_writer -> simulated I2C -> MCU emulator -> physics. The planner
and the controller are left out so the test alone commands the wheels: a turn in place at a pose
whose footprint clears every obstacle at every heading, so the robot keeps moving (and AMCL
keeps updating) without a path and without ever touching anything.

1. Kidnapped robot: localized at the start, the true robot is teleported by 2 m and 90 degrees
   while it turns; with recovery on (config defaults) the estimate is back within 0.2 m of the
   truth, and stays there, in under 10 s of driving (or, on a machine too loaded for that many
   updates, within RECOVER_UPDATES updates). Through the pipeline the scan matcher is
   kidnapped too: it loses track, its odometry fades to rest (few AMCL updates), and 2-3 s later
   it relocalizes in its own map of the room with an odometry jump that carries AMCL along. The
   control -- recovery off, and a scan matcher that cannot jump back -- shows AMCL stays lost.
2. Global localization: AMCL starts with a wrong prior; after the ``amcl/global_localization``
   query it has converged (error below 0.2 m, and staying there) within 20 filter updates.

Errors are taken against the truth at each ``amcl/pose`` stamp (the world's truth history,
interpolated); the truth is read only here, for the assertions.
"""

from __future__ import annotations

import asyncio
import contextlib
import math

import pytest

from amrd.config import load_config
from amrd.geometry import wrap_angle
from amrd.messages.types import Pose, VelocityCommand
from amrd.paths import resolve_data_path
from amrd.simulation import sim_daemon

from conftest import free_tcp_port

# the robot's services without planner and controller: the test drives the wheels
SERVICES = ["sim_world", "map_server", "lidar", "scan_matcher", "amcl", "uart_reader", "i2c_writer"]
# footprint clearance >= 0.45 m at every heading at both poses (RobotPhysics.contact), 2.01 m apart
KIDNAP_FROM = (0.5, 0.6, 0.0)
KIDNAP_TO_XY = (0.7, 2.6)
TURN_DC_PCT = 18.0  # wheel speed 0.22 m/s by the duty-cycle model, about 1.1 rad/s in place
# the turn rate the i2c_writer converts back into TURN_DC_PCT on both wheels (eq. 5.7, 5.9)
TURN_OMEGA_RADPS = 2.0 * (TURN_DC_PCT - 9.855) / 37.299 / 0.39
SEED = 1
RECOVERED_M = 0.2
STAY_UPDATES = 5  # "back" means within RECOVERED_M on this many consecutive updates, not a fly-by
# The waits count AMCL's updates, not only seconds: on a loaded machine the scan -> matcher -> AMCL
# chain delivers a fraction of its 15 Hz (1-2 Hz seen beside a full suite and other runs), and
# what the filter must do takes updates. The sim-time caps are far from the normal case.
AFTER_MIN_S = 12.0  # turning after the kidnapping: at least this long (about 170 updates normally) ...
RECOVER_UPDATES = 60  # ... and until this many updates more than it takes to be back (normally 2-10)
WAIT_MAX_S = 60.0  # sim seconds any one wait may take at most


def sim_config(port: int, start, prior):
    cfg = load_config(resolve_data_path("etc/sim.yaml"))
    cfg.services = list(SERVICES)
    cfg.bus.listen = [f"tcp/127.0.0.1:{port}"]
    cfg.logging.level = "warning"
    cfg.sim.seed = SEED
    cfg.amcl.seed = SEED
    cfg.sim.start.x_m, cfg.sim.start.y_m, cfg.sim.start.theta_rad = start
    ip = cfg.amcl.initial_pose
    ip.x_m, ip.y_m, ip.theta_rad = prior
    return cfg


class AmclRecorder:
    """Every ``amcl/pose`` with the truth at its stamp: (stamp, position error, heading error)."""

    def __init__(self, bus, world) -> None:
        self.world = world
        self.rows: list[tuple[float, float, float]] = []
        self.t_valid = -math.inf  # truth before this stamp is unknown (a teleport cleared it)
        self._sub = bus.subscribe("amcl/pose", Pose, maxsize=256)
        self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        async for p in self._sub:
            if p.stamp < self.t_valid:
                continue  # the scan was taken before the kidnapping; its truth is gone
            tx, ty, tth = self.world.pose_at(p.stamp)
            self.rows.append((p.stamp, math.hypot(p.x - tx, p.y - ty), abs(wrap_angle(p.theta - tth))))

    async def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._sub.close()


def converged_index(errors: list[float], limit: float, stay: int) -> int | None:
    """Index of the first update from which ``stay`` consecutive errors are below ``limit``."""
    for i in range(len(errors) - stay + 1):
        if all(e < limit for e in errors[i:i + stay]):
            return i
    return None


async def turn(bus, clock, seconds: float, until=None) -> None:
    """Turn in place (left) for ``seconds`` of sim time, or until ``until()`` is true; commands at
    20 Hz (the MCU stops the motors when commands stop)."""
    t_end = clock.now() + seconds
    while clock.now() < t_end and not (until is not None and until()):
        # the last stage's topic, on the daemon's own session (no arbiter or collision monitor runs here)
        bus.publish("cmd/vel/safe", VelocityCommand(stamp=clock.now(), v_mps=0.0, omega_radps=TURN_OMEGA_RADPS, source="teleop"))
        await clock.sleep(0.05)


async def run_in_sim(start, prior, scenario, config_hook=None):
    port = free_tcp_port()
    cfg = sim_config(port, start, prior)
    if config_hook is not None:
        config_hook(cfg)
    async with sim_daemon(cfg) as run:
        rec = AmclRecorder(run.bus, run.world)
        try:
            return await scenario(run.daemon, run.clock, run.world, rec)
        finally:
            await rec.close()


class OdomJumps:
    """Stamps of ``odom`` steps longer than ``min_step_m`` between consecutive messages: the scan
    matcher relocalizing itself in its own map after it lost track (the robot only turns in
    place, so its true step between two scans is a few millimetres)."""

    def __init__(self, bus, min_step_m: float = 0.3) -> None:
        self.min_step_m = min_step_m
        self.stamps: list[float] = []
        self._last = None
        self._sub = bus.subscribe("odom", Pose, maxsize=256)
        self._task = asyncio.ensure_future(self._run())

    async def _run(self) -> None:
        async for p in self._sub:
            if self._last is not None and math.hypot(p.x - self._last[0], p.y - self._last[1]) > self.min_step_m:
                self.stamps.append(p.stamp)
            self._last = (p.x, p.y)

    def first_after(self, t: float) -> float:
        return next((s for s in self.stamps if s >= t), math.inf)

    async def close(self) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._sub.close()


async def kidnap(recovery: bool, odometry_relocalizes: bool = True,
                 updates_after: int = RECOVER_UPDATES + STAY_UPDATES):
    """Localize while turning at KIDNAP_FROM, teleport the true robot by 2 m and 90 deg, keep
    turning for AFTER_MIN_S and ``updates_after`` updates (WAIT_MAX_S at most). Returns (jump m,
    AMCL rows after the kidnapping with times from it, time of the first odometry relocalization
    jump after it). ``odometry_relocalizes=False`` narrows the scan matcher's recovery search to a
    few centimetres and turns off its re-mapping from the best estimate (``slam.lost_remap_s =
    0``), so it cannot jump back to the truth."""

    async def scenario(daemon, clock, world, rec):
        bus = daemon.bus
        odom = OdomJumps(bus)
        try:
            # localized at the start: a few updates close to the truth while turning
            t0 = clock.now()
            await asyncio.wait_for(turn(bus, clock, WAIT_MAX_S, until=lambda: len(rec.rows) >= 10 and
                                        all(e < 0.05 for _, e, _ in rec.rows[-5:])), 2 * WAIT_MAX_S)
            before = [e for _, e, _ in rec.rows]
            assert len(before) >= 10 and max(before[-5:]) < 0.05, (
                f"not localized before the kidnapping: {len(before)} updates in {clock.now() - t0:.1f} s, last {before[-10:]}")
            x0, y0, th0 = world.state.pose
            target = (KIDNAP_TO_XY[0], KIDNAP_TO_XY[1], wrap_angle(th0 + math.pi / 2))
            world.teleport(target)
            t_kidnap = world.time
            rec.t_valid = t_kidnap
            n_before = len(rec.rows)
            jump = math.hypot(target[0] - x0, target[1] - y0)
            assert jump >= 1.95 and world.physics.contact(margin_m=0.5).clearance_m > 0.3
            await asyncio.wait_for(turn(bus, clock, WAIT_MAX_S, until=lambda: world.time - t_kidnap >= AFTER_MIN_S and
                                        len(rec.rows) - n_before >= updates_after), 2 * WAIT_MAX_S)
            assert world.physics.collision_events == 0
            after = [(t - t_kidnap, e, h) for t, e, h in rec.rows[n_before:] if t >= t_kidnap]
            return jump, after, odom.first_after(t_kidnap) - t_kidnap
        finally:
            await odom.close()

    def config_hook(cfg):
        if not recovery:
            cfg.amcl.recovery_alpha_slow = cfg.amcl.recovery_alpha_fast = 0.0
        if not odometry_relocalizes:
            s = cfg.slam
            s.recovery_window_m = s.recovery_max_window_m = 0.05
            s.recovery_window_rad = 0.05
            s.recovery_speed_mps = s.recovery_turn_radps = 0.0
            s.lost_remap_s = 0.0  # never resume mapping from an estimate (which may jump as well)

    return await run_in_sim(KIDNAP_FROM, KIDNAP_FROM, scenario, config_hook)


def _summary(after) -> str:
    errs = [e for _, e, _ in after]
    if not errs:
        return "no updates"
    return ", ".join(f"{t:.2f} s: {e:.2f} m" for t, e, _ in after[:: max(1, len(after) // 8)])


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_kidnapped_robot_is_found_again_within_10_s_of_driving():
    """Recovery on (config defaults): back within 0.2 m in under 10 s of driving, or, on a
    machine too loaded to deliver 10 s of updates, within RECOVER_UPDATES updates (AMCL detects
    the kidnapping in amcl.kidnapped_min_updates and relocalizes globally). The scan matcher loses
    track at the kidnapping too and, 2-3 s later, relocalizes in its own map of the room (an
    odometry jump that carries AMCL's particles along); meanwhile its odometry fades to rest, so
    AMCL gets few updates to draw recovery particles in. Whether AMCL is back before or only with
    that jump varies from run to run (0.1-3.7 s measured): printed, not asserted."""
    jump, after, t_odom_jump = await kidnap(recovery=True)
    errs = [e for _, e, _ in after]
    i = converged_index(errs, RECOVERED_M, STAY_UPDATES)
    t_rec = after[i][0] if i is not None else math.inf
    print(f"kidnapped by {jump:.2f} m and 90 deg, recovery on: back within {RECOVERED_M} m after {t_rec:.2f} s "
          f"of driving ({i} updates, {'before' if t_rec < t_odom_jump else 'after'} the scan matcher's odometry "
          f"relocalized, after {t_odom_jump:.2f} s); "
          f"{len(after)} updates; errors {_summary(after)}")
    assert len(after) >= 20, "AMCL stopped updating after the kidnapping"
    # on a loaded machine the scan matcher, lost at the kidnapping, may relocalize before AMCL's
    # first update after it (its odometry at rest meanwhile), and that jump carries AMCL along
    assert errs[0] > 1.0 or after[0][0] >= t_odom_jump, (
        f"the first update after the kidnapping ({after[0][0]:.2f} s after it, before the scan matcher's odometry "
        f"relocalized at {t_odom_jump:.2f} s) already knew the new pose: error {errs[0]:.2f} m")
    n_10s = sum(t < 10.0 for t, _, _ in after)
    assert i is not None and (t_rec < 10.0 or i <= RECOVER_UPDATES), (
        f"not back within {RECOVERED_M} m in 10 s ({n_10s} updates) nor in {RECOVER_UPDATES} updates: errors {errs}")


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_kidnapped_robot_without_recovery_stays_lost_while_the_odometry_does_not_relocalize():
    """The control of the test above: with alpha_slow = alpha_fast = 0 no random particles are
    drawn and, with the scan matcher unable to jump back to the truth, nothing carries AMCL
    there: it stays lost for the whole wait (AFTER_MIN_S at least)."""
    # its odometry at rest, a lost AMCL that believes itself localized hardly updates: 12 s it is
    jump, after, t_odom_jump = await kidnap(recovery=False, odometry_relocalizes=False, updates_after=0)
    errs = [e for _, e, _ in after]
    print(f"kidnapped by {jump:.2f} m and 90 deg, recovery off, no odometry relocalization: {len(errs)} updates, "
          f"smallest error {min(errs) if errs else math.nan:.2f} m; errors {_summary(after)}")
    assert t_odom_jump == math.inf, f"the scan matcher relocalized after {t_odom_jump:.2f} s although it could not search that far"
    assert len(errs) >= 3, "too few AMCL updates after the kidnapping to show anything"
    assert min(errs) > RECOVERED_M, "AMCL found the kidnapped robot without recovery particles"


@pytest.mark.slow
@pytest.mark.timeout(300)
async def test_global_localization_from_a_wrong_prior_converges_within_20_updates():
    start = (0.5, 0.6, 0.3)
    wrong_prior = (3.6, 2.0, math.pi)  # 3.4 m and 160 deg away

    async def scenario(daemon, clock, world, rec):
        bus = daemon.bus
        await asyncio.wait_for(turn(bus, clock, WAIT_MAX_S, until=lambda: len(rec.rows) >= 3), 2 * WAIT_MAX_S)
        assert min(e for _, e, _ in rec.rows) > 1.0, "the wrong prior was not wrong"
        reply = await bus.query("amcl/global_localization", {}, timeout=10.0)
        assert reply["ok"] is True, reply
        t_query = clock.now()
        n0 = len(rec.rows)
        await asyncio.wait_for(turn(bus, clock, WAIT_MAX_S, until=lambda: len(rec.rows) >= n0 + 30), 2 * WAIT_MAX_S)
        assert world.physics.collision_events == 0
        # the first poses after the reply may come from scans taken before it
        return [r for r in rec.rows[n0:] if r[0] >= t_query]

    after = await run_in_sim(start, wrong_prior, scenario)
    errs = [e for _, e, _ in after]
    i = converged_index(errs, RECOVERED_M, STAY_UPDATES)
    print(f"global localization: {len(after)} updates after the query; error below {RECOVERED_M} m "
          f"(for {STAY_UPDATES} updates) from update {None if i is None else i + 1}; first errors "
          f"{[round(e, 2) for e in errs[:25]]}")
    assert len(after) >= 25, f"too few filter updates after the query: {len(after)}"
    assert i is not None and i + 1 <= 20, f"no convergence within 20 updates: errors {errs}"
