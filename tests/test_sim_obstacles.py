"""Scenario obstacles in the true world: the schema and its errors, the LiDAR seeing them through
the real emulator and driver, the physics' contacts and the fault rule, sim/truth carrying them."""

import math

import msgpack
import numpy as np
import pytest
from world_lidar_support import driver_scans_of_world

from amrd.clock import Clock
from amrd.config import ConfigError, config_from_dict
from amrd.geometry import compose
from amrd.messages.types import Pose, SimTruth
from amrd.paths import DATA_DIR
from amrd.sim.obstacles import ObstacleSet, footprint_shape_distances, load_scenario, scenario_run
from amrd.sim.raycast import RayCaster
from amrd.sim.world import SimWorld

from conftest import SIM_OBSTACLE_THRESHOLD

BOX_AHEAD = {"type": "box", "x": 2.0, "y": 0.0, "length": 0.4, "width": 1.0}


class FixedDutyCycles:
    """Test double of the MCU's motor interface only (what the physics reads each step)."""

    def __init__(self, dc_right, dc_left):
        self.dc = (dc_right, dc_left)

    def motor_command(self):
        return self.dc

    def set_wheel_feedback(self, wr, wl):
        pass

    def close(self):
        pass


def make_world(obstacles, **sim):
    cfg = config_from_dict({"sim": {"physics": {"wheel_speed_noise_pct": 0.0}, "obstacles": obstacles, **sim}})
    return cfg, SimWorld(cfg, Clock())


def drive(world, dc, seconds):
    world.mcu = FixedDutyCycles(*dc)
    t = world.time
    for _ in range(int(seconds * 100)):
        t += 0.01
        world.advance_to(t)


# --- the schema -------------------------------------------------------------------------------

@pytest.mark.parametrize("entry, expected", [
    ({**BOX_AHEAD, "colour": "red"}, "sim.obstacles[1].box.colour: unknown key"),
    ({**BOX_AHEAD, "x": math.nan}, "sim.obstacles[1].box.x: must be a finite number"),
    ({"type": "disc", "x": 1.0, "y": 1.0}, "sim.obstacles[1].disc.radius: required key is missing"),
    ({"type": "person", "radius": 0.5, "waypoints": [[0, 0]]}, "sim.obstacles[1].person.radius: must be <= 0.3"),
    ({"type": "person", "waypoints": [[0, 0]], "speed_mps": -1}, "sim.obstacles[1].person.speed_mps: must be > 0"),
    ({"type": "person", "waypoints": []}, "sim.obstacles[1].person.waypoints: must have at least 1 items"),
    ({"type": "person", "waypoints": [[0, math.inf]]}, "sim.obstacles[1].person.waypoints[0][1]: must be a finite"),
    ({**BOX_AHEAD, "appear_s": 5, "vanish_s": 2}, "sim.obstacles[1].box: vanish_s (2.0) must be after appear_s"),
    ({"type": "tree", "x": 1}, "sim.obstacles[1]: input tag 'tree'"),
])
def test_a_bad_entry_is_refused_naming_the_entry_and_the_key(entry, expected):
    with pytest.raises(ConfigError) as exc:
        config_from_dict({"sim": {"obstacles": [BOX_AHEAD, entry]}})
    assert expected in str(exc.value)


def test_a_shape_outside_the_map_is_refused_naming_the_entry_and_the_key():
    # the seed room map spans x -1.6 .. 5.6, y -1.6 .. 4.6
    with pytest.raises(ValueError, match=r"sim\.obstacles\[1\]\.x: the box at \(5\.5, 0\.0\) reaches outside"):
        make_world([BOX_AHEAD, {**BOX_AHEAD, "x": 5.5}])
    with pytest.raises(ValueError, match=r"sim\.obstacles\[0\]\.waypoints\[1\]: a person"):
        make_world([{"type": "person", "waypoints": [[0.0, 1.0], [0.0, 40.0]]}])


