"""AMCL end to end on synthetic drives: tracking accuracy and covariance consistency on the seed's
test route, global localization (seed room and hospital floor), kidnapped robot, map changes.

Truth: a unicycle following waypoints at 10 Hz; odometry: the true increments with a 2 % scale
error, 1 deg/m heading drift and per-step noise (the scan matcher as virtual odometry); scans:
exact ray casting in the true map with RPLIDAR A3 range noise (1 / 2 / 2.5 %) and 5 % dropouts.
All seeds fixed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from amrd.amcl import Amcl, LikelihoodField, warm_up
from amrd.amcl import kernels as K
from amrd.config.amcl import AmclConfig
from amrd.experiment.metrics import inside_ellipses
from amrd.geometry import compose, inverse
from amrd.maps import distance as D
from amrd.maps import load_map
from amrd.maps.grid import OccupancyGrid
from amrd.sim.raycast import RayCaster
from amrd.sim.synthetic import (
    DriftingOdometry,
    NoisyLidar,
    drive_route,
    pose_errors,
)

from conftest import SIM_OBSTACLE_THRESHOLD

MAPS = Path(__file__).resolve().parents[1] / "etc" / "maps"
MOUNT = (0.10, 0.0, 0.0)  # config.robot.laser default
SEED_ROUTE = [(1.0, 0.3), (3.3, 0.4), (3.8, 1.4), (3.8, 2.8)]  # start (0, 0) -> below the obstacle -> goal


@pytest.fixture(scope="module")
def room() -> OccupancyGrid:
    return load_map(MAPS / "seed_room.yaml").grid


@pytest.fixture(scope="module")
def hospital() -> OccupancyGrid:
    return load_map(MAPS / "hospital_floor.yaml").grid


class Drive:
    """Feeds a truth trajectory to the localizer through drifting odometry and a noisy LiDAR."""

    def __init__(self, amcl: Amcl, grid: OccupancyGrid, seed: int, beams: int = 720) -> None:
        rng = np.random.default_rng(seed)
        self.amcl = amcl
        self.odo = DriftingOdometry(rng)
        self.lidar = NoisyLidar(RayCaster(grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD), rng, beams=beams, mount=MOUNT)
        self.rows: list[tuple[int, np.ndarray, object]] = []
        self.steps = 0

    def run(self, truth: np.ndarray, *, kidnapped: bool = False) -> list[tuple[int, np.ndarray, object]]:
        """Drive the trajectory; ``kidnapped``: its first pose is a teleport the odometry misses."""
        out = []
        for k in range(len(truth)):
            if k > 0:
                self.odo.step(tuple(truth[k - 1]), tuple(truth[k]))
            ranges, bearings = self.lidar.scan(tuple(truth[k]))
            res = self.amcl.update(self.odo.pose, ranges, bearings)
            self.steps += 1
            if res is not None:
                out.append((k, truth[k], res))
        self.rows += out
        return out


def _summary(rows):
    est = np.array([r.pose for _, _, r in rows])
    tru = np.array([t for _, t, _ in rows])
    pos, head = pose_errors(est, tru)
    inside = inside_ellipses(tru[:, :2] - est[:, :2], np.array([r.covariance[:2, :2] for _, _, r in rows]))
    return pos, head, inside


@pytest.mark.parametrize("seed,beams,noise", [(11, 720, 1.0), (12, 360, 1.0), (13, 1000, 1.5)])
def test_tracking_the_seed_route_is_accurate_and_consistent(room, seed, beams, noise):
    cfg = AmclConfig(seed=seed)
    amcl = Amcl(cfg, MOUNT, seed=seed)
    amcl.set_map(room)  # seed default: start at the map origin, sigma 0.25 m / 0.2 rad
    drive = Drive(amcl, room, seed, beams)
    drive.lidar.noise_scale = noise
    truth = drive_route(SEED_ROUTE, (0.0, 0.0, 0.0))
    rows = drive.run(truth)
    pos, head, inside = _summary(rows)
    n = np.array([r.particles for _, _, r in rows])
    print(f"\nseed route, {beams} beams, noise x{noise}: {len(rows)} updates of {len(truth)} scans, "
          f"mean position error {100 * pos.mean():.2f} cm (max {100 * pos.max():.2f}), mean heading error "
          f"{math.degrees(head.mean()):.3f} deg, truth inside the 95 % ellipse {100 * inside.mean():.1f} %, "
          f"particles {n.min()}..{n.max()}")
    assert len(rows) > 0.9 * len(truth)  # update_min_d 1 cm: nearly every scan updates
    assert np.hypot(*(truth[-1][:2] - np.array([3.8, 2.8]))) < 0.06  # the route reached the seed's goal
    assert pos.mean() <= 0.03
    assert math.degrees(head.mean()) <= 1.0
    assert inside.mean() >= 0.90
    assert np.all((n >= cfg.min_particles) & (n <= cfg.max_particles))  # KLD bounds
    assert rows[-1][2].localized


def test_global_localization_in_the_seed_room(room):
    cfg = AmclConfig(global_localization_at_start=True, seed=21)
    amcl = Amcl(cfg, MOUNT, seed=21)
    amcl.set_map(room)
    n0 = amcl.pf.n
    assert n0 == max(cfg.max_particles, round(cfg.global_localization_particles_per_m2 * amcl.field.n_free * 0.05 ** 2))
    drive = Drive(amcl, room, 21)
    truth = drive_route(SEED_ROUTE, (0.0, 0.0, 0.0))
    rows = drive.run(truth[:60])
    pos, _, _ = _summary(rows)
    converged = next(i + 1 for i in range(len(pos)) if np.all(pos[i:] < 0.2))
    print(f"\nseed room global localization: error < 0.2 m from update {converged} on; "
          f"error after 60 updates {100 * pos[-1]:.1f} cm; first update {1e3 * rows[0][2].duration_s:.0f} ms "
          f"with {n0} particles")
    assert not rows[0][2].localized  # one scan of a uniform cloud is not a localization
    assert converged <= 20
    assert pos[-1] < 0.05 and rows[-1][2].localized
    assert all(cfg.min_particles <= r.particles <= cfg.max_particles for _, _, r in rows)


def test_global_localization_on_the_hospital_floor(hospital):
    """Start (49.0, 50.0, 0.5): in the lobby where the two middle corridors cross, off its centre,
    so the four pillars and the four corridors with their irregular doors are all in view, then
    drive north-east out of the lobby. (18 of 18 seeds converged within 4 updates when this
    start was chosen; the lobby's exact centre is 90-degree symmetric, and several rooms have
    a near-twin 40 m away -- from inside one of those no LiDAR filter can tell them apart.)"""
    start = (49.0, 50.0, 0.5)
    cfg = AmclConfig(global_localization_at_start=True, seed=31)
    amcl = Amcl(cfg, MOUNT, seed=31)
    amcl.set_map(hospital)
    assert amcl.pf.dense and amcl.pf.n == amcl.pf.global_particle_count()
    drive = Drive(amcl, hospital, 31)
    truth = drive_route([(53.5, 52.0), (58.0, 52.0)], start)
    rows = drive.run(truth[:80])
    pos, _, _ = _summary(rows)
    converged = next((i + 1 for i in range(len(pos)) if np.all(pos[i:] < 0.2)), None)
    print(f"\nhospital global localization from {start}: {amcl.field.n_free} free cells, error < 0.2 m from "
          f"update {converged} on, error after {len(rows)} updates {100 * pos[-1]:.1f} cm")
    assert converged is not None and converged <= 60
    assert pos[-1] < 0.1 and rows[-1][2].localized
    assert not amcl.pf.dense and amcl.pf.capacity == cfg.max_particles  # the dense spread's memory is gone


@pytest.mark.parametrize("recovery", [True, False])
def test_kidnapped_robot_recovers_only_with_recovery_on(room, recovery):
    kw = {} if recovery else {"recovery_alpha_slow": 0.0, "recovery_alpha_fast": 0.0}
    cfg = AmclConfig(seed=41, **kw)
    amcl = Amcl(cfg, MOUNT, seed=41)
    amcl.set_map(room)
    drive = Drive(amcl, room, 41)
    before = drive.run(drive_route([(1.0, 0.0), (1.0, 0.6)], (0.0, 0.0, 0.0)))
    assert _summary(before)[0][-1] < 0.05
    last = before[-1][1]
    # teleport by 2 m and 90 deg; the odometry does not see it
    kidnap = (last[0] + 2.0, last[1], last[2] + math.pi / 2)
    assert amcl.field.is_free(kidnap[0], kidnap[1])
    after = drive.run(drive_route([(3.8, 1.0), (3.8, 2.8), (2.0, 3.0), (0.3, 3.0)], kidnap), kidnapped=True)
    pos, _, _ = _summary(after)
    t = np.array([k for k, _, _ in after]) / 10.0  # seconds of driving since the teleport
    assert pos[0] > 1.5  # the filter was really lost
    back = next((t[i] for i in range(len(pos)) if np.all(pos[i:] < 0.2)), None)
    print(f"\nkidnapped (recovery {'on' if recovery else 'off'}): back within 0.2 m after {back} s of "
          f"{t[-1]:.1f} s driving; max p_random {max(r.p_random for _, _, r in after):.3f}")
    if recovery:
        assert back is not None and back < 10.0
        assert max(r.particles for _, _, r in after) > cfg.min_particles  # KLD grew the set while lost
    else:
        assert back is None or back > 10.0


def _continued_odometry(amcl: Amcl, rng: np.random.Generator) -> DriftingOdometry:
    """The robot's odometry going on from where the filter last saw it (a drive after an earlier
    one, a kidnapping the odometry does not see): a fresh one at (0, 0, 0) would hand the filter
    an increment the robot never made (after 40 scans of turning, a 3 rad turn back)."""
    return DriftingOdometry(rng, pose=amcl.last_odom or (0.0, 0.0, 0.0))


def _turning_in_place(amcl: Amcl, room: OccupancyGrid, seed: int, start, scans: int, *, teleport_to=None):
    """Turn in place at ``start`` for ``scans`` scans at the e2e test's 1.1 rad/s and 15 Hz;
    ``teleport_to`` (x, y): the robot is carried there first, turned by 90 deg, unseen by the
    odometry. The odometry goes on from the filter's last one. Yields (truth, result) per update."""
    rng = np.random.default_rng(seed)
    odo = _continued_odometry(amcl, rng)
    lidar = NoisyLidar(RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD), rng, mount=MOUNT)
    truth = tuple(start)
    for k in range(scans):
        turned = (truth[0], truth[1], truth[2] + 1.12 / 15.0)
        odo.step(truth, turned)
        if k == 0 and amcl.last_odom is not None:
            # the filter's first increment is this scan's turn, nothing more (a kidnapping included)
            d = compose(inverse(amcl.last_odom), odo.pose)
            assert math.hypot(d[0], d[1]) < 0.05 and abs(d[2]) < 0.2, f"the odometry jumped by {d} between the drives"
        truth = turned if k or teleport_to is None else (teleport_to[0], teleport_to[1], turned[2] + math.pi / 2)
        res = amcl.update(odo.pose, *lidar.scan(truth))
        if res is not None:
            yield truth, res


