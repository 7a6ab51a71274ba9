"""The requests and replies of the daemon's queryables (``ros2 service`` types), a message each.

A queryable is declared with its request type (``bus.declare_queryable(topic, handler,
request=GoalRequest)``): the bus decodes every request with the message codec before the handler
runs, so a handler gets a checked, typed request, and a malformed one is answered by the bus with
a ``Refusal`` (``reason`` ``bad_request`` | ``not_a_number``, ``field`` the request field, ``error``
``"<topic>: <schema>.<field>: ..."``). The service keeps running; the bus counts it in ``bad_requests``.

Wire: a typed client sends ``request.to_wire()`` (with the ``_s``/``_v`` header); a plain map
without the header (``amrctl call goal '{"op": "status"}'``, scripts, clients from before these
types) is read as the queryable's request, so old clients keep working. Unknown keys are refused.
Replies: a handler returns its reply message; the bus sends ``reply.to_wire()`` with ``"ok":
true`` (the same keys and values as the plain maps of before, so old clients read them as they
did). A refusal is one typed message for every queryable, ``Refusal`` (``"ok": false``, ``error``,
``reason``, the request ``field`` at fault, ``detail``).
``amrd.client`` decodes a reply with its type (header optional, unknown keys ignored, so a newer
daemon's added field does not break an older client).

``QUERIES`` lists every queryable of the daemon with its request and reply types: a new
queryable adds both here and passes the request type to ``declare_queryable``.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Annotated, Any

import numpy as np

from .base import DecodeError, Message, NonFinite, message

#: ``goal`` operations, ``cmd/stop`` operations
GOAL_OPS = ("set", "cancel", "status")
STOP_OPS = ("status", "engage", "release")

#: A map's name (``map/load``, ``map/save``): a plain file stem, never a path, so a saved map can
#: be loaded by the same name.
MAP_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _field_error(field: str, text: str) -> DecodeError:
    """A request's own check that failed, naming its field (``from_wire`` adds the schema)."""
    return DecodeError(text, field=field)


def _check_map_name(name: str) -> None:
    if not MAP_NAME.match(name):
        raise _field_error("name", f"name must be 1-64 letters, digits, '_', '-', '.' starting with a letter or digit "
                         f"(a map of the map folders, never a path), got {name!r}")


@message("amrd/GoalRequest", 1, request=True)
class GoalRequest(Message):
    """``goal`` (navigator): ``set`` a goal at (x, y) in the map frame, optionally with a final
    heading ``theta``; ``cancel`` the active goal; ``status`` of the newest goal."""

    op: str
    x: float | None = None
    y: float | None = None
    theta: float | None = None

    def __post_init__(self) -> None:
        if self.op not in GOAL_OPS:
            raise _field_error("op", f"op must be {', '.join(GOAL_OPS)}, got {self.op!r}")
        if self.op == "set" and (self.x is None or self.y is None):
            raise _field_error("x" if self.x is None else "y", f"a goal needs numbers x and y, got x={self.x!r}, y={self.y!r}")


@message("amrd/PlanRequest", 1, request=True)
class PlanRequest(Message):
    """``plan`` (planner): a path from ``start`` to ``goal`` (map frame, m), on the static map
    or with the obstacle layer (``use_obstacles``); ``goal_id`` only labels the log line."""

    start: tuple[float, float]
    goal: tuple[float, float]
    use_obstacles: bool = False
    goal_id: int | None = None


@message("amrd/MapRequest", 1, request=True)
class MapRequest(Message):
    """``map`` (map_server): the current map, its encoded ``OccupancyGrid`` under ``map``."""


@message("amrd/MapListRequest", 1, request=True)
class MapListRequest(Message):
    """``map/list`` (map_server): the maps ``map/load`` accepts by name."""


@message("amrd/MapLoadRequest", 1, request=True)
class MapLoadRequest(Message):
    """``map/load`` (map_server): switch to the map ``name`` of the map folders (never a path;
    a trailing ``.yaml`` is dropped)."""

    name: str

    def __post_init__(self) -> None:
        self.name = self.name.removesuffix(".yaml")
        _check_map_name(self.name)


