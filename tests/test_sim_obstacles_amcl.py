"""AMCL among people: the shipped five-people scenario walks round the robot's way through the seed
room and hides a sixth of the walls from the LiDAR. Without the short-reading rejection (and
the beam skipping, off by default) the people drag the estimate 14 cm off on average; with the
defaults it stays within a few centimetres, and without people it changes the pose by under 3 mm on average.

Truth: the unicycle drive of ``amrd.sim.synthetic`` up the left side and along the top (the
planned path to the seed's goal); odometry with its drift; scans ray cast in the true world WITH
the people (``RayCaster`` shapes at the scan's time), A3 noise, 5 % dropouts.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from amrd.amcl import Amcl
from amrd.config.amcl import AmclConfig
from amrd.geometry import compose
from amrd.maps import load_map
from amrd.paths import DATA_DIR
from amrd.sim.obstacles import ObstacleSet, load_scenario
from amrd.sim.raycast import RayCaster
from amrd.sim.synthetic import DriftingOdometry, drive_route, pose_errors

from conftest import SIM_OBSTACLE_THRESHOLD

MOUNT = (0.10, 0.0, 0.0)
ROUTE = [(0.5, 1.2), (1.0, 2.6), (2.5, 2.8), (3.8, 2.8)]
BEARINGS = -math.pi + (np.arange(720) + 0.5) * (2 * math.pi / 720)
RATE_HZ = 10.0
SETTLED = 10  # updates before the filter has converged from its prior


@pytest.fixture(scope="module")
def room():
    return load_map(DATA_DIR / "maps" / "seed_room.yaml").grid


def drive(room, obstacles: ObstacleSet, seed: int, jumps=None, **amcl):
    """AMCL along ROUTE; ``jumps`` {step: (dx, dy, dtheta)}: the odometry frame jumps by that at
    the step and stays jumped (a scan matcher's recovery or a match dragged by people walking past)."""
    rng = np.random.default_rng(seed)
    caster = RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    a = Amcl(AmclConfig(seed=seed, **amcl), MOUNT, seed=seed, max_speed=(1.1, 5.64))
    a.set_map(room)
    odo = DriftingOdometry(rng)
    truth = drive_route(ROUTE, (0.0, 0.0, 0.0), rate_hz=RATE_HZ)
    errors, short, skipped, hidden = [], 0, 0, []
    frame = (0.0, 0.0, 0.0)
    for k in range(len(truth)):
        if k:
            odo.step(tuple(truth[k - 1]), tuple(truth[k]))
        if jumps and k in jumps:
            frame = compose(jumps[k], frame)
        laser = compose(tuple(truth[k]), MOUNT)
        shapes = obstacles.shapes_at(k / RATE_HZ)
        r = caster.scan(laser, BEARINGS, 25.0, shapes)
        hidden.append(float(np.mean(r < caster.scan(laser, BEARINGS, 25.0) - 0.05)))
        noisy = r * (1.0 + np.where(r < 3.0, 0.01, 0.02) * rng.standard_normal(r.shape))
        keep = np.isfinite(noisy) & (noisy >= 0.2) & (rng.random(r.shape) >= 0.05)
        res = a.update(compose(frame, odo.pose), noisy[keep].astype(np.float32), BEARINGS[keep].astype(np.float32),
                       stamp=k / RATE_HZ)
        if res is not None:
            errors.append(pose_errors(np.array([res.pose]), truth[k:k + 1])[0][0])
            short += res.readings_short
            skipped += res.beams_skipped
    return np.array(errors), short, skipped, float(np.mean(hidden))


def test_people_around_the_robot_do_not_drag_the_pose(room):
    people = ObstacleSet(load_scenario(DATA_DIR / "scenarios" / "seed_five_people_amcl.yaml"))
    assert len(people) == 5
    on, short, skipped, hidden = drive(room, people, seed=3)
    off, _, _, _ = drive(room, people, seed=3, laser_short_reading_rejection=False, laser_beam_skip=False)
    print(f"\nfive people, {100 * hidden:.0f} % of the beams hidden: error with rejection mean "
          f"{100 * on[SETTLED:].mean():.1f} cm, p95 {100 * np.percentile(on[SETTLED:], 95):.1f} cm, max "
          f"{100 * on[SETTLED:].max():.1f} cm ({short} short readings, {skipped} beams skipped); without: mean "
          f"{100 * off[SETTLED:].mean():.0f} cm, max {100 * off[SETTLED:].max():.0f} cm")
    assert hidden > 0.1  # the people really hide the walls
    assert short > 0
    assert np.percentile(on[SETTLED:], 95) < 0.06 and on[SETTLED:].max() < 0.10
    # the control: without it the people drag the pose away (14 cm on average, 24 at worst)
    assert np.percentile(off[SETTLED:], 95) > 2.5 * np.percentile(on[SETTLED:], 95) and off[SETTLED:].max() > 0.15


def test_without_people_the_rejection_changes_almost_nothing(room):
    none = ObstacleSet([])
    on, short, skipped, _ = drive(room, none, seed=4)
    off, _, _, _ = drive(room, none, seed=4, laser_short_reading_rejection=False, laser_beam_skip=False)
    # only a few grazing rays at corners, where the predicted pose is a centimetre off, are "short"
    readings = len(on) * 2 * AmclConfig().laser_max_beams  # the candidates the test casts rays for
    print(f"\nno people: {short} short readings of {readings:.0f} ({100 * short / readings:.2f} %), {skipped} beams "
          f"skipped; error mean {100 * on[SETTLED:].mean():.2f} cm with, {100 * off[SETTLED:].mean():.2f} cm without")
    assert short < 0.01 * readings and skipped == 0
    assert on[SETTLED:].mean() < 0.02 and abs(on[SETTLED:].mean() - off[SETTLED:].mean()) < 0.003


def test_a_jump_of_the_virtual_odometry_is_not_taken_for_motion(room):
    """The scan matcher's odometry jumps (a recovery, a match dragged by people walking past) by
    0.35-0.5 m and up to 0.25 rad in one scan period, which the robot (1.1 m/s, 5.64 rad/s) cannot
    do: AMCL keeps the particles where they were, spread by what the robot could have done, and
    the pose stays within 5 cm; taken as motion, each jump carries the pose up to 10 cm away."""
    people = ObstacleSet(load_scenario(DATA_DIR / "scenarios" / "seed_five_people_amcl.yaml"))
    jumps = {25: (0.4, -0.15, 0.2), 48: (-0.35, 0.0, -0.25), 70: (0.1, 0.45, 0.1)}
    on, _, _, _ = drive(room, people, seed=5, jumps=jumps)
    off, _, _, _ = drive(room, people, seed=5, jumps=jumps, odom_jump_check=False)
    print(f"\nodometry jumps: error with the check mean {100 * on[SETTLED:].mean():.1f} cm, max "
          f"{100 * on[SETTLED:].max():.1f} cm; without: mean {100 * off[SETTLED:].mean():.1f} cm, max "
          f"{100 * off[SETTLED:].max():.0f} cm")
    # p95 4.0-4.2 cm (mean 2.5-2.7 cm) over the motion model's 1 mm / 1 cm direction threshold
    assert on[SETTLED:].max() < 0.06 and np.percentile(on[SETTLED:], 95) < 0.045
    assert off[SETTLED:].max() > 0.08  # 10 cm: each jump carries the estimate until the walls pull it back


def test_the_rejection_follows_the_covariance_not_the_effective_particle_count(room, tmp_path):
    """A sharp likelihood leaves few effective particles on a well-placed cloud ("not localized"
    by N_eff): the short readings of a person in front of the robot are still left out, because
    the particles agree on the pose (the covariance). A cloud converging from a given initial
    pose leaves out what none of the poses its covariance holds likely explains as the map (the
    person, 0.55 m in front of the robot: no pose within a standard deviation puts a wall
    there); a cloud that was localized and has spread out leaves them out while the readings no
    person could have made still fit its tracked pose, and nothing once those fail (a kidnapping:
    every reading must vote)."""
    import dataclasses

    caster = RayCaster(room, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    a = Amcl(AmclConfig(seed=1), MOUNT, seed=1, max_speed=(1.1, 5.64))
    a.set_map(room)
    pose = (0.5, 0.5, 0.0)
    f = tmp_path / "person.yaml"
    f.write_text("obstacles:\n  - {type: disc, x: 1.3, y: 0.5, radius: 0.25}\n")
    person = ObstacleSet(load_scenario(f))
    scan = caster.scan(compose(pose, MOUNT), BEARINGS, 25.0, person.shapes_at(0.0)).astype(np.float32)
    bearings = BEARINGS.astype(np.float32)
    a.set_initial_pose(pose, np.diag([1e-4, 1e-4, 1e-5]))
    for k in range(3):
        res = a.update((0.02 * k, 0.0, 0.0), scan, bearings, stamp=0.1 * k)
    assert a.is_localized(res.covariance)
    a.last_result = dataclasses.replace(res, localized=False, n_eff=2.0)
    res = a.update((0.06, 0.0, 0.0), scan, bearings, stamp=0.3)
    tight = res.readings_short
    assert tight > 0
    a.last_result = dataclasses.replace(res, covariance=np.diag([0.5, 0.5, 0.3]))
    res = a.update((0.08, 0.0, 0.0), scan, bearings, stamp=0.4)
    assert res.readings_short > 0  # spread, but the walls it sees past the person are where it expects them
    elsewhere = caster.scan(compose((0.7, 2.6, 1.5), MOUNT), BEARINGS, 25.0).astype(np.float32)  # carried away
    a.last_result = dataclasses.replace(res, covariance=np.diag([0.5, 0.5, 0.3]))
    assert a.update((0.10, 0.0, 0.0), elsewhere, bearings, stamp=0.5).readings_short == 0

    b = Amcl(AmclConfig(seed=1), MOUNT, seed=1, max_speed=(1.1, 5.64))
    b.set_map(room)
    b.set_initial_pose(pose, np.diag([0.25 ** 2, 0.25 ** 2, 0.2 ** 2]))  # the config's initial spread
    first = b.update((0.0, 0.0, 0.0), scan, bearings, stamp=0.0)  # before any estimate: the prior's spread
    assert first.readings_short > 0

