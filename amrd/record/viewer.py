"""A live Foxglove view of the bus (``amrd view``): a Foxglove WebSocket server (``foxglove-sdk``,
subprotocol ``foxglove.sdk.v1``: the Foxglove WebSocket protocol, formerly
``foxglove.websocket.v1``, which the Foxglove app speaks under both names) fed from a client session on the daemon's bus.

Channels (Foxglove's well-known schemas, protobuf, for the 3D panel; JSON for the numbers):

| channel | schema | from |
| --- | --- | --- |
| ``/map`` | ``foxglove.Grid`` (int8 ``occupancy``, row 0 at the origin) | ``map`` |
| ``/costmap/obstacles`` | ``foxglove.Grid`` | ``costmap/obstacles`` |
| ``/scan`` | ``foxglove.LaserScan`` (laser frame, beams binned as for ROS) | ``scan`` |
| ``/pose``, ``/amcl_pose`` | ``foxglove.PoseInFrame`` | ``pose``, ``amcl/pose`` |
| ``/amcl_pose/covariance`` | ``foxglove.SceneUpdate`` (95 % x-y ellipse) | ``amcl/pose`` |
| ``/particlecloud`` | ``foxglove.PointCloud`` (x, y, z, yaw, weight float32) | ``amcl/particles`` |
| ``/path``, ``/tracker/target``, ``/footprint`` | ``foxglove.SceneUpdate`` | ``path``, ``tracker/target``, ``robot.footprint`` |
| ``/tf`` | ``foxglove.FrameTransforms`` (map -> odom -> base_link -> laser) | ``tf/map_odom``, ``odom``, ``robot.laser`` |
| ``/health/<service>``, ``/mcu/feedback``, ``/cmd/wheels``, ``/nav/status``, ... | JSON | the bus messages as dicts |
| ``/log`` | ``foxglove.Log`` | each health state change and new error |

It never slows the robot: it is a separate process with its own session; every subscription
keeps only the newest message (``maxsize=1``: a slow bridge skips frames), a message is converted
only while a viewer is subscribed to a channel it feeds, and the SDK bounds each client's queue
(``message_backlog_size``), dropping for a slow viewer.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from typing import Any

import numpy as np
from foxglove.websocket import ServerListener

from ..messages import types as t
from . import ros2
from .mcap_file import mcu_feedback_view

CHI2_2DOF_95 = 5.991
_STATIC_PERIOD_S = 1.0
_JSON_TOPICS = ("cmd/wheels", "nav/status", "nav/feedback", "cmd/vel/nav", "cmd/vel/arbitrated", "cmd/vel/safe",
                "collision_monitor/state", "arbiter/state", "sim/truth")


# --- pure conversions (amrd messages -> foxglove messages) ----------------------------------------
def _fx() -> Any:
    import foxglove.messages as fm

    return fm


def timestamp(stamp: float) -> Any:
    return _fx().Timestamp.from_epoch_secs(max(0.0, float(stamp)))


def fpose(x: float, y: float, theta: float, z: float = 0.0) -> Any:
    fm = _fx()
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)),
                   orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0)))


#: Heights of the grids in the 3D view: just under the floor plane where the scan, the particles and
#: the path lie (z = 0), the map below the obstacle layer, so that an opaque grid never hides them.
MAP_Z_M = -0.02
COSTMAP_Z_M = -0.01


def grid(msg: t.OccupancyGridMsg, z_m: float = MAP_Z_M) -> Any:
    fm = _fx()
    rows, cols = msg.data.shape
    return fm.Grid(timestamp=timestamp(msg.stamp), frame_id=msg.frame_id,
                   pose=fpose(msg.origin_x, msg.origin_y, msg.origin_yaw, z=z_m),
                   column_count=int(cols), cell_size=fm.Vector2(x=float(msg.resolution), y=float(msg.resolution)),
                   row_stride=int(cols), cell_stride=1,
                   fields=[fm.PackedElementField(name="occupancy", offset=0, type=fm.PackedElementFieldNumericType.Int8)],
                   data=np.ascontiguousarray(msg.data, dtype=np.int8).tobytes())


def laser_scan(msg: t.LaserScan) -> Any:
    angle_min, inc, ranges, intensities = ros2.bin_scan(msg.angle, msg.range, msg.quality)
    return _fx().LaserScan(timestamp=timestamp(msg.stamp), frame_id=msg.frame_id, pose=fpose(0.0, 0.0, 0.0),
                           start_angle=angle_min, end_angle=angle_min + inc * (len(ranges) - 1),
                           ranges=ranges.tolist(), intensities=intensities.tolist())


def pose_in_frame(msg: t.Pose) -> Any:
    return _fx().PoseInFrame(timestamp=timestamp(msg.stamp), frame_id=msg.frame_id, pose=fpose(msg.x, msg.y, msg.theta))


def covariance_ellipse(cov_xy: np.ndarray, n: int = 48) -> np.ndarray:
    """The 95 % ellipse of a 2x2 position covariance, as n points (x, y) about the mean."""
    w, v = np.linalg.eigh(np.asarray(cov_xy, dtype=np.float64))
    w = np.clip(w, 0.0, None)
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    unit = np.stack([np.cos(a), np.sin(a)], axis=1) * np.sqrt(CHI2_2DOF_95 * w)
    return unit @ v.T


def _color(r: float, g: float, b: float, a: float = 1.0) -> Any:
    return _fx().Color(r=r, g=g, b=b, a=a)


def _line(points: np.ndarray, loop: bool, color: Any, thickness: float = 0.03, pose: Any = None) -> Any:
    fm = _fx()
    return fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop if loop else fm.LinePrimitiveLineType.LineStrip,
                            pose=pose or fpose(0.0, 0.0, 0.0), thickness=thickness, scale_invariant=False,
                            points=[fm.Point3(x=float(x), y=float(y), z=0.02) for x, y in points], color=color)


def _scene(entity_id: str, stamp: float, frame_id: str, **primitives: Any) -> Any:
    fm = _fx()
    return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=timestamp(stamp), frame_id=frame_id, id=entity_id,
                                                   frame_locked=True, **primitives)])


def covariance_scene(msg: t.Pose) -> Any:
    pts = covariance_ellipse(msg.covariance[:2, :2]) + np.array([msg.x, msg.y])
    return _scene("amcl_covariance", msg.stamp, msg.frame_id, lines=[_line(pts, True, _color(1.0, 0.6, 0.0))])


def path_scene(msg: t.Path) -> Any:
    return _scene("path", msg.stamp, msg.frame_id, lines=[_line(np.asarray(msg.points), False, _color(0.1, 0.8, 0.2))])


def target_scene(msg: t.TrackerTarget) -> Any:
    fm = _fx()
    sphere = fm.SpherePrimitive(pose=fpose(msg.x, msg.y, 0.0), size=fm.Vector3(x=0.12, y=0.12, z=0.12),
                                color=_color(1.0, 0.1, 0.1) if msg.final else _color(0.9, 0.9, 0.1))
    return _scene("tracker_target", msg.stamp, msg.frame_id, spheres=[sphere])


def footprint_scene(stamp: float, front_m: float, rear_m: float, half_width_m: float) -> Any:
    pts = np.array([[front_m, half_width_m], [-rear_m, half_width_m], [-rear_m, -half_width_m], [front_m, -half_width_m]])
    return _scene("footprint", stamp, "base_link", lines=[_line(pts, True, _color(0.2, 0.6, 1.0), 0.02)])


PARTICLE_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("yaw", "<f4"), ("weight", "<f4")])


def particle_cloud(msg: t.ParticleCloud) -> Any:
    fm = _fx()
    n = len(msg.poses)
    pts = np.zeros(n, PARTICLE_DTYPE)
    pts["x"], pts["y"], pts["yaw"] = msg.poses[:, 0], msg.poses[:, 1], msg.poses[:, 2]
    pts["weight"] = msg.weights
    f32 = fm.PackedElementFieldNumericType.Float32
    layout = PARTICLE_DTYPE.fields
    assert layout is not None and PARTICLE_DTYPE.names is not None  # a structured dtype
    fields = [fm.PackedElementField(name=name, offset=layout[name][1], type=f32) for name in PARTICLE_DTYPE.names]
    return fm.PointCloud(timestamp=timestamp(msg.stamp), frame_id=msg.frame_id, pose=fpose(0.0, 0.0, 0.0),
                         point_stride=PARTICLE_DTYPE.itemsize, fields=fields, data=pts.tobytes())


def frame_transform(stamp: float, parent: str, child: str, x: float, y: float, theta: float) -> Any:
    fm = _fx()
    return fm.FrameTransform(timestamp=timestamp(stamp), parent_frame_id=parent, child_frame_id=child,
                             translation=fm.Vector3(x=float(x), y=float(y), z=0.0),
                             rotation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0)))


def json_view(msg: Any) -> dict[str, Any]:
    d = msg.to_dict()
    d.pop("schema", None)
    return d


def json_schema(value: Any) -> dict[str, Any]:
    """The JSON Schema of a JSON channel, from its first message: an object's properties with their
    types, so that Foxglove knows the message paths it can plot (its Plot panel's path completion;
    Foxglove Studio 1.x refuses a JSON channel whose schema has no ``properties``). A value that
    says nothing of its type (``null``, an empty or mixed array) is left out of the properties:
    the message itself still carries it."""
    out = _json_type(value)
    if out is None or out.get("type") != "object":
        raise ValueError(f"a JSON channel's message must be an object, got {type(value).__name__}")
    return out


def _json_type(value: Any) -> dict[str, Any] | None:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, int | float):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        props = {str(k): s for k, v in value.items() if (s := _json_type(v)) is not None}
        return {"type": "object", "properties": props}
    if isinstance(value, list | tuple) and value:
        items = [_json_type(v) for v in value]
        first = items[0]
        if first is not None and all(i == first for i in items):
            return {"type": "array", "items": first}
    return None


# --- the bridge -----------------------------------------------------------------------------------
#: Bus topic -> (its message type, the channels it is shown on, each with its converter).
_CHANNELS: dict[str, tuple[type, tuple[tuple[str, Any], ...]]] = {
    "map": (t.OccupancyGridMsg, (("/map", grid),)),
    "costmap/obstacles": (t.OccupancyGridMsg, (("/costmap/obstacles", lambda m: grid(m, COSTMAP_Z_M)),)),
    "scan": (t.LaserScan, (("/scan", laser_scan),)),
    "pose": (t.Pose, (("/pose", pose_in_frame),)),
    "amcl/pose": (t.Pose, (("/amcl_pose", pose_in_frame), ("/amcl_pose/covariance", covariance_scene))),
    "amcl/particles": (t.ParticleCloud, (("/particlecloud", particle_cloud),)),
    "path": (t.Path, (("/path", path_scene),)),
    "tracker/target": (t.TrackerTarget, (("/tracker/target", target_scene),)),
}


class _Subscribed(ServerListener):
    """Which channels have a viewer (the SDK's ServerListener, called from its threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[int, int] = {}

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._counts[channel.id] = self._counts.get(channel.id, 0) + 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._counts[channel.id] = max(0, self._counts.get(channel.id, 0) - 1)

    def wanted(self, channel: Any) -> bool:
        return self._counts.get(channel.id(), 0) > 0


class FoxgloveBridge:
    """Serves the Foxglove WebSocket protocol on ``host:port`` from ``bus`` (a client session)."""

    def __init__(self, bus: Any, *, host: str = "127.0.0.1", port: int = 8765, footprint: tuple[float, float, float] = (0.38, 0.15, 0.23),
                 laser_mount: tuple[float, float, float] = (0.1, 0.0, 0.0), name: str = "amrd",
                 message_backlog_size: int = 64) -> None:
        import foxglove
        import foxglove.channels as fc

        self.bus = bus
        self.footprint = footprint
        self.laser_mount = laser_mount
        self.listener = _Subscribed()
        self.context = foxglove.Context()
        self.server = foxglove.start_server(name=name, host=host, port=port, server_listener=self.listener,
                                            context=self.context, message_backlog_size=message_backlog_size)
        self.port = self.server.port
        ctx = self.context
        self.ch: dict[str, Any] = {
            "/map": fc.GridChannel("/map", context=ctx), "/costmap/obstacles": fc.GridChannel("/costmap/obstacles", context=ctx),
            "/scan": fc.LaserScanChannel("/scan", context=ctx), "/pose": fc.PoseInFrameChannel("/pose", context=ctx),
            "/amcl_pose": fc.PoseInFrameChannel("/amcl_pose", context=ctx),
            "/amcl_pose/covariance": fc.SceneUpdateChannel("/amcl_pose/covariance", context=ctx),
            "/particlecloud": fc.PointCloudChannel("/particlecloud", context=ctx),
            "/path": fc.SceneUpdateChannel("/path", context=ctx), "/tracker/target": fc.SceneUpdateChannel("/tracker/target", context=ctx),
            "/footprint": fc.SceneUpdateChannel("/footprint", context=ctx), "/tf": fc.FrameTransformsChannel("/tf", context=ctx),
            "/log": fc.LogChannel("/log", context=ctx),
        }
        self._json: dict[str, Any] = {}
        self._health_seen: dict[str, tuple[str, str]] = {}
        self.sent: dict[str, int] = {}
        self.skipped = 0  # converted nothing: no viewer on the channel
        self.errors = 0
        self.last_error = ""
        self._tf_odom: Any = None
        self._tf_map: Any = None

    # --- helpers ---------------------------------------------------------------------------
    def _log(self, name: str, build: Any, *args: Any) -> None:
        ch = self.ch[name]
        if not self.listener.wanted(ch):
            self.skipped += 1
            return
        ch.log(build(*args), log_time=time.time_ns())
        self.sent[name] = self.sent.get(name, 0) + 1

    def _log_json(self, name: str, data: dict[str, Any]) -> None:
        import foxglove

        ch = self._json.get(name)
        if ch is None:
            ch = self._json[name] = foxglove.Channel(name, schema=json_schema(data), context=self.context)
        if not self.listener.wanted(ch):
            self.skipped += 1
            return
        ch.log(data, log_time=time.time_ns())
        self.sent[name] = self.sent.get(name, 0) + 1

    def _transforms(self, stamp: float) -> Any:
        fm = _fx()
        tfs = [frame_transform(stamp, "base_link", "laser", *self.laser_mount)]
        tfs += [x for x in (self._tf_map, self._tf_odom) if x is not None]
        return fm.FrameTransforms(transforms=tfs)

    def handle(self, topic: str, msg: Any) -> None:
        """Convert one bus message to its channels (errors are counted, never raised)."""
        try:
            self._handle(topic, msg)
        except Exception as exc:  # a bad message must not stop the view
            self.errors += 1
            self.last_error = f"{topic}: {type(exc).__name__}: {exc}"

    def _handle(self, topic: str, msg: Any) -> None:
        shown = _CHANNELS.get(topic)
        if shown is not None and isinstance(msg, shown[0]):
            for channel, convert in shown[1]:
                self._log(channel, convert, msg)
        elif topic == "odom" and isinstance(msg, t.Pose):
            self._tf_odom = frame_transform(msg.stamp, msg.frame_id, msg.child_frame_id, msg.x, msg.y, msg.theta)
            self._log("/tf", self._transforms, msg.stamp)
        elif topic == "tf/map_odom" and isinstance(msg, t.Transform):
            self._tf_map = frame_transform(msg.stamp, msg.parent, msg.child, msg.x, msg.y, msg.theta)
            self._log("/tf", self._transforms, msg.stamp)
        elif topic.startswith("health/") and isinstance(msg, t.Health):
            self._log_json("/" + topic, json_view(msg))
            self._health_log(msg)
        elif topic == "mcu/feedback" and isinstance(msg, t.McuFeedback):
            self._log_json("/mcu/feedback", mcu_feedback_view(msg))
        elif topic in _JSON_TOPICS:
            self._log_json("/" + topic, json_view(msg))

    def _health_log(self, msg: t.Health) -> None:
        seen = self._health_seen.get(msg.service)
        now = (msg.state, msg.last_error)
        self._health_seen[msg.service] = now
        if seen == now or (seen is None and msg.state == "running" and not msg.last_error):
            return
        fm = _fx()
        level = {"failed": fm.LogLevel.Error, "degraded": fm.LogLevel.Warning, "restarting": fm.LogLevel.Warning}.get(
            msg.state, fm.LogLevel.Info)
        text = f"{msg.service}: {msg.state}" + (f" ({msg.last_error})" if msg.last_error else "")
        reason = msg.counters.get("degraded_reason") if isinstance(msg.counters, dict) else None
        if reason:
            text += f"; {reason}"
        self._log("/log", lambda: fm.Log(timestamp=timestamp(msg.stamp), level=level, message=text, name=msg.service))

    def statics(self) -> None:
        """The footprint and the transforms again (for viewers that joined since)."""
        now = time.time()
        self._log("/footprint", footprint_scene, now, *self.footprint)
        self._log("/tf", self._transforms, now)

    async def run(self, stop: asyncio.Event) -> None:
        topics = ["map", "costmap/obstacles", "scan", "pose", "amcl/pose", "amcl/particles", "path", "tracker/target",
                  "odom", "tf/map_odom", *_JSON_TOPICS]
        subs = [self.bus.subscribe(tp, t.Message, maxsize=1) for tp in topics]
        subs.append(self.bus.subscribe("health/*", t.Message, maxsize=64))
        # every feedback round (50 Hz), not the newest only: the plots of the wheel speeds
        subs.append(self.bus.subscribe("mcu/feedback", t.Message, maxsize=64))

        async def pump(sub: Any) -> None:
            async for topic, msg in sub.items():
                self.handle(topic, msg)

        async def static_loop() -> None:
            while True:
                self.statics()
                await asyncio.sleep(_STATIC_PERIOD_S)

        tasks = [asyncio.ensure_future(pump(s)) for s in subs] + [asyncio.ensure_future(static_loop())]
        try:
            await stop.wait()
        finally:
            for s in subs:
                s.close()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    def close(self) -> None:
        self.server.stop()
