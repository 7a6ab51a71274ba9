"""One typed definition of every parameter, with its default and unit.

``load_config(path)`` reads YAML, refuses unknown keys, wrong types and out-of-range values with
one message per problem naming the key path (``tracker.threshold_m: must be > 0, got -1``).
Each section lives in its own module, next to the chapter of the seed it configures.
"""

from __future__ import annotations

import os
from typing import Any

import yaml

from .amcl import AmclConfig
from .base import ConfigError, Field, Section, ValidationError, format_validation_error
from .core import BusConfig, LoggingConfig, SupervisorConfig, SystemdConfig
from .lidar import LidarConfig
from .mcu import McuConfig
from .nav import ControllerConfig, MapServerConfig, PlannerConfig, TrackerConfig
from .robot import RobotConfig
from .sim import SimConfig
from .slam import SlamConfig


class AmrdConfig(Section):
    robot_id: str = Field("amr1", pattern=r"^[A-Za-z0-9_-]+$", description="robot name, the second key segment")
    services: list[str] = Field(
        default_factory=lambda: ["map_server", "lidar", "scan_matcher", "amcl", "planner", "controller", "uart_reader", "i2c_writer"],
        description="services to run, in start order (stopped in reverse)",
    )
    bus: BusConfig = Field(default_factory=BusConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    systemd: SystemdConfig = Field(default_factory=SystemdConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    mcu: McuConfig = Field(default_factory=McuConfig)
    slam: SlamConfig = Field(default_factory=SlamConfig)
    amcl: AmclConfig = Field(default_factory=AmclConfig)
    map_server: MapServerConfig = Field(default_factory=MapServerConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    sim: SimConfig | None = Field(None, description="present only in simulation")


def config_from_dict(data: Any, source: str = "<config>") -> AmrdConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, [f"<root>: must be a mapping, got {type(data).__name__}"])
    try:
        return AmrdConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, format_validation_error(exc)) from None


def load_config(path: str | os.PathLike[str]) -> AmrdConfig:
    source = os.fspath(path)
    try:
        with open(source, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ConfigError(source, ["file not found"]) from None
    except OSError as exc:
        raise ConfigError(source, [f"cannot read: {exc.strerror}"]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(source, [f"malformed YAML{where}: {getattr(exc, 'problem', exc)}"]) from None
    return config_from_dict(data, source)


__all__ = ["AmrdConfig", "ConfigError", "Section", "Field", "config_from_dict", "load_config"]
