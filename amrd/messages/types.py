"""The bus messages shared between services (see docs/architecture.md for the topics).

Conventions: ``stamp`` is seconds on the daemon's ``Clock`` (sim time in simulation); angles are
radians, counter-clockwise, 0 along the frame's x axis; lengths in metres; frames follow REP 105
(map, odom, base_link, laser).
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np

from ..protocol.uart_frames import FrameError, check_decoded_values
from .base import Array, Message, NonFinite, message

F32_1D = Annotated[np.ndarray, Array("float32", ndim=1)]
F64_1D = Annotated[np.ndarray, Array("float64", ndim=1)]
COV3 = Annotated[np.ndarray, Array("float64", shape=(3, 3))]


def _check_same_length(name: str, *arrays: np.ndarray) -> None:
    # a plain loop, not any(genexpr): this runs on every scan decode, where a generator's frame
    # costs about 10 us with the cold caches of a 15-20 Hz topic
    n = len(arrays[0])
    for a in arrays:
        if len(a) != n:
            raise ValueError(f"{name}: per-point arrays differ in length {[len(a) for a in arrays]}")


@message("amrd/LaserScan", 1)
class LaserScan(Message):
    """One revolution in the laser frame, valid points only, sorted by angle.

    ``time_offset[i]`` is the time of point i relative to ``stamp`` (the revolution start), so
    a consumer can de-skew for the robot's motion during the sweep. ``quality`` is on the
    RPLIDAR SDK's 0..255 scale (the raw 6-bit quality x 4; capsule modes carry none and report
    188 for every valid point, as the SDK does).
    """

    stamp: float
    frame_id: str = "laser"
    angle: F32_1D
    range: F32_1D
    quality: Annotated[np.ndarray, Array("uint8", ndim=1)]
    time_offset: F32_1D
    range_min: float = 0.2
    range_max: float = 25.0
    scan_time: float = 0.0  # duration of the revolution (s)

    def __post_init__(self) -> None:
        _check_same_length("LaserScan", self.angle, self.range, self.quality, self.time_offset)


@message("amrd/Pose", 1)
class Pose(Message):
    """A pose of ``child_frame_id`` in ``frame_id`` with a 3x3 covariance over (x, y, theta)."""

    stamp: float
    frame_id: str
    child_frame_id: str = "base_link"
    x: float
    y: float
    theta: float
    covariance: COV3 = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.covariance is None:
            self.covariance = np.zeros((3, 3))

    @property
    def xyt(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


@message("amrd/Transform", 1)
class Transform(Message):
    """Rigid transform parent -> child (e.g. map -> odom)."""

    stamp: float
    parent: str
    child: str
    x: float
    y: float
    theta: float

    @property
    def xyt(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.theta)


@message("amrd/OccupancyGrid", 1)
class OccupancyGridMsg(Message):
    """ROS-style occupancy: int8 row-major, row 0 at the map origin (bottom of the image);
    -1 unknown, 0..100 occupancy probability in percent."""

    stamp: float
    frame_id: str = "map"
    resolution: float
    origin_x: float
    origin_y: float
    origin_yaw: float = 0.0
    data: Annotated[np.ndarray, Array("int8", ndim=2)]
    name: str = ""


@message("amrd/Path", 1)
class Path(Message):
    """Planned path, ``points`` is N x 2 in ``frame_id``; ``goal_theta`` NaN-free (None = any)."""

    stamp: float
    frame_id: str = "map"
    points: Annotated[np.ndarray, Array("float64", ndim=2, shape=(None, 2))]
    goal_id: int = 0
    goal_theta: float | None = None


@message("amrd/TrackerTarget", 1)
class TrackerTarget(Message):
    stamp: float
    frame_id: str = "map"
    x: float
    y: float
    index: int
    final: bool
    goal_id: int = 0


@message("amrd/WheelCommand", 1)
class WheelCommand(Message):
    """Duty cycles in percent, signed (negative = reverse), per wheel. On ``cmd/wheels`` it is
    what the i2c_writer wrote (monitoring); a remote ``cmd/wheels`` drives the robot only when
    ``arbiter.accept_wheel_commands`` is on."""

    stamp: float
    dc_right: float
    dc_left: float
    enabled: bool = True
    reason: str = ""


@message("amrd/VelocityCommand", 1)
class VelocityCommand(Message):
    """A body velocity command on the motor path (as Nav2's ``cmd_vel``): ``v_mps`` forward,
    ``omega_radps`` counter-clockwise. ``source`` is who asked for it (``nav``, ``teleop``,
    ``wheels``, ``stop``); ``enabled=False`` is a stop, with ``reason`` saying why. Duty cycles
    exist only inside the i2c_writer (docs/architecture.md, the command chain). ``path_stamp``: a
    nav command's plan, the stamp of the ``path`` message it follows (the navigator's recovery
    commands: the stamp of the withdrawal, the empty path); 0 when none. The arbiter refuses a
    nav command of a path older than the newest one published: a withdrawn plan never drives."""

    stamp: float
    v_mps: float
    omega_radps: float
    source: str = "nav"
    goal_id: int = 0
    enabled: bool = True
    reason: str = ""
    path_stamp: float = 0.0

    SOURCES = ("nav", "teleop", "wheels", "stop")

    @classmethod
    def halt(cls, stamp: float, reason: str, *, source: str = "stop", goal_id: int = 0,
             path_stamp: float = 0.0) -> VelocityCommand:
        """A stop: zero velocity, ``enabled=False``, ``reason`` saying why (every stage of the
        command chain sends one when it cannot pass a motion on)."""
        return cls(stamp=stamp, v_mps=0.0, omega_radps=0.0, source=source, goal_id=goal_id, enabled=False, reason=reason,
                   path_stamp=path_stamp)

    def __post_init__(self) -> None:
        if self.source not in self.SOURCES:
            raise ValueError(f"VelocityCommand.source must be one of {', '.join(self.SOURCES)}, got {self.source!r}")
        for name in ("stamp", "v_mps", "omega_radps", "path_stamp"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"VelocityCommand.{name} must be finite, got {getattr(self, name)!r}")


@message("amrd/ArbiterState", 1)
class ArbiterState(Message):
    """What the arbiter passes on (topic ``arbiter/state``): the active source (``nav``,
    ``teleop``, ``stop`` or ``none``), whether the stop is latched and why."""

    stamp: float
    source: str
    stop_latched: bool = False
    stop_reason: str = ""
    v_mps: float = 0.0
    omega_radps: float = 0.0


@message("amrd/CollisionState", 1)
class CollisionState(Message):
    """The collision monitor's judgement (topic ``collision_monitor/state``): ``state`` clear,
    slowing or stopped; ``zone`` the zone that acted (``none``, ``slowdown``, ``approach``,
    ``stop``, ``blind``); the closest scan point in ``base_link`` and its distance from the
    footprint; ``scale`` applied to the command; ``time_to_collision_s`` along the commanded arc
    (inf when none within the look-ahead); ``source`` and ``goal_id`` of the command judged (the
    navigator learns from them that the monitor holds its goal)."""

    stamp: float
    state: str
    zone: str = "none"
    closest_x_m: Annotated[float, NonFinite] = math.nan
    closest_y_m: Annotated[float, NonFinite] = math.nan
    closest_distance_m: Annotated[float, NonFinite] = math.inf
    scale: float = 1.0
    time_to_collision_s: Annotated[float, NonFinite] = math.inf
    reason: str = ""
    source: str = ""
    goal_id: int = 0

    STATES = ("clear", "slowing", "stopped")
    ZONES = ("none", "slowdown", "approach", "stop", "blind")

    def __post_init__(self) -> None:
        if self.state not in self.STATES:
            raise ValueError(f"CollisionState.state must be one of {', '.join(self.STATES)}, got {self.state!r}")
        if self.zone not in self.ZONES:
            raise ValueError(f"CollisionState.zone must be one of {', '.join(self.ZONES)}, got {self.zone!r}")


@message("amrd/KeyboardCommand", 1)
class KeyboardCommand(Message):
    """Seed §3.1.1: linear and angular commands, each -1, 0 or 1."""

    stamp: float
    linear: int
    angular: int

    def __post_init__(self) -> None:
        for name in ("linear", "angular"):
            if getattr(self, name) not in (-1, 0, 1):
                raise ValueError(f"{name} must be -1, 0 or 1, got {getattr(self, name)!r}")


def _mcu_feedback_from_v1(obj: dict[str, Any]) -> dict[str, Any]:
    """A recorded McuFeedback v1 (one frame a message, on ``mcu/feedback/<name>``) as v2: a
    message holding that one frame."""
    name, values = obj["name"], obj["values"]
    if not isinstance(name, str):
        raise ValueError(f"name must be a string, got {name!r}")
    return {"_s": obj["_s"], "_v": 2, "stamp": obj.get("stamp"), "frames": {name: values}}


@message("amrd/McuFeedback", 2, upgrades={1: _mcu_feedback_from_v1})
class McuFeedback(Message):
    """The MCU's UART feedback frames (seed Table 3.2) that one read of the port brought, as one
    message (topic ``mcu/feedback``): ``frames`` maps a frame's name to its values by field name,
    ``{"omega_wheels": {"omega_right": 1.2, "omega_left": 1.1}, "enable": {"lrb": True, ...}, ...}``
    (names and fields in ``amrd.protocol.uart_frames``). The MCU sends all its frames back to back
    each feedback period, so a message is normally the whole round; a frame that the MCU skipped,
    or that the line lost or corrupted, is absent. ``stamp`` is the read's time. Every frame is
    checked on construction and decode: its name known, exactly its fields, each of its kind."""

    stamp: float
    frames: dict[str, Any]

    def __post_init__(self) -> None:
        for name, values in self.frames.items():
            try:
                check_decoded_values(name, values)
            except FrameError as exc:
                raise ValueError(f"McuFeedback.frames: {exc}") from None

    def frame(self, name: str) -> dict[str, Any] | None:
        """The values of frame ``name`` (``omega_wheels``, ``enable``, ...), None when absent."""
        values = self.frames.get(name)
        return values if isinstance(values, dict) else None


@message("amrd/Health", 1)
class Health(Message):
    stamp: float
    service: str
    state: str  # starting, running, restarting, stopped, failed, degraded
    restarts: int = 0
    last_error: str = ""
    counters: dict[str, Any] = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.counters is None:
            self.counters = {}


@message("amrd/ParticleCloud", 1)
class ParticleCloud(Message):
    stamp: float
    frame_id: str = "map"
    poses: Annotated[np.ndarray, Array("float32", ndim=2, shape=(None, 3))]
    weights: F32_1D


@message("amrd/SimTruth", 1)
class SimTruth(Message):
    """Ground truth from the simulator, for evaluation only (no navigation service reads it)."""

    stamp: float
    x: float
    y: float
    theta: float
    v: float
    omega: float
    wheel_omega_right: float
    wheel_omega_left: float
    collision: bool = False
    # the scenario's obstacles present now, one row (index, kind 0 box / 1 disc / 2 person, x, y,
    # theta, length, width; a disc's length and width are its diameter); None without a scenario.
    # An added optional field: decoders of before ignore it, payloads of before decode to None.
    obstacles: Annotated[np.ndarray, Array("float64", ndim=2, shape=(None, 7))] | None = None


@message("amrd/TrackingStatus", 1)
class TrackingStatus(Message):
    """The controller's view of the path it tracks (topic ``controller/status``): ``state`` is
    idle, active, reached, failed or aborted; ``reason`` says why driving is held or ended. Only
    the navigator turns it into the goal's lifecycle (``nav/status``)."""

    stamp: float
    goal_id: int
    state: str
    distance_left_m: float = 0.0
    speed_mps: float = 0.0
    reason: str = ""

    STATES = ("idle", "active", "reached", "failed", "aborted")

    def __post_init__(self) -> None:
        if self.state not in self.STATES:
            raise ValueError(f"TrackingStatus.state must be one of {', '.join(self.STATES)}, got {self.state!r}")