def test_scenario_files_are_validated_like_the_config(tmp_path):
    good = tmp_path / "good.yaml"
    good.write_text("obstacles:\n  - {type: disc, x: 1, y: 1.5, radius: 0.3, appear_s: 2}\n"
                    "  - {type: person, waypoints: [[0, 0], [1e0, 2]], loop: true}\n")
    specs = load_scenario(good)
    assert [s.type for s in specs] == ["disc", "person"] and specs[1].waypoints == [(0.0, 0.0), (1.0, 2.0)]
    cases = {"obstacles:\n  - {type: box, x: 1, y: 1, length: 1, width: .nan}\n": "obstacles[0].box.width: must be a finite",
             "obstacle: []\n": "obstacle: unknown key",
             "- 1\n": "<root>: must be a mapping",
             "obstacles: [\n": "malformed YAML"}
    for text, expected in cases.items():
        bad = tmp_path / "bad.yaml"
        bad.write_text(text)
        with pytest.raises(ConfigError) as exc:
            load_scenario(bad)
        assert str(bad) in str(exc.value) and expected in str(exc.value), str(exc.value)
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "none.yaml")


# --- the LiDAR sees them ----------------------------------------------------------------------

def test_rays_hit_discs_and_turned_boxes_exactly():
    shapes = ObstacleSet(config_from_dict({"sim": {"obstacles": [
        {"type": "disc", "x": 2.0, "y": 0.0, "radius": 0.5},
        {"type": "box", "x": 0.0, "y": 2.0, "length": 1.0, "width": 1.0, "theta": math.pi / 4}]}}).sim.obstacles).shapes_at(0.0)
    rc = RayCaster(make_world([])[1].grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    r = rc.cast(0.0, 0.0, np.array([0.0, math.pi / 2, math.atan2(0.4, 2.0), math.pi]), 25.0, shapes)
    assert r[0] == pytest.approx(1.5, abs=1e-12)
    assert r[1] == pytest.approx(2.0 - math.sqrt(0.5), abs=1e-12)  # the box's corner points down
    assert r[3] == rc.cast(0.0, 0.0, np.array([math.pi]), 25.0)[0]  # behind: the wall, as without shapes
    # from inside a shape: 0; beyond the range limit: no return
    assert rc.cast(2.0, 0.0, np.array([1.0]), 25.0, shapes)[0] == 0.0
    assert rc.cast(0.0, 0.0, np.array([0.0]), 1.0, shapes)[0] == math.inf


def test_the_scan_source_follows_appearing_vanishing_and_walking_obstacles():
    cfg, world = make_world([{**BOX_AHEAD, "appear_s": 1.0, "vanish_s": 3.0},
                             {"type": "person", "radius": 0.25, "speed_mps": 1.0, "waypoints": [[0.0, 2.5], [0.0, 0.5]],
                              "start_s": 1.0}])
    t0 = world.time
    ahead_left = np.array([0.0, math.pi / 2])
    wall = world.raycaster.scan(world.laser_pose_at(t0), ahead_left, 25.0)
    np.testing.assert_array_equal(world.scan_source(ahead_left, t0 + 0.5)[:1], wall[:1])
    at2 = world.scan_source(ahead_left, t0 + 2.0)
    assert at2[0] == pytest.approx(2.0 - 0.2 - 0.10, abs=1e-9)      # the box, from the laser at x = 0.10
    assert at2[1] == pytest.approx(1.5 - math.sqrt(0.25 ** 2 - 0.1 ** 2), abs=1e-9)  # person at y = 1.5
    assert world.scan_source(ahead_left, t0 + 3.5)[0] == wall[0]
    # the walk ends at its last waypoint and the person stays there
    assert world.scan_source(ahead_left, t0 + 60.0)[1] == pytest.approx(0.5 - math.sqrt(0.25 ** 2 - 0.1 ** 2), abs=1e-9)
    world.close()


async def test_the_driver_reads_the_box_through_the_emulated_lidar():
    cfg = config_from_dict({"sim": {"lidar": {"dropout_prob": 0.0}, "obstacles": [BOX_AHEAD]}})
    world, scans = await driver_scans_of_world(cfg, 3, 20.0)
    scan = scans[-1]
    front = np.abs(scan.angle) < 0.2
    # the wall is 4.4 m ahead; the box's face 1.7 m (A3 noise 1 % up to 3 m)
    np.testing.assert_allclose(scan.range[front], 1.7 / np.cos(scan.angle[front]), rtol=0.05)
    truth = RayCaster(world.grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD).scan(compose(world.state.pose, (0.10, 0.0, 0.0)), scan.angle.astype(np.float64),
                                       25.0, world.obstacles.shapes_at(scan.stamp))
    assert float(np.mean(np.abs(scan.range - truth) / truth < 0.06)) > 0.97


# --- the physics touches them ---------------------------------------------------------------

def test_footprint_distances_to_discs_and_boxes():
    shapes = np.array([[0.0, 1.0, 0.0, 0.0, 0.3, 0.3],            # disc ahead: 1.0 - 0.38 - 0.3
                       [1.0, 0.0, 1.0, 0.0, 0.5, 0.2],            # box left: 1.0 - 0.2 - 0.23
                       [1.0, 0.5, 0.0, math.pi / 4, 0.2, 0.2]])   # turned box overlapping the front
    d, near = footprint_shape_distances((0.0, 0.0, 0.0), 0.38, 0.15, 0.23, shapes)
    np.testing.assert_allclose(d, [0.32, 0.57, 0.0], atol=1e-12)
    np.testing.assert_allclose(near[0], [0.38, 0.0], atol=1e-12)


def test_driving_into_a_box_is_a_collision_against_the_robot():
    cfg, world = make_world([{"type": "box", "x": 1.2, "y": 0.0, "length": 0.4, "width": 1.0}])
    drive(world, (30.0, 30.0), 4.0)
    ph = world.physics
    s = world.summary()
    # refused like a wall: the front stops at the face (x = 1.0), the box counts once
    assert world.state.x + 0.38 == pytest.approx(1.0, abs=0.02)
    assert s["collisions"] == 1 and s["contacts_total"] == 1 and s["contacts_not_robot"] == 0
    assert ph.last_collision.obstacle == 0 and ph.last_collision.closing_speed_mps > 0.05
    assert s["min_clearance_obstacles_m"] == pytest.approx(0.0, abs=0.02)
    assert world.truth().collision
    world.close()


def test_a_person_walking_into_the_stopped_robot_is_not_its_fault():
    cfg, world = make_world([{"type": "person", "radius": 0.25, "speed_mps": 1.0,
                              "waypoints": [[0.1, 2.0], [0.1, -1.2]]}])
    drive(world, (0.0, 0.0), 4.0)  # the person walks through the footprint at (0.1, 0)
    s = world.summary()
    assert s["collisions"] == 0 and s["contacts_total"] == 1 and s["contacts_not_robot"] == 1
    assert s["min_clearance_obstacles_m"] == 0.0
    world.close()


def test_clearance_to_obstacles_is_tracked_every_step():
    cfg, world = make_world([{"type": "disc", "x": 2.0, "y": 0.6, "radius": 0.2}])
    drive(world, (30.0, 30.0), 3.0)  # drives past the disc: footprint side at y = 0.23
    s = world.summary()
    assert s["collisions"] == 0 and s["contacts_total"] == 0
    assert s["min_clearance_obstacles_m"] == pytest.approx(0.6 - 0.2 - 0.23, abs=0.01)
    assert make_world([])[1].summary()["min_clearance_obstacles_m"] is None


# --- sim/truth ----------------------------------------------------------------------------------

def test_sim_truth_carries_the_obstacles_and_stays_compatible():
    cfg, world = make_world([BOX_AHEAD, {"type": "person", "waypoints": [[0.0, 2.0], [3.0, 2.0]], "start_s": 100}])
    truth = SimTruth.decode(world.truth().encode())
    np.testing.assert_allclose(truth.obstacles, [[0, 0, 2.0, 0.0, 0.0, 0.4, 1.0],
                                                 [1, 2, 0.0, 2.0, 0.0, 0.5, 0.5]])
    wire = msgpack.unpackb(world.truth().encode())
    del wire["obstacles"]  # a payload of before decodes, with no obstacles
    assert SimTruth.decode(msgpack.packb(wire)).obstacles is None
    # and a decoder of before ignores a field it does not know
    pose = msgpack.unpackb(Pose(stamp=1.0, frame_id="map", child_frame_id="base_link", x=0, y=0, theta=0,
                                covariance=np.eye(3)).encode())
    pose["obstacles"] = wire.get("obstacles")
    assert Pose.decode(msgpack.packb(pose)).x == 0.0
    assert make_world([])[1].truth().obstacles is None
    world.close()


def test_obstacle_set_present_indices_follow_appear_and_vanish():
    specs = config_from_dict({"sim": {"obstacles": [{**BOX_AHEAD, "appear_s": 2}, {**BOX_AHEAD, "vanish_s": 1}]}}).sim.obstacles
    obs = ObstacleSet(specs, t0=10.0)
    assert obs.present_indices(10.5).tolist() == [1]
    assert obs.present_indices(11.5).tolist() == []
    assert obs.present_indices(12.0).tolist() == [0]


# --- amrd sim --scenario ----------------------------------------------------------------------

def test_amrd_sim_scenario_adds_to_the_config_and_refuses_a_bad_file(tmp_path, capsys):
    import argparse

    from amrd.cli import sim as sim_cli
    from amrd.cli.main import main

    p = argparse.ArgumentParser()
    sim_cli.add_arguments(p)
    f = tmp_path / "one.yaml"
    f.write_text("obstacles:\n  - {type: disc, x: 1, y: 1.5, radius: 0.3}\n")
    cfg = sim_cli.build_config(p.parse_args(["--scenario", str(f)]))
    assert [o.type for o in cfg.sim.obstacles] == ["disc"]
    f.write_text("obstacles:\n  - {type: disc, x: 1, y: 1.5, radius: 0.3}\n  - {type: box, x: 1, y: 1}\n")
    assert main(["sim", "--scenario", str(f), "--goal", "1", "1"]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "obstacles[1].box.length: required key is missing" in err
    f.write_text("obstacles:\n  - {type: disc, x: 1, y: 40, radius: 0.3}\n")
    assert main(["sim", "--scenario", str(f), "--goal", "1", "1"]) == 2
    assert "sim.obstacles[0].y: the disc at (1.0, 40.0) reaches outside the map" in capsys.readouterr().err
def test_every_shipped_scenario_is_valid_on_its_map():
    files = sorted((DATA_DIR / "scenarios").glob("*.yaml"))
    assert len(files) >= 6
    for f in files:
        specs = load_scenario(f)
        run = scenario_run(f)  # the run it was written for, from its header comments
        assert specs and run["goals"] and run["expect"] in ("succeeded", "failed"), f
        x, y, th = run["start"]
        cfg = config_from_dict({"sim": {"map_file": run["map"], "start": {"x_m": x, "y_m": y, "theta_rad": th},
                                        "obstacles": [s.model_dump() for s in specs]}})
        world = SimWorld(cfg, Clock())
        # nothing stands on the robot at the start
        d, _ = footprint_shape_distances(run["start"], 0.38, 0.15, 0.23, world.obstacles.shapes_at(world.time))
        assert (d > 0.1).all(), (f, d)
        world.close()


def test_a_scenario_header_gives_its_time_scale_and_config_overrides(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from bench.bench_scenarios import scenario_config

    f = tmp_path / "s.yaml"
    f.write_text("# map: etc/maps/seed_room.yaml\n# start: 0 0 0\n# goals: 1,1\n# expect: succeeded\n"
                 "# time_scale: 2\n# set: controller.law=rpp controller.rpp.lookahead_m=0.6\n"
                 "obstacles:\n  - {type: disc, x: 2, y: 1.5, radius: 0.3}\n")
    run = scenario_run(f)
    assert run["time_scale"] == 2.0
    assert run["overrides"] == {"controller.law": "rpp", "controller.rpp.lookahead_m": 0.6}
    cfg, _ = scenario_config(f, seed=3, time_scale=None)
    assert cfg.sim.time_scale == 2.0 and cfg.controller.law == "rpp" and cfg.controller.rpp.lookahead_m == 0.6
    assert cfg.sim.seed == cfg.amcl.seed == 3
    assert scenario_config(f, seed=3, time_scale=1.0)[0].sim.time_scale == 1.0
    f.write_text(f.read_text().replace("controller.law=rpp", "controller.law"))
    with pytest.raises(ValueError, match="KEY=VALUE"):
        scenario_run(f)
    f.write_text(f.read_text().replace("controller.law ", "controller.lawz=rpp "))
    with pytest.raises(Exception, match="lawz"):
        scenario_config(f, seed=1)