@message("amrd/MapSaveRequest", 1, request=True)
class MapSaveRequest(Message):
    """``map/save`` (scan_matcher, mapping mode): write ``name``.pgm + ``name``.yaml."""

    name: str

    def __post_init__(self) -> None:
        _check_map_name(self.name)


@message("amrd/InitialPoseRequest", 1, request=True)
class InitialPoseRequest(Message):
    """``amcl/initial_pose``: the particles around (x, y, theta) with covariance ``cov`` (9
    numbers, row-major 3x3 over x, y, theta; absent: ``amcl.initial_pose``'s)."""

    x: float
    y: float
    theta: float
    cov: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.cov is not None and len(self.cov) != 9:
            raise _field_error("cov", f"cov must be 9 numbers (3x3 row-major), got {len(self.cov)}")


@message("amrd/GlobalLocalizationRequest", 1, request=True)
class GlobalLocalizationRequest(Message):
    """``amcl/global_localization``: scatter the particles over the free map (no fields)."""


@message("amrd/StopRequest", 1, request=True)
class StopRequest(Message):
    """``cmd/stop`` (arbiter): ``engage`` the latched stop (with ``reason``), ``release`` it, or
    its ``status``."""

    op: str = "status"
    reason: str = ""

    def __post_init__(self) -> None:
        if self.op not in STOP_OPS:
            raise _field_error("op", f"op must be {', '.join(STOP_OPS)}, got {self.op!r}")


@message("amrd/StatusRequest", 1, request=True)
class StatusRequest(Message):
    """``status`` (daemon): every service's health, or only ``service``'s."""

    service: str | None = None


# --- replies -----------------------------------------------------------------------------------

@message("amrd/GoalReply", 1, reply=True)
class GoalReply(Message):
    """``goal``: to ``set`` the goal's id, its first plan (``points`` is the count), ``state``; to
    ``cancel`` whether a goal was ``cancelled``; to ``status`` the newest goal (``goal`` is [x, y,
    theta or None]; ``goal_id`` None before the first), ``has_map``, ``has_pose``."""

    goal_id: int | None = None
    state: str = "idle"
    goal: list[Any] | None = None
    path_length_m: float | None = None
    planning_time_s: float | None = None
    points: int | None = None
    goal_snapped: bool | None = None
    start_snapped: bool | None = None
    clearance: str | None = None
    cancelled: bool | None = None
    has_map: bool | None = None
    has_pose: bool | None = None
    reason: str | None = None
    detail: str | None = None
    distance_left_m: Annotated[float, NonFinite] | None = None
    elapsed_s: float | None = None
    replans: int | None = None
    blocked_s: float | None = None


@message("amrd/PlanReply", 1, reply=True)
class PlanReply(Message):
    """``plan``: the path (``points`` N x 2, map frame) from the snapped start to ``goal``, on
    ``map`` (``map_key``: ``amrd.maps.convert.grid_msg_key``, so a caller can tell an older map's
    path), with the obstacle layer when ``used_obstacles`` (``obstacle_age_s`` old)."""

    points: list[Any]
    path_length_m: float
    planning_time_s: float
    goal: tuple[float, float]
    goal_snapped: bool
    start_snapped: bool
    clearance: str
    used_obstacles: bool
    obstacle_age_s: float | None = None
    map: str = ""
    map_key: list[Any] | None = None

    def points_array(self) -> np.ndarray:
        return np.asarray(self.points, dtype=np.float64).reshape(-1, 2)


@dataclasses.dataclass(kw_only=True)
class _GridGeometry(Message):
    """The fields every map reply shares: the grid's size (cells), resolution (m per cell) and
    origin (x, y, yaw of cell (0, 0) in the map frame)."""

    width: int
    height: int
    resolution: float
    origin: tuple[float, float, float]


@message("amrd/MapReply", 1, reply=True)
class MapReply(_GridGeometry):
    """``map``: the served map, its encoded ``OccupancyGrid`` message under ``map``."""

    map: bytes
    name: str


@message("amrd/MapListReply", 1, reply=True)
class MapListReply(Message):
    """``map/list``: the current map and the loadable ones, rows ``{"name", "file"}``."""

    current: str
    current_file: str
    maps: list[Any]