@pytest.mark.parametrize("seed", [0, 6])
def test_a_kidnapped_robot_is_found_at_its_true_place_not_at_the_rooms_look_alike(room, seed):
    """Tracked at A, carried unseen to B and turned by 90 deg (the e2e test's kidnapping). The
    seed room is nearly symmetric under a half turn: the look-alike of B 3.4 m away fits B's scans
    only 0.08 nats a beam worse, and random injection that finds it first gives it the cloud;
    the true place, never sampled close enough, could not win it back (seed 0 ended there on the
    rule without kidnap detection, seed 6 under Nav2's heaviest cluster). The tracked pose's own
    fit (0.6-3.3 nats a beam below the long-term one) shows the kidnapping: the filter
    relocalizes globally and every place competes from an even start, so it ends at B."""
    a = (0.5, 0.6, 0.0)
    cfg = AmclConfig(seed=seed, initial_pose={"x_m": a[0], "y_m": a[1], "theta_rad": a[2]})
    amcl = Amcl(cfg, MOUNT, seed=seed)
    amcl.set_map(room)
    before = list(_turning_in_place(amcl, room, seed, a, 40))
    assert before[-1][1].localized and math.dist(before[-1][1].pose[:2], a[:2]) < 0.05
    after = list(_turning_in_place(amcl, room, seed + 100, before[-1][0], 150, teleport_to=(0.7, 2.6)))
    errors = [math.dist(r.pose[:2], t[:2]) for t, r in after]
    jumps = [(i, r.jump) for i, (_, r) in enumerate(after) if r.jump]
    back = next((i for i in range(len(errors) - 4) if max(errors[i:i + 5]) < 0.2), None)
    print(f"\nkidnapped A -> B, seed {seed}: relocalized {amcl.relocalizations}x, back within 0.2 m at update {back}; "
          f"jumps {jumps[:12]}; errors {[round(e, 2) for e in errors[:30]]}")
    assert errors[0] > 1.5  # really lost
    assert amcl.relocalizations >= 1, f"the lost tracked pose was never relocalized: jumps {jumps}"
    first = next(i for i, j in jumps if j == "relocalized")
    assert first < cfg.kidnapped_min_updates + 5, f"relocalized only at update {first}: jumps {jumps}"
    assert back is not None and back < 40, f"not back at B: errors {errors}"
    assert max(errors[back:]) < 0.2 and after[-1][1].localized, f"left B again: errors {errors[back:]}"


