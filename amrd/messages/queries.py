"""The requests of the daemon's queryables (``ros2 service`` requests), one message each.

A queryable is declared with its request type (``bus.declare_queryable(topic, handler,
request=GoalRequest)``): the bus decodes every request with the message codec before the handler
runs, so a handler gets a checked, typed request, and a malformed one is answered by the bus with
``{"ok": false, "reason": "bad_request" | "not_a_number", "error": "<topic>: <schema>.<field>:
..."}`` naming the field. The service keeps running; the bus counts it in ``bad_requests``.

Wire: a typed client sends ``request.to_wire()`` (with the ``_s``/``_v`` header); a plain map
without the header (``amrctl call goal '{"op": "status"}'``, scripts, clients from before these
types) is read as the queryable's request, so old clients keep working. Unknown keys are refused.
Replies are msgpack maps with ``ok`` (and ``error``, ``reason`` when ``ok`` is false).

``QUERIES`` lists every queryable of the daemon with its request type: a new queryable adds its
request message here and passes it to ``declare_queryable``.
"""

from __future__ import annotations

import re

from .base import Message, message

#: ``goal`` operations, ``cmd/stop`` operations
GOAL_OPS = ("set", "cancel", "status")
STOP_OPS = ("status", "engage", "release")

#: A map's name (``map/load``, ``map/save``): a plain file stem, never a path, so a saved map can
#: be loaded by the same name.
MAP_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def _check_map_name(name: str) -> None:
    if not MAP_NAME.match(name):
        raise ValueError(f"name must be 1-64 letters, digits, '_', '-', '.' starting with a letter or digit "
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
            raise ValueError(f"op must be {', '.join(GOAL_OPS)}, got {self.op!r}")
        if self.op == "set" and (self.x is None or self.y is None):
            raise ValueError(f"a goal needs numbers x and y, got x={self.x!r}, y={self.y!r}")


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
            raise ValueError(f"cov must be 9 numbers (3x3 row-major), got {len(self.cov)}")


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
            raise ValueError(f"op must be {', '.join(STOP_OPS)}, got {self.op!r}")


@message("amrd/StatusRequest", 1, request=True)
class StatusRequest(Message):
    """``status`` (daemon): every service's health, or only ``service``'s."""

    service: str | None = None


#: Every queryable of the daemon and its request (the server named in each docstring).
QUERIES: dict[str, type[Message]] = {
    "goal": GoalRequest,
    "plan": PlanRequest,
    "map": MapRequest,
    "map/list": MapListRequest,
    "map/load": MapLoadRequest,
    "map/save": MapSaveRequest,
    "amcl/initial_pose": InitialPoseRequest,
    "amcl/global_localization": GlobalLocalizationRequest,
    "cmd/stop": StopRequest,
    "status": StatusRequest,
}