@message("amrd/MapLoadReply", 1, reply=True)
class MapLoadReply(_GridGeometry):
    """``map/load``: the map now served."""

    name: str
    file: str


@message("amrd/MapSaveReply", 1, reply=True)
class MapSaveReply(_GridGeometry):
    """``map/save``: the YAML file written (its image beside it) and the grid's size."""

    yaml: str


@message("amrd/Done", 1, reply=True)
class Done(Message):
    """The reply of a request that has nothing to report but its success (``amcl/initial_pose``,
    ``amcl/global_localization``)."""


@message("amrd/StopReply", 1, reply=True)
class StopReply(Message):
    """``cmd/stop``: whether the stop is latched, why, and the arbiter's active source."""

    stop_latched: bool
    reason: str
    source: str


@message("amrd/StatusReply", 1, reply=True)
class StatusReply(Message):
    """``status``: the daemon's state and every (or the asked) service's health, with the bus's
    subscription and queryable counters."""

    robot_id: str
    pid: int
    state: str
    uptime_s: float
    services: dict[str, Any]
    daemon: dict[str, Any]
    subscriptions: list[Any]
    queryables: list[Any]


@message("amrd/Refusal", 1, reply=True)
class Refusal(Message):
    """Every queryable's "no": sent with ``"ok": false`` instead of the queryable's reply.

    ``error`` is the one line for a person; ``reason`` the word a program branches on:
    ``bad_request`` / ``not_a_number`` (the request did not decode: ``field`` names the request
    field at fault), ``busy``, ``shutting_down``, ``stopped``, ``internal_error`` (the bus), or
    the server's own (the planner's ``off_map``, ``in_obstacle``, ``no_path``, ...; the
    navigator's ``no_pose``, ``stale_pose``, ``no_planner``; ``not_mapping``, ``no_map``,
    ``write_failed``, ``no_such_map``, ``bad_map``, ``no_such_service``, ``amcl_error``).
    ``detail`` holds what else the server says (``map/load``: ``kept``, the map still served).
    ``amrd.client`` raises it as ``RequestFailed`` (``.refusal``, ``.reason``, ``.field``)."""

    error: str
    reason: str = "refused"
    field: str | None = None
    detail: dict[str, Any] | None = None

    @classmethod
    def of(cls, reply: dict[str, Any]) -> Refusal:
        """The refusal an ``ok: false`` reply map holds: decoded when it carries the header, else
        (a plain map of an untyped handler or an older daemon) its ``error``/``reason``/``field``
        with every other key under ``detail``; never raises."""
        if reply.get("_s") == cls._schema:
            try:
                return cls.from_wire(reply)
            except DecodeError as exc:
                return cls(error=f"a malformed refusal: {exc}", reason="malformed_refusal")
        extra = {k: v for k, v in reply.items() if k not in ("ok", "error", "reason", "field", "detail", "_s", "_v")}
        given = reply.get("detail")
        detail: dict[str, Any] = given if isinstance(given, dict) else {}
        field = reply.get("field")
        return cls(error=str(reply.get("error") or "refused without a reason"), reason=str(reply.get("reason") or "refused"),
                   field=field if isinstance(field, str) else None, detail={**detail, **extra} or None)

    def to_reply(self) -> dict[str, Any]:
        """The wire map a queryable sends: this refusal with ``"ok": false``."""
        return {**self.to_wire(), "ok": False}


#: Every queryable of the daemon: its request and reply types (the server named in each docstring).
QUERIES: dict[str, tuple[type[Message], type[Message]]] = {
    "goal": (GoalRequest, GoalReply),
    "plan": (PlanRequest, PlanReply),
    "map": (MapRequest, MapReply),
    "map/list": (MapListRequest, MapListReply),
    "map/load": (MapLoadRequest, MapLoadReply),
    "map/save": (MapSaveRequest, MapSaveReply),
    "amcl/initial_pose": (InitialPoseRequest, Done),
    "amcl/global_localization": (GlobalLocalizationRequest, Done),
    "cmd/stop": (StopRequest, StopReply),
    "status": (StatusRequest, StatusReply),
}