def _people_round(centre, count: int, dist_m: float, radius_m: float = 0.25) -> np.ndarray:
    """``count`` people (discs, ``amrd.sim.obstacles`` shape rows) standing evenly round ``centre``
    with their centres ``dist_m`` from it."""
    a = 2.0 * math.pi * np.arange(count) / count + 0.3
    rows = np.zeros((count, 6))
    rows[:, 1], rows[:, 2], rows[:, 4] = centre[0] + dist_m * np.cos(a), centre[1] + dist_m * np.sin(a), radius_m
    return rows


def _turning_among(amcl: Amcl, room: OccupancyGrid, seed: int, start, scans: int, people: np.ndarray, *,
                   teleport_to=None):
    """``_turning_in_place`` with ``people`` (shape rows) standing in the LiDAR's view; with
    ``teleport_to`` the robot is carried there first (turned by 90 deg, unseen by the odometry)
    and the people stand there. The odometry goes on from the filter's last one. Yields (truth,
    result, share of the readings on a person)."""
    rng = np.random.default_rng(seed)
    odo = _continued_odometry(amcl, rng)
    caster = RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bearings = -math.pi + (np.arange(720) + 0.5) * (2.0 * math.pi / 720)
    truth = tuple(start)
    for k in range(scans):
        turned = (truth[0], truth[1], truth[2] + 1.12 / 15.0)
        odo.step(truth, turned)
        truth = turned if k or teleport_to is None else (teleport_to[0], teleport_to[1], turned[2] + math.pi / 2)
        lp = compose(truth, MOUNT)
        walls = caster.scan(lp, bearings)
        r = caster.scan(lp, bearings, shapes=people)
        on_person = float(np.mean(r < walls - 1e-9))
        r = r * (1.0 + 0.01 * rng.standard_normal(r.shape))
        ok = np.isfinite(r) & (r >= 0.2) & (r < 25.0) & (rng.random(r.shape) >= 0.05)
        res = amcl.update(odo.pose, r[ok].astype(np.float32), bearings[ok].astype(np.float32))
        if res is not None:
            yield truth, res, on_person


