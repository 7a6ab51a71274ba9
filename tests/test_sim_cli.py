"""``amrd sim`` command line: overrides land in the config, bad values are refused naming the
option, and the result paragraph says what happened."""

import argparse
import math

import pytest

from amrd.cli import sim as sim_cli
from amrd.cli.main import main
from amrd.clock import Clock
from amrd.config import ConfigError
from amrd.sim.world import SimWorld


def parse(*argv):
    p = argparse.ArgumentParser()
    sim_cli.add_arguments(p)
    return p.parse_args(list(argv))


def test_overrides_reach_the_config():
    args = parse("--goal", "3.8", "2.8", "--time-scale", "2", "--seed", "7", "--i2c-corruption", "0.1",
                 "--uart-corruption", "0.01", "--mcu-lag", "1.5", "--listen", "tcp/127.0.0.1:7999",
                 "--start", "0.5", "0.2", "0.3", "--map", "etc/maps/seed_room.yaml")
    cfg = sim_cli.build_config(args)
    assert cfg.sim.time_scale == 2.0 and cfg.sim.seed == 7
    assert cfg.sim.mcu.i2c_corruption_prob == 0.1 and cfg.sim.mcu.uart_corruption_prob == 0.01
    assert cfg.sim.mcu.cycle_lag_s == 1.5
    assert cfg.bus.listen == ["tcp/127.0.0.1:7999"]
    assert (cfg.sim.start.x_m, cfg.sim.start.y_m, cfg.sim.start.theta_rad) == (0.5, 0.2, 0.3)
    ip = cfg.amcl.initial_pose
    assert (ip.x_m, ip.y_m, ip.theta_rad) == (0.5, 0.2, 0.3)  # the robot is told where it starts
    assert cfg.sim.map_file == cfg.map_server.map_file and cfg.sim.map_file.endswith("seed_room.yaml")
    assert cfg.services[0] == "sim_world"


@pytest.mark.parametrize("argv, needle", [
    (("--i2c-corruption", "1.5"), "--i2c-corruption: must be <= 1"),
    (("--time-scale", "0"), "--time-scale: must be > 0"),
    (("--mcu-lag", "-1"), "--mcu-lag: must be >= 0"),
])
def test_bad_override_values_name_the_option(argv, needle):
    with pytest.raises(ConfigError, match=needle):
        sim_cli.build_config(parse(*argv))


def test_usage_errors_exit_2(capsys):
    assert main(["sim", "--goal", "1", "2", "3", "4"]) == 2
    assert "--goal takes X Y [THETA]" in capsys.readouterr().err
    assert main(["sim", "--goal", "1", "nan"]) == 2
    assert "finite" in capsys.readouterr().err
    assert main(["sim", "--config", "no/such.yaml"]) == 2
    assert "file not found" in capsys.readouterr().err
    assert main(["sim", "--config", "etc/maps/seed_room.yaml"]) == 2  # a YAML that is not a config
    assert main(["sim", "--timeout", "0", "--goal", "1", "1"]) == 2
    assert main(["sim", "--result-json", "out.json"]) == 2
    assert "--result-json needs --goal" in capsys.readouterr().err
    assert main(["sim", "--start", "2.0", "1.5", "0", "--goal", "1", "1"]) == 2  # inside the obstacle
    assert "cannot build the simulated world" in capsys.readouterr().err


def test_result_paragraph_json_and_exit_code():
    from amrd.simulation import RESULT_FIELDS, DriveResult, SimRun, result_json

    args = parse("--goal", "3.8", "2.8")
    cfg = sim_cli.build_config(args)
    world = SimWorld(cfg, Clock())
    world.teleport((3.7, 2.8, 0.0))
    world.clearance()
    run = SimRun(cfg, Clock(), world, daemon=None)
    r = DriveResult("succeeded", goal_id=1, drive_time_s=31.25, planned_length_m=5.47, replans=1, stops=2,
                    samples=[(0.0, 0.02, 0.0), (1.0, 0.04, 0.3)])
    text = sim_cli.result_paragraph(r, run, args.goal)
    assert text.startswith("Reached the goal (3.8, 2.8).")
    assert "Drive time 31.2 s" in text or "Drive time 31.3 s" in text
    assert "Final true position (3.700, 2.800), 0.100 m from the goal" in text
    assert "planned 5.47 m" in text and "Localization error mean 3.0 cm, max 4.0 cm, final 4.0 cm" in text
    assert "replans 1, collision-monitor stops 2" in text and "Collisions: 0" in text
    assert sim_cli.exit_code(r, run) == sim_cli.EXIT_REACHED
    doc = result_json(r, run, args.goal)
    assert tuple(doc) == RESULT_FIELDS
    assert doc["outcome"] == "succeeded" and doc["reached"] is True and doc["replans"] == 1 and doc["stops"] == 2
    assert doc["collisions"] == 0 and doc["drive_time_s"] == 31.25 and doc["min_clearance_static_m"] > 0
    refused = DriveResult("failed", "goal_blocked", "goal refused: inside an obstacle", refused=True)
    text = sim_cli.result_paragraph(refused, run, [2.0, 1.5])
    assert text.startswith("Goal refused (2, 1.5): goal_blocked: goal refused: inside an obstacle.")
    assert sim_cli.exit_code(refused, run) == sim_cli.EXIT_REFUSED
    blocked = DriveResult("failed", "blocked", "no way round the obstacle for 30 s", goal_id=2)
    assert sim_cli.exit_code(blocked, run) == sim_cli.EXIT_FAILED
    assert result_json(blocked, run, [2.0, 1.5])["reached"] is False
    assert sim_cli.exit_code(DriveResult("timeout", "timeout", goal_id=3), run) == sim_cli.EXIT_TIMEOUT
    assert sim_cli.exit_code(DriveResult("failed", "not_localized", refused=True), run) == sim_cli.EXIT_TIMEOUT
    assert sim_cli.exit_code(DriveResult("succeeded", goal_id=1, collision=True), run) == sim_cli.EXIT_COLLISION
    assert not math.isnan(world.min_clearance_m)


def test_the_default_drive_timeout_grows_with_the_planned_path():
    from amrd.simulation import drive_timeout_s

    assert drive_timeout_s(None) == 300.0 and drive_timeout_s(float("nan")) == 300.0
    assert drive_timeout_s(4.7) == 300.0                      # the seed room's trip
    assert drive_timeout_s(37.0) == pytest.approx(740.0)      # a hospital corridor at 0.05 m/s
    assert parse().timeout is None and parse("--timeout", "60").timeout == 60.0
