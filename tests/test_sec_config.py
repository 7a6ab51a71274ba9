"""Configs that cannot switch safety off: no non-finite number anywhere, bounds on the
safety-relevant values, and "did you mean" for unknown keys."""

from __future__ import annotations

import subprocess
import sys
import typing

import pytest
from pydantic import BaseModel

from amrd.config import AmrdConfig, ConfigError, config_from_dict, load_config
from amrd.config.sim import SimConfig


def float_fields(model: type[BaseModel], path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every float field reachable through nested sections (not inside dicts or lists)."""
    out = []
    for name, field in model.model_fields.items():
        ann = field.annotation
        args = typing.get_args(ann) or (ann,)
        models = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
        if models and typing.get_origin(ann) not in (list, dict, tuple):
            out += float_fields(models[0], path + (name,))
        elif float in args and typing.get_origin(ann) not in (list, dict, tuple):
            out.append(path + (name,))
    return out


def nested(path: tuple[str, ...], value) -> dict:
    d: dict = {path[-1]: value}
    for part in reversed(path[:-1]):
        d = {part: d}
    return d


FIELDS = float_fields(AmrdConfig) + [("sim",) + p for p in float_fields(SimConfig)]


def test_there_are_many_float_fields_to_check():
    assert len(FIELDS) > 100


@pytest.mark.parametrize("value", [float("inf"), float("-inf"), float("nan")], ids=["inf", "-inf", "nan"])
def test_no_float_field_anywhere_takes_a_non_finite_number(value):
    accepted = []
    for path in FIELDS:
        try:
            config_from_dict(nested(path, value))
        except ConfigError as exc:
            assert any(".".join(path) in line for line in exc.errors), exc.errors
        else:
            accepted.append(".".join(path))
    assert accepted == []


def test_the_issue_case_stale_pose_inf_is_refused_by_check_config(tmp_path):
    f = tmp_path / "amrd.yaml"
    f.write_text("controller:\n  stale_pose_s: .inf\n")
    with pytest.raises(ConfigError) as info:
        load_config(f)
    assert info.value.errors == ["controller.stale_pose_s: must be a finite number, got inf"]
    r = subprocess.run([sys.executable, "-m", "amrd", "check-config", str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "controller.stale_pose_s: must be a finite number" in r.stderr


@pytest.mark.parametrize("section,key,value,why", [
    ("controller", "stale_pose_s", 5.0, "must be <= 1"),
    ("controller", "max_position_std_m", 3.0, "must be <= 1"),
    ("controller", "max_heading_std_rad", 4.0, "must be <= 1"),
    ("mcu.firmware", "command_timeout_s", 60.0, "must be <= 2"),
    ("mcu.writer", "stale_pose_s", 1e9, "must be <= 5"),
    ("lidar", "read_timeout_s", 3600.0, "must be <= 10"),
    ("amcl", "localized_max_std_xy_m", 50.0, "must be <= 1"),
    ("controller", "max_linear_speed_mps", 2.0, "above the robot's top speed"),
    ("controller", "max_angular_speed_radps", 8.0, "above the robot's top turn rate"),
])
def test_safety_values_are_bounded(section, key, value, why):
    with pytest.raises(ConfigError, match=why):
        config_from_dict(nested(tuple(section.split(".")) + (key,), value))


def test_defaults_and_shipped_configs_are_within_the_bounds():
    from amrd.paths import resolve_data_path

    AmrdConfig()
    load_config(resolve_data_path("etc/amrd.yaml"))
    load_config(resolve_data_path("etc/sim.yaml"))


def test_unknown_keys_get_did_you_mean():
    with pytest.raises(ConfigError) as info:
        config_from_dict({"controler": {}, "controller": {"stale_pose": 0.3}, "bus": {"access": {"rols": {}}}})
    errors = sorted(info.value.errors)
    assert "bus.access.rols: unknown key; did you mean 'roles'?" in errors
    assert "controler: unknown key; did you mean 'controller'?" in errors
    assert "controller.stale_pose: unknown key; did you mean 'stale_pose_s'?" in errors
    with pytest.raises(ConfigError) as info:
        config_from_dict({"zzzz": 1})
    assert info.value.errors == ["zzzz: unknown key"]


def test_roles_in_config_are_merged_with_the_shipped_ones_by_name():
    from amrd.security.zenoh_config import access_control

    shipped = AmrdConfig().bus.access.roles
    cfg = config_from_dict({"bus": {"access": {"enabled": True, "local_role": "maintenance",
                                               "roles": {"operator": {"subscribe": ["status"], "put": ["cmd/keyboard"]},
                                                         "maintenance": {"query": ["status", "map/save"]},
                                                         "admin": None}}}})
    roles = cfg.bus.access.roles
    assert sorted(roles) == ["maintenance", "operator", "viewer"]  # a new one added, admin removed
    assert roles["viewer"] == shipped["viewer"]  # not named: kept as shipped
    assert roles["operator"].put == ["cmd/keyboard"] and roles["operator"].query == []  # named: replaced whole
    acl = access_control(cfg.bus.access, "amr/amr1")
    assert [p["id"] for p in acl["policies"]] == ["policy:maintenance"]  # the added role reaches zenoh's ACL
    assert any("amr/amr1/map/save" in r["key_exprs"] for r in acl["rules"])
    with pytest.raises(ConfigError, match="role 'admin' is not defined"):
        config_from_dict({"bus": {"access": {"local_role": "admin", "roles": {"admin": None}}}})