def test_a_crowd_round_the_robot_is_no_kidnapping(room):
    """Localized at A, then five people stand round the robot as it turns in place (0.6 m from
    its centre: about 70 % of the readings on them, more than laser_short_reading_max_fraction,
    so the rejection keeps them all). Every reading on a person falls 0.6-6 nats a beam below
    a wall's, and the tracked pose's fit over the whole scan lies far below ln w_slow: judged on
    it, the filter relocalized globally at the third update (as on the hospital floor under
    load). The readings that reach the walls, which no person can make, still fit the tracked
    pose: no kidnapping, the estimate stays."""
    a = (0.5, 0.6, 0.0)
    cfg = AmclConfig(seed=7, initial_pose={"x_m": a[0], "y_m": a[1], "theta_rad": a[2]})
    amcl = Amcl(cfg, MOUNT, seed=7)
    amcl.set_map(room)
    before = list(_turning_in_place(amcl, room, 7, a, 40))
    assert before[-1][1].localized and math.dist(before[-1][1].pose[:2], a[:2]) < 0.05
    crowd = _people_round(a, 5, 0.6)
    after = list(_turning_among(amcl, room, 107, before[-1][0], 150, crowd))
    errors = [math.dist(r.pose[:2], t[:2]) for t, r, _ in after]
    shares = [s for _, _, s in after]
    jumps = [(i, r.jump) for i, (_, r, _) in enumerate(after) if r.jump]
    print(f"\na crowd round the robot: readings on people {min(shares):.0%}-{max(shares):.0%}, relocalized "
          f"{amcl.relocalizations}x, jumps {jumps[:8]}, max error {max(errors):.3f} m, last {errors[-1]:.3f} m")
    assert min(shares) > cfg.laser_short_reading_max_fraction  # the rejection keeps every reading
    assert amcl.relocalizations == 0, f"the crowd was taken for a kidnapping: jumps {jumps}"
    assert max(errors) < 0.15, f"errors {[round(e, 2) for e in errors]}"