#: The goal lifecycle (navigator): ``accepted -> planning -> driving <-> blocked / replanning / recovering ->
#: succeeded | failed(reason) | cancelled``; ``idle`` before the first goal.
NAV_STATES = ("idle", "accepted", "planning", "driving", "blocked", "replanning", "recovering", "succeeded", "failed",
              "cancelled")
NAV_FINAL_STATES = ("succeeded", "failed", "cancelled")


def _check_nav_state(cls: str, state: str) -> None:
    if state not in NAV_STATES:
        raise ValueError(f"{cls}.state must be one of {', '.join(NAV_STATES)}, got {state!r}")


#: NavStatus version 1 was the controller's tracking state (TrackingStatus's states today)
_V1_NAV_STATES = {"idle": "idle", "active": "driving", "reached": "succeeded", "failed": "failed", "aborted": "cancelled"}


def _nav_status_from_v1(obj: dict[str, Any]) -> dict[str, Any]:
    """A recorded NavStatus v1 (before the navigator owned the goal) as v2: its tracking state as
    the lifecycle state, ``speed_mps`` dropped."""
    state = obj["state"]
    if state not in _V1_NAV_STATES:
        raise ValueError(f"state {state!r} is none of the version 1 states {', '.join(_V1_NAV_STATES)}")
    return {"_s": obj["_s"], "_v": 2, "stamp": obj.get("stamp"), "goal_id": obj.get("goal_id"),
            "state": _V1_NAV_STATES[state], "reason": obj.get("reason", ""),
            "distance_left_m": obj.get("distance_left_m", 0.0)}


