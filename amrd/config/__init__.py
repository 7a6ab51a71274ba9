"""One typed definition of every parameter, with its default and unit.

``load_config(path)`` reads YAML, refuses unknown keys, wrong types and out-of-range values with
one message per problem naming the key path (``tracker.threshold_m: must be > 0, got -1``).
Each section lives in its own module, next to the chapter of the seed it configures.
"""

from __future__ import annotations

import os
import re
from typing import Any

import yaml
from pydantic import field_validator, model_validator

from .allocator import AllocatorConfig
from .amcl import AmclConfig
from .arbiter import ArbiterConfig
from .base import ConfigError, Field, Section, ValidationError, format_validation_error
from .collision_monitor import CollisionMonitorConfig
from .core import BusConfig, LoggingConfig, SupervisorConfig, SystemdConfig
from .costmap import CostmapConfig
from .lidar import LidarConfig
from .mcu import McuConfig
from .nav import ControllerConfig, MapServerConfig, PlannerConfig, TrackerConfig
from .navigator import NavigatorConfig
from .recorder import RecorderConfig
from .robot import RobotConfig
from .sim import SimConfig
from .slam import SlamConfig
from .viewer import ViewerConfig


class AmrdConfig(Section):
    robot_id: str = Field("amr1", pattern=r"^[A-Za-z0-9_-]+$", description="robot name, the second key segment")
    services: list[str] = Field(
        default_factory=lambda: ["map_server", "lidar", "scan_matcher", "amcl", "costmap", "planner", "navigator", "controller", "arbiter",
                                 "collision_monitor", "uart_reader", "i2c_writer"],
        description="services to run, in start order (stopped in reverse)",
    )
    bus: BusConfig = Field(default_factory=BusConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    supervisor: SupervisorConfig = Field(default_factory=SupervisorConfig)
    systemd: SystemdConfig = Field(default_factory=SystemdConfig)
    allocator: AllocatorConfig = Field(default_factory=AllocatorConfig)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    lidar: LidarConfig = Field(default_factory=LidarConfig)
    mcu: McuConfig = Field(default_factory=McuConfig)
    slam: SlamConfig = Field(default_factory=SlamConfig)
    amcl: AmclConfig = Field(default_factory=AmclConfig)
    map_server: MapServerConfig = Field(default_factory=MapServerConfig)
    planner: PlannerConfig = Field(default_factory=PlannerConfig)
    navigator: NavigatorConfig = Field(default_factory=NavigatorConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    controller: ControllerConfig = Field(default_factory=ControllerConfig)
    costmap: CostmapConfig = Field(default_factory=CostmapConfig)
    arbiter: ArbiterConfig = Field(default_factory=ArbiterConfig)
    collision_monitor: CollisionMonitorConfig = Field(default_factory=CollisionMonitorConfig)
    recorder: RecorderConfig = Field(default_factory=RecorderConfig)
    viewer: ViewerConfig = Field(default_factory=ViewerConfig)
    sim: SimConfig | None = Field(None, description="present only in simulation")

    @field_validator("services")
    @classmethod
    def _known_services(cls, names: list[str]) -> list[str]:
        from amrd.services import REGISTRY  # a plain dict; importing it imports no service

        unknown = [n for n in names if n not in REGISTRY]
        if unknown:
            raise ValueError(f"unknown service {unknown[0]!r}; known services: {', '.join(sorted(REGISTRY))}")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"service {dup[0]!r} is listed more than once")
        return names

    @model_validator(mode="after")
    def _limits_within_the_robot(self) -> AmrdConfig:
        c, r = self.controller, self.robot
        if c.max_linear_speed_mps > r.max_linear_speed_mps:
            raise ValueError(f"controller.max_linear_speed_mps {c.max_linear_speed_mps:g} is above the robot's top speed "
                             f"robot.max_linear_speed_mps {r.max_linear_speed_mps:g}")
        if c.max_angular_speed_radps > r.max_angular_speed_radps:
            raise ValueError(f"controller.max_angular_speed_radps {c.max_angular_speed_radps:g} is above the robot's top turn rate "
                             f"robot.max_angular_speed_radps {r.max_angular_speed_radps:g}")
        if self.mcu.control_mode == "mcu" and c.law != "seed_p":
            raise ValueError(f"controller.law {c.law!r} needs mcu.control_mode 'computer': in 'mcu' mode the MCU runs the seed's "
                             "controller (seed_p) itself")
        return self


class _ConfigLoader(yaml.SafeLoader):
    """SafeLoader that also reads ``1e-3`` / ``5E+2`` as floats.

    PyYAML follows YAML 1.1, where a float needs a dot (``1.0e-3``); ``1e-3`` would become the
    string '1e-3' and be refused as "must be a number", which surprises everyone who writes a
    config by hand. YAML 1.2 (and every other YAML library) reads it as a float.
    """


_ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                 |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                 |\.[0-9_]+(?:[eE][-+][0-9]+)?
                 |[-+]?\.(?:inf|Inf|INF)
                 |\.(?:nan|NaN|NAN))$""", re.X),
    list("-+0123456789."),
)


def config_from_dict(data: Any, source: str = "<config>") -> AmrdConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(source, [f"<root>: must be a mapping, got {type(data).__name__}"])
    try:
        return AmrdConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(source, format_validation_error(exc, AmrdConfig)) from None


def read_yaml(path: str | os.PathLike[str], source: str) -> Any:
    """The YAML document at ``path`` (config and scenario files: YAML 1.2 booleans, no Python
    tags); ``ConfigError`` naming ``source`` when it cannot be read or parsed."""
    try:
        with open(path, encoding="utf-8") as fh:
            return yaml.load(fh, Loader=_ConfigLoader)  # noqa: S506 - a SafeLoader subclass
    except FileNotFoundError:
        raise ConfigError(source, ["file not found"]) from None
    except OSError as exc:
        raise ConfigError(source, [f"cannot read: {exc.strerror}"]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(source, [f"malformed YAML{where}: {getattr(exc, 'problem', exc)}"]) from None


def load_config(path: str | os.PathLike[str]) -> AmrdConfig:
    from ..paths import resolve_data_path

    source = os.fspath(path)
    # a shipped config (etc/amrd.yaml) is found from any directory; errors name what was given
    return config_from_dict(read_yaml(resolve_data_path(source), source), source)


def dump_config(config: AmrdConfig) -> str:
    """The resolved config as YAML (every default filled in), as ``amrd check-config`` prints it."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False, default_flow_style=False)


__all__ = ["AmrdConfig", "BusConfig", "ConfigError", "Section", "Field", "config_from_dict", "dump_config", "load_config"]