def test_a_crowd_round_the_robot_in_an_open_hall_is_no_kidnapping(hospital):
    """As above, in the hospital's lobby, where some bearings reach no wall within the laser's
    range: there the map predicts nothing, and a reading on a person 0.3 m away is as short of
    that as a reading can be. Taken as not short, those readings judged the tracked pose
    (6 nats a beam each below a wall's): its fit on the "unobstructed" readings fell to -1.04
    nats a beam against ln w_slow of -0.18, and the filter relocalized at the third update and
    ended 40-60 m off."""
    lobby = (50.66, 51.22, 0.45)
    cfg = AmclConfig(seed=9, initial_pose={"x_m": lobby[0], "y_m": lobby[1], "theta_rad": lobby[2]})
    amcl = Amcl(cfg, MOUNT, seed=9)
    amcl.set_map(hospital)
    before = list(_turning_in_place(amcl, hospital, 9, lobby, 40))
    assert before[-1][1].localized and math.dist(before[-1][1].pose[:2], lobby[:2]) < 0.05
    caster = RayCaster(hospital, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    open_bearings = np.isinf(caster.scan(compose(lobby, MOUNT), np.linspace(-math.pi, math.pi, 720, endpoint=False), 25.0))
    assert open_bearings.sum() > 20  # the case: bearings with no wall within range
    after = list(_turning_among(amcl, hospital, 109, before[-1][0], 60, _people_round(lobby, 5, 0.6)))
    errors = [math.dist(r.pose[:2], t[:2]) for t, r, _ in after]
    jumps = [(i, r.jump) for i, (_, r, _) in enumerate(after) if r.jump]
    print(f"\na crowd round the robot in the lobby: relocalized {amcl.relocalizations}x, jumps {jumps[:8]}, "
          f"max error {max(errors):.3f} m")
    assert min(s for _, _, s in after) > cfg.laser_short_reading_max_fraction
    assert amcl.relocalizations == 0, f"the crowd was taken for a kidnapping: jumps {jumps}"
    assert max(errors) < 0.15, f"errors {[round(e, 2) for e in errors]}"


def test_a_robot_kidnapped_into_a_crowd_is_still_relocalized(room):
    """Tracked at A, carried unseen to B (turned by 90 deg) where five people stand round it
    (about 70 % of the readings on them): the readings that pass them reach walls the tracked
    pose does not put there, so the kidnapping is still seen and the filter relocalizes."""
    a, b = (0.5, 0.6, 0.0), (0.7, 2.6)
    cfg = AmclConfig(seed=8, initial_pose={"x_m": a[0], "y_m": a[1], "theta_rad": a[2]})
    amcl = Amcl(cfg, MOUNT, seed=8)
    amcl.set_map(room)
    before = list(_turning_in_place(amcl, room, 8, a, 40))
    assert before[-1][1].localized
    after = list(_turning_among(amcl, room, 108, before[-1][0], 20, _people_round(b, 5, 0.6), teleport_to=b))
    jumps = [(i, r.jump) for i, (_, r, _) in enumerate(after) if r.jump]
    print(f"\nkidnapped into a crowd: relocalized {amcl.relocalizations}x, jumps {jumps[:8]}")
    assert math.dist(after[0][1].pose[:2], b) > 1.5  # really lost
    relocalized = [i for i, j in jumps if j == "relocalized"]
    assert relocalized and relocalized[0] < cfg.kidnapped_min_updates + 5, f"jumps {jumps}"


def test_a_map_change_rebuilds_the_field_and_keeps_tracking(room):
    amcl = Amcl(AmclConfig(seed=51), MOUNT, seed=51)
    amcl.set_map(room)
    first = amcl.field
    changed = room.data.copy()
    r, c = room.world_to_cell(0.8, 2.8)
    changed[int(r) - 4:int(r) + 4, int(c) - 4:int(c) + 4] = 100  # a new cabinet
    new_grid = OccupancyGrid(changed, room.resolution, room.origin)
    drive = Drive(amcl, room, 51)
    truth = drive_route(SEED_ROUTE, (0.0, 0.0, 0.0))
    drive.run(truth[:40])
    n_before = amcl.pf.n
    amcl.set_map(new_grid)
    assert amcl.field is not first and amcl.field.grid is new_grid
    assert amcl.field.distance[int(r), int(c)] > 0  # inside the new obstacle, to its surface
    assert first.distance[int(r), int(c)] > 0.5 > amcl.field.distance[int(r) + 6, int(c)]
    assert amcl.pf.n == n_before and amcl.force_update
    drive.lidar.caster = RayCaster(new_grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)  # the world changed too
    rows = drive.run(truth[40:120])
    pos, _, _ = _summary(rows)
    assert pos.mean() < 0.03


def test_warm_up_compiles_every_kernel_for_the_production_types(room):
    warm_up()
    kernels = [K.sample_motion, K.weigh_particles, K.kld_resample, K.cluster_estimate, D.tabulate_distances]
    before = [len(k.signatures) for k in kernels]
    assert all(b >= 1 for b in before)
    amcl = Amcl(AmclConfig(seed=61), MOUNT, seed=61)
    amcl.set_map(room)
    Drive(amcl, room, 61).run(drive_route(SEED_ROUTE, (0.0, 0.0, 0.0))[:20])
    amcl.global_localization()
    Drive(amcl, room, 62).run(drive_route(SEED_ROUTE, (0.0, 0.0, 0.0))[:5])
    assert [len(k.signatures) for k in kernels] == before  # nothing compiled after the warm-up


def test_field_of_a_map_without_free_space_refuses_global_localization():
    grid = OccupancyGrid(np.full((10, 10), 100, np.int8), 0.1)
    amcl = Amcl(AmclConfig(), MOUNT, seed=1)
    amcl.set_map(grid)
    assert LikelihoodField(grid).n_free == 0
    from amrd.amcl import AmclError

    with pytest.raises(AmclError, match="no free cell"):
        amcl.global_localization()


def _spinning_drive(room, deskew: bool, seed: int = 71):
    """Turn at 1.5 rad/s while creeping forward; each beam is cast from the pose at its own time
    (a clockwise 10 Hz sweep like the A3's), the odometry is sampled at the scan stamps."""
    from amrd.amcl import OdomBuffer

    rng = np.random.default_rng(seed)
    amcl = Amcl(AmclConfig(seed=seed, initial_pose={"x_m": 1.0, "y_m": 2.8, "theta_rad": 0.0}), MOUNT, seed=seed)
    amcl.set_map(room)
    caster = RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    n, period, omega, v = 720, 0.1, 1.5, 0.05
    bearings = -math.pi + (np.arange(n) + 0.5) * (2 * math.pi / n)
    offsets = (n - 1 - np.arange(n)) / n * period  # clockwise sweep: the last CCW bearing comes first

    def truth(t):
        return np.array([1.0 + v * t, 2.8 + 0.0 * t, np.mod(omega * t + np.pi, 2 * np.pi) - np.pi])

    odom = OdomBuffer()
    errors = []
    for k in range(60):
        t0 = k * period
        poses = np.array([truth(t0 + o) for o in offsets])
        lx = poses[:, 0] + MOUNT[0] * np.cos(poses[:, 2])
        ly = poses[:, 1] + MOUNT[0] * np.sin(poses[:, 2])
        r = caster.cast(lx, ly, bearings + poses[:, 2], 25.0) * (1.0 + 0.01 * rng.standard_normal(n))
        odom.add(t0, tuple(truth(t0)))
        rel = odom.relative_poses(t0, t0 + offsets) if deskew else None
        ok = np.isfinite(r)
        res = amcl.update(tuple(truth(t0)), r[ok], bearings[ok], None if rel is None else rel[ok])
        if res is not None and k >= 10:
            e_pos, e_th = pose_errors(np.array([res.pose]), truth(t0)[None, :])
            errors.append((e_pos[0], e_th[0]))
    return np.array(errors)


def test_deskewing_the_scan_while_turning(room):
    plain = _spinning_drive(room, deskew=False)
    fixed = _spinning_drive(room, deskew=True)
    print(f"\nturning at 1.5 rad/s: mean position / heading error without de-skew {100 * plain[:, 0].mean():.1f} cm / "
          f"{math.degrees(plain[:, 1].mean()):.2f} deg, with {100 * fixed[:, 0].mean():.1f} cm / "
          f"{math.degrees(fixed[:, 1].mean()):.2f} deg")
    assert fixed[:, 0].mean() < 0.03 and math.degrees(fixed[:, 1].mean()) < 1.0
    assert fixed[:, 1].mean() < 0.5 * plain[:, 1].mean()


def _tracking(grid: OccupancyGrid, cfg: AmclConfig, truth, std_xyt):
    """A filter on ``grid`` started at ``truth`` (``std_xyt``: the initial std devs) and its
    noisy LiDAR, after five forced updates from there (w_slow: the long-term fit of the
    tracked pose); each must be localized with no jump."""
    amcl = Amcl(cfg, MOUNT, seed=cfg.seed)
    amcl.set_map(grid)
    amcl.set_initial_pose(truth, np.diag(np.square(std_xyt)))
    lidar = NoisyLidar(RayCaster(grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD), np.random.default_rng(cfg.seed), mount=MOUNT)
    for _ in range(5):
        amcl.force_update = True
        first = amcl.update((0.0, 0.0, 0.0), *lidar.scan(truth))
        assert first is not None and first.localized and first.jump == "", first
    return amcl, lidar


def _twin_rooms() -> OccupancyGrid:
    """Two identical 4 m x 3 m rooms (same cabinet in the same corner), 6 m apart: a scan fits
    a pose in one exactly as well as the same pose in the other (a repetitive floor)."""
    res = 0.05
    data = np.full((80, 300), 100, np.int8)
    for x0 in (0.5, 10.5):
        c0, r0 = int(round(x0 / res)), int(round(0.5 / res))
        data[r0:r0 + 60, c0:c0 + 80] = 0  # 4 m x 3 m of floor inside the walls
        data[r0 + 40:r0 + 52, c0 + 10:c0 + 22] = 100  # a 0.6 m cabinet near one corner
    return OccupancyGrid(data, res)


def _twin_room_filter(far_share: float, robot_in_twin: bool):
    """A filter tracking the robot in the first twin room, then ``far_share`` of its particles
    moved to the same poses in the twin room 10 m away (what injected particles and resampling
    drift can do on a repetitive floor), equal weights; ``robot_in_twin``: the robot itself is
    now elsewhere in the twin room (carried there unseen, turned: the tracked pose no longer fits
    the scan), and the moved particles around it."""
    grid = _twin_rooms()
    truth = (2.0, 1.6, 0.3)
    cfg = AmclConfig(seed=71, recovery_alpha_slow=0.0, recovery_alpha_fast=0.0, global_jump_min_loss_per_beam=0.2)
    amcl, lidar = _tracking(grid, cfg, truth, (0.05, 0.05, 0.03))
    odom = (0.0, 0.0, 0.0)
    pf = amcl.pf
    n = pf.n
    k = int(round(far_share * n))
    pf.poses[:k, 0] += 10.0  # the same poses in the twin room
    if robot_in_twin:
        moved = (truth[0] + 10.6, truth[1] - 0.7, truth[2] + 1.2)
        pf.poses[:k] += np.asarray(moved) - np.asarray(truth) - np.array([10.0, 0.0, 0.0])
        truth = moved
    pf.weights[:n] = 1.0 / n
    return amcl, cfg, lidar, odom, truth


@pytest.mark.parametrize("far_share", [0.6, 0.97])
def test_a_look_alike_place_never_takes_the_estimate_from_a_tracked_pose_that_still_fits(far_share):
    """The heaviest cluster in the twin room, 10 m from the tracked pose, the robot where it is
    tracked and part of the cloud still there: the scan cannot tell the rooms apart, so however
    much of the weight the look-alike holds it is no evidence against the tracked pose. With 60 %
    the estimate stays at the tracked cluster (localized); with a clear majority the look-alike
    is dismissed and the cloud placed back at the tracked pose: the next updates track on, no jump."""
    amcl, cfg, lidar, odom, truth = _twin_room_filter(far_share, robot_in_twin=False)
    amcl.force_update = True
    res = amcl.update(odom, *lidar.scan(truth))
    assert res is not None and res.jump_m == pytest.approx(10.0, abs=0.3), res
    assert abs(res.pose[0] - truth[0]) < 0.1 and amcl.jumps_taken == 0, res
    assert res.tracked_loss < cfg.global_jump_min_loss_per_beam  # the tracked pose fits as well as ever
    if far_share < cfg.global_jump_min_weight:
        assert res.jump == "held" and res.localized and amcl.jumps_dismissed == 0
        return
    assert res.jump == "dismissed" and amcl.jumps_dismissed == 1 and res.localized, res
    assert np.all(np.abs(amcl.pf.poses[: amcl.pf.n, 0] - truth[0]) < 1.0)  # no particle left in the twin room
    for _ in range(3 * cfg.global_jump_min_updates):
        amcl.force_update = True
        r = amcl.update(odom, *lidar.scan(truth))
        assert r is not None and r.jump == "" and abs(r.pose[0] - truth[0]) < 0.1 and r.localized, r
    assert amcl.jumps_taken == 0


def test_with_no_particle_left_at_the_tracked_pose_the_far_cluster_is_taken_even_where_the_tracked_pose_fits():
    """Every particle in the twin room while the scan still fits the tracked pose (what a
    kidnapped robot in a room with look-alike walls shows now and then): the filter's evidence has
    all moved away, so the far cluster is taken at once and never dismissed (placing the cloud
    back would throw that evidence away and hold a kidnapped robot at the wrong pose)."""
    amcl, cfg, lidar, odom, truth = _twin_room_filter(1.0, robot_in_twin=False)
    amcl.force_update = True
    res = amcl.update(odom, *lidar.scan(truth))
    assert res is not None and res.jump_m == pytest.approx(10.0, abs=0.3), res
    assert res.tracked_loss < cfg.global_jump_min_loss_per_beam, res
    assert res.jump == "taken" and amcl.jumps_taken == 1 and amcl.jumps_dismissed == 0, res


@pytest.mark.parametrize("far_share", [0.97, 1.0])
def test_a_tracked_pose_that_no_longer_fits_gives_way_on_sustained_evidence(far_share):
    """The robot carried unseen into the twin room, where a clear majority of the particles is:
    the tracked pose's own likelihood collapses. With part of the cloud still at the tracked pose
    the far cluster is taken after global_jump_min_updates updates in a row, the pose untrusted
    meanwhile (its covariance spans both rooms); with no particle left there (a kidnapped robot)
    at once."""
    amcl, cfg, lidar, odom, truth = _twin_room_filter(far_share, robot_in_twin=True)
    amcl.force_update = True
    res = amcl.update(odom, *lidar.scan(truth))
    assert res is not None and res.tracked_loss > cfg.global_jump_min_loss_per_beam, res
    if far_share == 1.0:
        assert res.jump == "taken" and amcl.jumps_taken == 1 and amcl.jumps_held == 0, res
        assert abs(res.pose[0] - truth[0]) < 0.1
        return
    tracked_x = truth[0] - 10.6
    assert res.jump == "held" and abs(res.pose[0] - tracked_x) < 0.1 and not res.localized
    results = [res]
    while len(results) < 3 * cfg.global_jump_min_updates and results[-1].jump != "taken":
        amcl.force_update = True
        results.append(amcl.update(odom, *lidar.scan(truth)))
    jumps = [r.jump for r in results]
    # held while the tracked cluster lasts (the scan weighs it down: at most global_jump_min_updates
    # updates), then taken
    assert jumps[-1] == "taken" and set(jumps[:-1]) == {"held"}, jumps
    assert len(jumps) <= cfg.global_jump_min_updates, jumps
    for r in results[:-1]:
        # the spread is the two places' distance: the pose is not trusted
        assert abs(r.pose[0] - tracked_x) < 0.1 and not r.localized and 9.0 < math.sqrt(r.covariance[0, 0]) < 12.0, r
    assert math.hypot(results[-1].pose[0] - truth[0], results[-1].pose[1] - truth[1]) < 0.1 and amcl.jumps_taken == 1


def _corridor(length_m: float = 60.0) -> OccupancyGrid:
    """A featureless 2.6 m wide corridor ``length_m`` long (walls 0.2 m thick)."""
    res = 0.05
    cols = int(round(length_m / res)) + 8
    data = np.full((60, cols), 100, np.int8)
    data[4:56, 4:cols - 4] = 0
    return OccupancyGrid(data, res)


@pytest.mark.parametrize("heading_off_rad", [0.0, 0.05])
def test_a_split_along_a_featureless_corridor_is_no_evidence_for_a_jump(heading_off_rad):
    """The cloud split along a corridor whose ends its laser does not reach: most of the weight
    3.3 m ahead of the tracked pose, the tracked cluster's heading ``heading_off_rad`` off where the
    far cluster's is right. The scan says nothing about where along the corridor the robot is, so
    the far cluster is dismissed (the cloud placed back at the tracked pose), never held as a
    contender and later taken: its better fit is its heading's, which the tracked place has too."""
    grid = _corridor()
    truth = (27.0, 1.5, 0.0)
    cfg = AmclConfig(seed=93, recovery_alpha_slow=0.0, recovery_alpha_fast=0.0, laser_max_range_m=12.0)
    amcl, lidar = _tracking(grid, cfg, truth, (0.03, 0.03, 0.01))
    odom = (0.0, 0.0, 0.0)
    pf = amcl.pf
    n = pf.n
    k = int(round(0.95 * n))
    pf.poses[k:n, 2] += heading_off_rad  # the tracked cluster
    pf.poses[:k, 0] += 3.3  # the far one, its heading right
    pf.weights[:n] = 1.0 / n
    results = []
    for _ in range(2 * cfg.global_jump_min_updates):
        amcl.force_update = True
        r = amcl.update(odom, *lidar.scan(truth))
        assert r is not None
        results.append(r)
    first = results[0]
    assert first.jump_m == pytest.approx(3.3, abs=0.3) and first.jump == "dismissed", first
    assert first.tracked_loss < cfg.global_jump_degenerate_min_loss_per_beam, first
    assert amcl.jumps_taken == 0 and amcl.jumps_held == 0, [(r.jump, round(r.tracked_loss, 3)) for r in results]
    for r in results:
        assert abs(r.pose[0] - truth[0]) < 0.2, r


def _corridor_drive_with_odometry_covariance(use_covariance: bool):
    """6 m down the middle of a featureless 2.6 m x 60 m corridor (laser range 12 m: the ends
    out of reach, nothing along it to localize by), the odometry reading 10 % short along the corridor
    and saying so: its accumulated covariance grows along the heading as (0.12 x the distance)^2,
    across it stays 2 mm. Returns (error along x, std along x, std across y) at the end."""
    length_m, res = 60.0, 0.05
    cols = int(round(length_m / res)) + 8
    data = np.full((60, cols), 100, np.int8)
    data[4:56, 4:cols - 4] = 0
    grid = OccupancyGrid(data, res)
    cfg = AmclConfig(seed=92, update_while_not_localized=False, recovery_alpha_slow=0.0, recovery_alpha_fast=0.0,
                     laser_max_range_m=12.0, odom_use_covariance=use_covariance)
    amcl = Amcl(cfg, MOUNT, seed=92)
    amcl.set_map(grid)
    start = (0.5 * length_m - 3.0, 1.5, 0.0)
    amcl.set_initial_pose(start, np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2]))
    lidar = NoisyLidar(RayCaster(grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD), np.random.default_rng(92), mount=MOUNT)
    last, steps = None, int(6.0 / 0.5 * 15)
    for k in range(steps + 1):
        travelled = 0.5 * k / 15
        truth = (start[0] + travelled, start[1], 0.0)
        odom = (0.9 * travelled, 0.0, 0.0)
        cov = np.diag([(0.12 * travelled) ** 2, 0.002 ** 2 * k, 1e-8 * k])
        r = amcl.update(odom, *lidar.scan(truth), odom_cov=cov)
        last = r or last
    assert last is not None
    return last.pose[0] - (start[0] + 6.0), math.sqrt(last.covariance[0, 0]), math.sqrt(last.covariance[1, 1])