@message("amrd/NavStatus", 2, upgrades={1: _nav_status_from_v1})
class NavStatus(Message):
    """One transition of a goal's lifecycle (navigator, topic ``nav/status``, published at every
    transition). ``reason`` says why a goal failed (``blocked``, ``no_path``, ``pose_lost``, ...)
    or why it is held; ``detail`` is the sentence behind it."""

    stamp: float
    goal_id: int
    state: str
    previous: str = ""
    reason: str = ""
    detail: str = ""
    distance_left_m: float = 0.0
    elapsed_s: float = 0.0
    replans: int = 0

    STATES = NAV_STATES
    FINAL = NAV_FINAL_STATES

    def __post_init__(self) -> None:
        _check_nav_state("NavStatus", self.state)
        if self.previous:
            _check_nav_state("NavStatus", self.previous)

    @property
    def final(self) -> bool:
        return self.state in NAV_FINAL_STATES


@message("amrd/NavFeedback", 1)
class NavFeedback(Message):
    """Progress of the active goal (navigator, topic ``nav/feedback``, at ``navigator.feedback_rate_hz``)."""

    stamp: float
    goal_id: int
    state: str
    distance_left_m: float
    elapsed_s: float
    speed_mps: float = 0.0
    replans: int = 0
    blocked_s: float = 0.0

    def __post_init__(self) -> None:
        _check_nav_state("NavFeedback", self.state)


@message("amrd/Clock", 1)
class ClockTick(Message):
    """The time of a recording being replayed (topic ``clock``, from ``amrd replay``; ROS's
    ``/clock``): ``stamp`` is the recorded daemon's clock now, advancing ``rate`` recorded seconds
    per wall second. A daemon run with ``--recorded-clock`` follows it."""

    stamp: float
    rate: float = 1.0

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ValueError(f"ClockTick.rate must be > 0, got {self.rate!r}")
