"""The LiDAR driver interface (in the manner of python-can's ``BusABC`` and its interface names).

A driver runs one device and yields one ``LaserScan`` per revolution in the robot's convention
(laser frame, counter-clockwise radians, valid points only, sorted by angle, stamped from the
daemon's Clock); it reconnects on its own when the device vanishes and raises ``LidarHealthError``
or ``LidarModeError`` when it cannot go on (the ``lidar`` service reports them and retries after
``lidar.health_retry_s``). ``status`` is what the service puts in its health.

``open_lidar(config, clock)`` builds the driver that ``lidar.driver`` names:

  ``rplidar``        ``amrd.drivers.rplidar.RPLidarDriver`` (Slamtec A-series over a serial port)

or any ``package.module:Class`` (a driver outside this repository). Adding a model: subclass
``LidarDriver`` with the constructor ``(config: LidarConfig, clock: Clock, *, log=None)``,
implement ``scans()`` and ``close()`` (and ``warm_up()`` when it has kernels to compile), and
add its name to ``LIDAR_DRIVERS``.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
from collections.abc import AsyncGenerator
from typing import Any

from ..clock import Clock
from ..config.lidar import LidarConfig
from ..messages import LaserScan

#: Driver names accepted by ``lidar.driver``, and the class each one loads (imported on use).
LIDAR_DRIVERS: dict[str, str] = {
    "rplidar": "amrd.drivers.rplidar:RPLidarDriver",
}


class LidarError(Exception):
    """Base of the drivers' errors."""


class LidarTimeout(LidarError):
    """The device did not answer (or stopped streaming) in time."""


class LidarHealthError(LidarError):
    """The device reports an error it could not be reset out of."""


class LidarModeError(LidarError):
    """The configured scan mode does not exist on this device (a configuration problem)."""


@dataclasses.dataclass
class LidarStatus:
    """What a driver knows about its device and link; the service publishes it in its health."""

    state: str = "disconnected"  # disconnected, connecting, resetting, starting, scanning, health_error, mode_error, closed
    model: str = ""
    firmware: str = ""
    hardware: int = -1
    serial: str = ""
    health: str = ""
    health_code: int = 0
    mode: str = ""
    revolutions: int = 0
    points: int = 0
    good_packets: int = 0
    bad_packets: int = 0
    discarded_bytes: int = 0
    short_revolutions: int = 0
    reconnects: int = 0  # sessions that resumed scanning after the link was lost
    link_losses: int = 0  # sessions that ended because the device vanished or went silent
    open_failures: int = 0  # attempts to open the port that failed (device absent)
    resets: int = 0
    rate_hz: float = 0.0
    last_error: str = ""

    def counters(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class LidarDriver(abc.ABC):
    """One LiDAR device. ``scans()`` is an async generator; closing it (or ``close()``) stops
    the device (motor off) and releases the port."""

    def __init__(self, config: LidarConfig, clock: Clock, *, log: Any = None) -> None:
        self.config = config
        self.clock = clock
        self.log = log
        self.status = LidarStatus()

    @abc.abstractmethod
    def scans(self) -> AsyncGenerator[LaserScan, None]:
        """Run the device and yield one scan per revolution until closed."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop the device and release it; idempotent."""

    @staticmethod  # noqa: B027 - an optional hook, empty by default
    def warm_up() -> None:
        """Compile (or load from the numba cache) the driver's kernels; the service calls it in a
        thread before READY=1, so compilation never blocks the loop."""


def driver_class(name: str) -> type[LidarDriver]:
    """The class a ``lidar.driver`` value names; ``ValueError`` naming what is wrong."""
    target = LIDAR_DRIVERS.get(name, name)
    module_name, sep, class_name = target.partition(":")
    if not sep or not module_name or not class_name:
        raise ValueError(f"lidar.driver: unknown driver {name!r}; expected one of {sorted(LIDAR_DRIVERS)} "
                         "or 'package.module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"lidar.driver {name!r}: cannot import {module_name}: {exc}") from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, LidarDriver)):
        raise ValueError(f"lidar.driver {name!r}: {target} is not a LidarDriver subclass")
    return cls


def open_lidar(config: LidarConfig, clock: Clock, *, log: Any = None) -> LidarDriver:
    """The driver ``config.driver`` names, for the device at ``config.port``."""
    return driver_class(config.driver)(config, clock, log=log)
