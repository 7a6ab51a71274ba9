"""Config: every error case names the key path and what was expected; shipped configs are valid."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from amrd.cli import check_config
from amrd.cli.main import main as amrd_main
from amrd.config import AmrdConfig, ConfigError, config_from_dict, dump_config, load_config

REPO = Path(__file__).resolve().parent.parent


def errors_of(tmp_path: Path, text: str) -> list[str]:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(f)
    assert str(f) in str(ei.value)
    return ei.value.errors


@pytest.mark.parametrize("text, expected", [
    ("tracker:\n  threshold_m: -1\n", "tracker.threshold_m: must be > 0, got -1"),
    ("planner:\n  free_threshold_byte: 300\n", "planner.free_threshold_byte: must be <= 255, got 300"),
    ("supervisor:\n  backoff_factor: 0.5\n", "supervisor.backoff_factor: must be >= 1, got 0.5"),
    ("tracker:\n  threshold: 0.2\n", "tracker.threshold: unknown key"),
    ("colour: blue\n", "colour: unknown key"),
    ("tracker:\n  threshold_m: fast\n", "tracker.threshold_m: must be a number, got 'fast'"),
    ("tracker:\n  threshold_m: true\n", "tracker.threshold_m: must be a number, got True"),
    ("bus:\n  queue_size: 2.5\n", "bus.queue_size: must be an integer, got 2.5"),
    ("bus:\n  multicast_scouting: 'yes'\n", "bus.multicast_scouting: must be true or false, got 'yes'"),
    ("bus:\n  mode: server\n", "bus.mode: must be one of 'peer', 'client' or 'router', got 'server'"),
    ("bus: 5\n", "bus: must be a mapping, got 5"),
    ("services: lidar\n", "services: must be a list, got 'lidar'"),
    ("services: [lidar, warp_drive]\n", "services: unknown service 'warp_drive'; known services:"),
    ("services: [lidar, lidar]\n", "services: service 'lidar' is listed more than once"),
    ("bus:\n  listen: ['127.0.0.1:7447']\n", "bus.listen[0]: must be a zenoh endpoint <protocol>/<address> such as tcp/127.0.0.1:7447, got '127.0.0.1:7447'"),
    ("robot_id: 'amr 1'\n", "robot_id: must match"),
    ("bus:\n  mode: client\n", "bus: mode 'client' needs at least one bus.connect endpoint"),
    ("sim:\n  lidar:\n    scan_rate_hz: 40\n", "sim.lidar.scan_rate_hz: must be <= 20, got 40"),
    # the one check of the values the planner, the tracker and the obstacle layer take
    ("planner:\n  path_spacing_m: 0\n", "planner.path_spacing_m: must be > 0, got 0"),
    ("planner:\n  inflation_radius_m: -0.1\n", "planner.inflation_radius_m: must be >= 0, got -0.1"),
    ("planner:\n  clearance_margin_m: .nan\n", "planner.clearance_margin_m: must be a finite number"),
    ("planner:\n  algorithm: dfs\n", "planner.algorithm: must be one of 'jps' or 'astar', got 'dfs'"),
    ("tracker:\n  mode: pure\n", "tracker.mode: must be one of 'seed' or 'lookahead', got 'pure'"),
    ("tracker:\n  goal_tolerance_m: .inf\n", "tracker.goal_tolerance_m: must be a finite number"),
    ("costmap:\n  resolution_m: 0\n", "costmap.resolution_m: must be > 0, got 0"),
    ("costmap:\n  size_m: 1.0\n  resolution_m: 0.5\n", "costmap: size_m / resolution_m is 2 cells a side; 4 to 2000"),
    ("sim:\n  physics:\n    motor_time_constant_s: 0\n", "sim.physics.motor_time_constant_s: must be > 0, got 0"),
    ("sim:\n  physics:\n    slip_pct: 100\n", "sim.physics.slip_pct: must be < 100, got 100"),
])
def test_error_names_key_path_and_expectation(tmp_path, text, expected):
    errs = errors_of(tmp_path, text)
    assert any(e.startswith(expected) for e in errs), errs


def test_replaced_is_a_copy_its_section_validates():
    from amrd.config.amcl import AmclConfig
    from amrd.config.costmap import CostmapConfig
    from amrd.config.nav import TrackerConfig
    from amrd.config.slam import SlamConfig

    shipped = TrackerConfig()
    changed = shipped.replaced(threshold_m=0.35, mode="lookahead")
    assert (changed.threshold_m, changed.mode, changed.goal_tolerance_m) == (0.35, "lookahead", shipped.goal_tolerance_m)
    assert (shipped.threshold_m, shipped.mode) == (0.25, "seed")
    with pytest.raises(ConfigError) as ei:
        shipped.replaced(threshold_m=0.0, mode="pure", treshold_m=0.3)
    assert str(ei.value).startswith("TrackerConfig with threshold_m, mode, treshold_m changed: invalid configuration")
    assert sorted(ei.value.errors) == ["mode: must be one of 'seed' or 'lookahead', got 'pure'",
                                       "threshold_m: must be > 0, got 0", "treshold_m: unknown key; did you mean 'threshold_m'?"]
    with pytest.raises(ConfigError, match="4 to 2000"):  # the section's own validators run too
        CostmapConfig().replaced(size_m=1.0, resolution_m=0.5)
    amcl = AmclConfig()
    assert amcl.replaced(initial_pose=amcl.initial_pose.replaced(x_m=1.5)).initial_pose.x_m == 1.5
    with pytest.raises(ConfigError, match="must not exceed max_particles"):
        amcl.replaced(min_particles=500, max_particles=100)
    assert SlamConfig().replaced(iterations_per_level=(3, 3, 3)).iterations_per_level == [3, 3, 3]
    # pydantic's model_copy(update=...) is validated too: no path leaves a section's value unchecked
    with pytest.raises(ConfigError, match="threshold_m: must be > 0, got -1"):
        shipped.model_copy(update={"threshold_m": -1.0})
    assert shipped.model_copy(update={"threshold_m": 0.3}).threshold_m == 0.3
    copy = amcl.model_copy(deep=True)
    assert copy == amcl and copy.initial_pose is not amcl.initial_pose


def test_all_errors_reported_at_once(tmp_path):
    errs = errors_of(tmp_path, "tracker:\n  threshold_m: -1\n  bogus: 1\nbus:\n  queue_size: 0\n")
    assert sorted(errs) == sorted(["tracker.threshold_m: must be > 0, got -1", "tracker.bogus: unknown key",
                                   "bus.queue_size: must be >= 1, got 0"])


def test_malformed_yaml_gives_line_and_column(tmp_path):
    errs = errors_of(tmp_path, "tracker:\n  threshold_m: [0.1,\n")
    assert len(errs) == 1 and errs[0].startswith("malformed YAML at line 3, column 1:")


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError) as ei:
        load_config(tmp_path / "nope.yaml")
    assert ei.value.errors == ["file not found"]


@pytest.mark.parametrize("text, kind", [("- 1\n- 2\n", "list"), ("just text\n", "str"), ("42\n", "int")])
def test_non_mapping_root(tmp_path, text, kind):
    assert errors_of(tmp_path, text) == [f"<root>: must be a mapping, got {kind}"]


def test_empty_file_is_all_defaults(tmp_path):
    f = tmp_path / "empty.yaml"
    f.write_text("# nothing\n")
    assert load_config(f) == AmrdConfig()


def test_exponent_floats_without_a_dot(tmp_path):
    f = tmp_path / "e.yaml"
    f.write_text("tracker:\n  threshold_m: 2.5e-1\n  lookahead_m: 5e-1\nsupervisor:\n  window_s: 1E+2\n")
    c = load_config(f)
    assert (c.tracker.threshold_m, c.tracker.lookahead_m, c.supervisor.window_s) == (0.25, 0.5, 100.0)


def test_resolved_dump_round_trips():
    c = config_from_dict({"robot_id": "amr7", "tracker": {"threshold_m": 0.35}})
    again = config_from_dict(yaml.safe_load(dump_config(c)))
    assert again == c and again.tracker.threshold_m == 0.35


@pytest.mark.parametrize("name", ["amrd.yaml", "sim.yaml"])
def test_shipped_configs_pass_check_config(name, capsys):
    assert amrd_main(["check-config", str(REPO / "etc" / name)]) == 0
    out = capsys.readouterr().out
    resolved = yaml.safe_load(out)
    assert resolved["robot_id"] == "amr1"
    assert resolved["bus"]["listen"] == ["tcp/127.0.0.1:7447"] and resolved["bus"]["multicast_scouting"] is False


def test_shipped_config_contents():
    robot = load_config(REPO / "etc" / "amrd.yaml")
    assert (robot.lidar.port, robot.mcu.uart.port, robot.mcu.i2c.backend, robot.mcu.i2c.bus) == ("/dev/ttyUSB0", "/dev/ttyTHS1", "smbus2", 1)
    assert robot.sim is None and "sim_world" not in robot.services
    sim = load_config(REPO / "etc" / "sim.yaml")
    assert sim.services == ["sim_world", "map_server", "lidar", "scan_matcher", "amcl", "costmap", "planner", "navigator", "controller",
                            "arbiter", "collision_monitor", "uart_reader", "i2c_writer"]
    assert sim.mcu.i2c.backend == "sim" and sim.sim is not None


def test_check_config_cli_errors_exit_nonzero(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("tracker:\n  threshold_m: -1\n")
    r = subprocess.run([sys.executable, "-m", "amrd", "check-config", str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert "invalid configuration (1 error)" in r.stderr and "tracker.threshold_m: must be > 0, got -1" in r.stderr
    assert r.stdout == ""
    r = subprocess.run([sys.executable, "-m", "amrd", "check-config", str(tmp_path / "missing.yaml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "file not found" in r.stderr


def test_check_config_quiet(tmp_path, capsys):
    f = tmp_path / "ok.yaml"
    f.write_text("robot_id: amr2\n")
    import argparse
    assert check_config.run(argparse.Namespace(file=str(f), quiet=True)) == 0
    assert capsys.readouterr().out == ""
