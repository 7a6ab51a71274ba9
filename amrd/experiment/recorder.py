"""What one run of the final test leaves behind (the seed's rosbag, §6.2), and its recorder.

``RunRecord`` holds the arrays of one run: the ideal (planned) path, the true "measured" path
(``sim/truth``: the seed measured it by hand from a powder trail under ``base_link``), the AMCL
poses with covariances, the continuous pose the controller used, the duty cycles sent
(``cmd/wheels``; in "mcu" control mode the MCU computes them and we take its UART feedback), the
collisions and the navigation status. It is saved as ``NAME.npz`` (arrays) + ``NAME.json`` (run
description, status history, figures) and loaded back for the report.

``Recorder`` fills one from the bus: a subscription per topic with a queue deep enough that a
whole run fits (nothing is dropped while the run is short), each drained by its own task.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..fsutil import atomic_writer
from ..messages import types as T

#: the JSON schema of a saved run; bump when fields change meaning
RECORD_VERSION = 1


class RecordError(ValueError):
    """A saved run that cannot be read: names the file and what is wrong."""


def _arr(rows: list, width: int | tuple[int, ...], dtype=np.float64) -> np.ndarray:
    shape = (len(rows),) + ((width,) if isinstance(width, int) else tuple(width))
    if not rows:
        return np.zeros(shape, dtype=dtype)
    return np.asarray(rows, dtype=dtype).reshape(shape)


@dataclass
class RunRecord:
    """Arrays of one run; stamps are seconds on the daemon's clock."""

    meta: dict[str, Any] = field(default_factory=dict)
    ideal: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))            # N x 2 (map)
    truth_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth_xyt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))        # M x 3
    truth_collision: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    amcl_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    amcl_xyt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))         # K x 3
    amcl_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))      # K x 3 x 3
    pose_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pose_xyt: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))         # continuous pose (map)
    wheels_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    wheels_dc: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))        # W x (right, left) %
    wheels_enabled: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    status: list[dict[str, Any]] = field(default_factory=list)                      # nav/status history
    figures: dict[str, Any] = field(default_factory=dict)                           # computed metrics

    _ARRAYS = ("ideal", "truth_t", "truth_xyt", "truth_collision", "amcl_t", "amcl_xyt", "amcl_cov",
               "pose_t", "pose_xyt", "wheels_t", "wheels_dc", "wheels_enabled")

    @property
    def collisions(self) -> int:
        """Collision events: rising edges of the truth's collision flag."""
        c = np.asarray(self.truth_collision, dtype=bool)
        if len(c) == 0:
            return 0
        return int(c[0]) + int(np.count_nonzero(c[1:] & ~c[:-1]))

    def save(self, directory: str | os.PathLike[str], name: str) -> tuple[str, str]:
        os.makedirs(directory, exist_ok=True)
        npz = os.path.join(directory, f"{name}.npz")
        js = os.path.join(directory, f"{name}.json")
        with atomic_writer(npz) as fh:
            np.savez_compressed(fh, **{k: getattr(self, k) for k in self._ARRAYS})
        doc = {"version": RECORD_VERSION, "meta": self.meta, "figures": self.figures, "status": self.status}
        with atomic_writer(js, "w", encoding="utf-8") as fh:
            json.dump(_jsonable(doc), fh, indent=1, allow_nan=True)
        return npz, js

    @classmethod
    def load(cls, directory: str | os.PathLike[str], name: str) -> RunRecord:
        npz = os.path.join(directory, f"{name}.npz")
        js = os.path.join(directory, f"{name}.json")
        try:
            with open(js, encoding="utf-8") as fh:
                doc = json.load(fh)
        except FileNotFoundError:
            raise RecordError(f"{js}: file not found") from None
        except json.JSONDecodeError as exc:
            raise RecordError(f"{js}: not JSON ({exc.msg} at line {exc.lineno})") from None
        if not isinstance(doc, dict) or doc.get("version") != RECORD_VERSION:
            raise RecordError(f"{js}: expected a run record version {RECORD_VERSION}, got {doc.get('version') if isinstance(doc, dict) else type(doc).__name__}")
        try:
            with np.load(npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in cls._ARRAYS}
        except FileNotFoundError:
            raise RecordError(f"{npz}: file not found") from None
        except KeyError as exc:
            raise RecordError(f"{npz}: missing array {exc.args[0]}") from None
        except (ValueError, OSError) as exc:
            raise RecordError(f"{npz}: unreadable ({exc})") from None
        return cls(meta=doc.get("meta", {}), status=doc.get("status", []), figures=doc.get("figures", {}), **arrays)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