def test_the_odometrys_own_covariance_spreads_the_cloud_along_a_featureless_corridor():
    """Along a corridor that its scans do not constrain, a scan matcher's odometry holds the pose
    at the wheels' and says so in its covariance; AMCL's cloud then spreads along the corridor as
    that says (the truth in its 95 % ellipse), not as the alphas alone (a cloud sure of a pose
    0.6 m behind), and across the corridor the laser keeps it tight."""
    err_on, along_on, across_on = _corridor_drive_with_odometry_covariance(True)
    err_off, along_off, _ = _corridor_drive_with_odometry_covariance(False)
    print(f"\n6 m of featureless corridor, odometry 10 % short: with its covariance error {err_on:.2f} m, std along "
          f"{along_on:.2f} m, across {across_on:.3f} m; without error {err_off:.2f} m, std along {along_off:.2f} m")
    assert abs(err_off) > 2.45 * along_off  # the alphas alone: the truth far outside
    assert abs(err_on) < 2.45 * along_on  # the truth inside (95 %, 2 dof: 2.45 sigma along one axis)
    assert along_on < 2.0 * 0.12 * 6.0  # the spread is the odometry's, not more
    assert across_on < 0.1


@pytest.mark.parametrize("on", [True, False])
def test_a_stopped_robot_with_an_uncertain_pose_keeps_updating_until_localized(room, on):
    """The controller stops a robot whose pose is uncertain, so the odometry stops moving: with
    update_while_not_localized every scan still updates the filter and it localizes in place;
    without, the filter waits for motion that never comes."""
    cfg = AmclConfig(seed=81, update_while_not_localized=on)
    amcl = Amcl(cfg, MOUNT, seed=81)
    amcl.set_map(room)
    truth = (1.0, 0.6, 0.2)
    amcl.set_initial_pose((1.6, 0.9, 0.9), np.diag([0.8 ** 2, 0.8 ** 2, 1.0 ** 2]))
    lidar = NoisyLidar(RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD), np.random.default_rng(81), mount=MOUNT)
    odom = (0.0, 0.0, 0.0)
    first = amcl.update(odom, *lidar.scan(truth))  # the first scan always updates
    assert first is not None and not amcl.is_localized(first.covariance)
    results = [amcl.update(odom, *lidar.scan(truth)) for _ in range(30)]  # standing still
    done = [r for r in results if r is not None]
    if on:
        assert done and amcl.is_localized(done[-1].covariance)
        assert math.hypot(done[-1].pose[0] - truth[0], done[-1].pose[1] - truth[1]) < 0.1
        # once localized, standing still no longer updates (the scan says nothing new)
        assert results[-1] is None
    else:
        assert not done