class Recorder:
    """Subscribes to the topics of one run and accumulates them into a ``RunRecord``.

    ``goal_id``: once set (``set_goal_id``), only the path and status of that goal are kept.
    """

    # topic -> message type name in amrd.messages.types
    TOPICS = {
        "path": "Path",
        "sim/truth": "SimTruth",
        "amcl/pose": "Pose",
        "pose": "Pose",
        "cmd/wheels": "WheelCommand",
        "nav/status": "NavStatus",
        "mcu/feedback": "McuFeedback",
    }

    def __init__(self, bus, *, maxsize: int = 200_000) -> None:
        missing = [n for n in set(self.TOPICS.values()) if not hasattr(T, n)]
        if missing:
            raise RuntimeError(f"recorder: message types not defined in amrd.messages.types: {sorted(missing)}")
        self._bus = bus
        self._maxsize = maxsize
        self._subs: list = []
        self._tasks: list[asyncio.Task] = []
        self.goal_id: int | None = None
        self.paths: list[Any] = []
        self._truth: list[tuple] = []
        self._amcl: list[tuple] = []
        self._pose: list[tuple] = []
        self._wheels: list[tuple] = []
        self._mcu_dc: list[tuple] = []
        self.status: list[dict[str, Any]] = []
        self._status_event = asyncio.Event()
        self._first = {topic: asyncio.Event() for topic in self.TOPICS}

    # -- life cycle ------------------------------------------------------------------------------
    def start(self) -> None:
        for topic, type_name in self.TOPICS.items():
            sub = self._bus.subscribe(topic, getattr(T, type_name), maxsize=self._maxsize)
            self._subs.append(sub)
            self._tasks.append(asyncio.get_running_loop().create_task(self._drain(topic, sub), name=f"recorder:{topic}"))

    async def stop(self) -> None:
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):  # noqa: BLE001 - a failed drain must not hide the record
                pass
        for s in self._subs:
            try:
                s.close()
            except Exception:  # noqa: BLE001
                pass
        self._tasks.clear()
        self._subs.clear()

    def set_goal_id(self, goal_id: int) -> None:
        self.goal_id = int(goal_id)

    async def wait_first(self, topic: str, timeout: float) -> None:
        """Until the first message of ``topic`` arrived (asyncio.TimeoutError otherwise)."""
        await asyncio.wait_for(self._first[topic].wait(), timeout)

    async def wait_status(self, timeout: float) -> None:
        """Until the next nav/status message (asyncio.TimeoutError otherwise)."""
        self._status_event.clear()
        await asyncio.wait_for(self._status_event.wait(), timeout)

    # -- intake ----------------------------------------------------------------------------------
    async def _drain(self, topic: str, sub) -> None:
        async for msg in sub:
            self._take(topic, msg)
            self._first[topic].set()

    def _take(self, topic: str, msg) -> None:
        if topic == "sim/truth":
            self._truth.append((msg.stamp, msg.x, msg.y, msg.theta, bool(msg.collision)))
        elif topic == "amcl/pose":
            self._amcl.append((msg.stamp, msg.x, msg.y, msg.theta, np.asarray(msg.covariance, dtype=np.float64)))
        elif topic == "pose":
            self._pose.append((msg.stamp, msg.x, msg.y, msg.theta))
        elif topic == "cmd/wheels":
            self._wheels.append((msg.stamp, msg.dc_right, msg.dc_left, bool(msg.enabled)))
        elif topic == "mcu/feedback":
            v = msg.frame("dc_motor")
            if v is not None:
                # Table 3.2 id 13 carries |DC| only: the sign is lost, but travel time needs only non-zero
                self._mcu_dc.append((msg.stamp, float(v["dc_right"]), float(v["dc_left"]), bool(v["motor_enable"])))
        elif topic == "path":
            self.paths.append(msg)
        elif topic == "nav/status":
            self.status.append({k: getattr(msg, k, None) for k in ("stamp", "goal_id", "state", "previous", "reason", "detail",
                                                                    "distance_left_m", "elapsed_s", "replans")})
            self._status_event.set()

    # -- output ----------------------------------------------------------------------------------
    def latest_status(self) -> dict[str, Any] | None:
        for s in reversed(self.status):
            if self.goal_id is None or s.get("goal_id") == self.goal_id:
                return s
        return None

    def latest_truth(self) -> tuple | None:
        return self._truth[-1] if self._truth else None

    def latest_amcl(self) -> tuple | None:
        return self._amcl[-1] if self._amcl else None

    def ideal_path(self) -> np.ndarray:
        """The first path planned for the run's goal (the seed planned once, §6.2)."""
        for p in self.paths:
            if self.goal_id is None or p.goal_id == self.goal_id:
                return np.asarray(p.points, dtype=np.float64).reshape(-1, 2)
        return np.zeros((0, 2))

    def record(self, meta: dict[str, Any] | None = None, *, use_mcu_feedback: bool = False) -> RunRecord:
        truth = sorted(self._truth, key=lambda r: r[0])
        amcl = sorted(self._amcl, key=lambda r: r[0])
        pose = sorted(self._pose, key=lambda r: r[0])
        wheels = sorted(self._mcu_dc if use_mcu_feedback else self._wheels, key=lambda r: r[0])
        status = [s for s in self.status if self.goal_id is None or s.get("goal_id") == self.goal_id]
        return RunRecord(
            meta=dict(meta or {}, duty_cycle_source="mcu/feedback dc_motor" if use_mcu_feedback else "cmd/wheels",
                      replans=max([int(st.get("replans") or 0) for st in status], default=0)),
            ideal=self.ideal_path(),
            truth_t=_arr([r[0] for r in truth], ()),
            truth_xyt=_arr([r[1:4] for r in truth], 3),
            truth_collision=_arr([r[4] for r in truth], (), dtype=bool),
            amcl_t=_arr([r[0] for r in amcl], ()),
            amcl_xyt=_arr([r[1:4] for r in amcl], 3),
            amcl_cov=_arr([r[4] for r in amcl], (3, 3)),
            pose_t=_arr([r[0] for r in pose], ()),
            pose_xyt=_arr([r[1:4] for r in pose], 3),
            wheels_t=_arr([r[0] for r in wheels], ()),
            wheels_dc=_arr([r[1:3] for r in wheels], 2),
            wheels_enabled=_arr([r[3] for r in wheels], (), dtype=bool),
            status=status,
        )
