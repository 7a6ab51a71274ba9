"""ROS 2 views of amrd bus messages (pure conversions: amrd messages in, CDR bytes out).

The CDR serialisation and the message definitions are `rosbags`' (its ROS 2 Humble type store),
so a recording reads in Foxglove, PlotJuggler, ``ros2 bag`` and the ``rosbags`` and ``mcap``
libraries without amrd. Conventions (REP 103/105): ``/tf`` carries map -> odom (AMCL) and
odom -> base_link (the scan matcher's virtual odometry), ``/tf_static`` base_link -> laser (the
laser mount); stamps are ``builtin_interfaces/Time`` from the message's own clock stamp.

``sensor_msgs/LaserScan`` needs evenly spaced beams, amrd's scan carries valid points only at
their measured angles: each point goes to the nearest of ``n`` bins over (-pi, pi] (``n`` from
the median point spacing, so one bin per measurement), the nearer range winning a shared bin,
and empty bins are +inf ("no return", REP 117). The exact points stay in the raw channel.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

import numpy as np

from ..messages import types as t

_TWO_PI = 2.0 * math.pi


@lru_cache(maxsize=1)
def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


@cache
def msgdef(typename: str) -> str:
    """The ``ros2msg`` text of ``typename`` with its dependencies (MCAP's ros2 profile)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]


def warm_up() -> None:
    """Load the type store and build every view once (seconds of imports and code generation
    that must not stall the first recorded messages)."""
    for typename in TYPENAMES:
        msgdef(typename)
    for msg in (tf_message(transform_stamped(0.0, "a", "b", 0.0, 0.0, 0.0)),):
        serialize(msg)


def serialize(msg: Any) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def cdr_of(view: RosMessage) -> bytes:
    return view.cdr if view.cdr is not None else serialize(view.msg)


def deserialize(data: bytes, typename: str) -> Any:
    return typestore().deserialize_cdr(data, typename)


@dataclass(frozen=True)
class RosMessage:
    """One ROS 2 message to write: its topic, its type name and the rosbags object."""

    topic: str
    typename: str
    msg: Any
    cdr: bytes | None = None  # already serialized (then ``msg`` may be None)


# --- builders of the common parts ------------------------------------------------------------
def _T(name: str) -> Any:
    return typestore().types[name]


def ros_time(stamp: float) -> Any:
    sec = math.floor(stamp)
    nanosec = int(round((stamp - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return _T("builtin_interfaces/msg/Time")(sec=int(sec), nanosec=nanosec)


def header(stamp: float, frame_id: str) -> Any:
    return _T("std_msgs/msg/Header")(stamp=ros_time(stamp), frame_id=frame_id)


def quaternion(theta: float) -> Any:
    return _T("geometry_msgs/msg/Quaternion")(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def pose(x: float, y: float, theta: float) -> Any:
    return _T("geometry_msgs/msg/Pose")(position=_T("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0),
                                        orientation=quaternion(float(theta)))


def covariance6(cov3: np.ndarray) -> np.ndarray:
    """The 6x6 row-major (x, y, z, roll, pitch, yaw) covariance of a planar (x, y, theta) one."""
    out = np.zeros((6, 6))
    idx = (0, 1, 5)
    for i in range(3):
        for j in range(3):
            out[idx[i], idx[j]] = cov3[i, j]
    return out.reshape(36)


def transform_stamped(stamp: float, parent: str, child: str, x: float, y: float, theta: float) -> Any:
    tr = _T("geometry_msgs/msg/Transform")(translation=_T("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=0.0),
                                           rotation=quaternion(float(theta)))
    return _T("geometry_msgs/msg/TransformStamped")(header=header(stamp, parent), child_frame_id=child, transform=tr)


def tf_message(*transforms: Any) -> Any:
    return _T("tf2_msgs/msg/TFMessage")(transforms=list(transforms))


def laser_mount_tf(stamp: float, x_m: float, y_m: float, theta_rad: float) -> RosMessage:
    """``/tf_static`` base_link -> laser."""
    return RosMessage("/tf_static", "tf2_msgs/msg/TFMessage",
                      tf_message(transform_stamped(stamp, "base_link", "laser", x_m, y_m, theta_rad)))


# --- per-message conversions -----------------------------------------------------------------
def bin_scan(angle: np.ndarray, rng: np.ndarray, quality: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Evenly spaced beams over (-pi, pi] from measured points: ``(angle_min, increment, ranges,
    intensities)``; one bin per measurement (from the median spacing), the nearer range winning a
    shared bin, empty bins +inf. Used by the ROS 2 and the Foxglove views."""
    angle = np.asarray(angle, dtype=np.float64)
    rng = np.asarray(rng, dtype=np.float32)
    n_points = len(angle)
    if n_points >= 2:
        d = np.diff(angle)
        spacing = float(np.partition(d, len(d) // 2)[len(d) // 2])
        n_bins = int(min(max(round(_TWO_PI / spacing), n_points), 16 * n_points)) if spacing > 0 else n_points
    else:
        n_bins = 360
    inc = _TWO_PI / n_bins
    angle_min = -math.pi + inc
    ranges = np.full(n_bins, np.inf, dtype=np.float32)
    intensities = np.zeros(n_bins, dtype=np.float32)
    if n_points:
        wrapped = np.mod(angle + math.pi, _TWO_PI) - math.pi  # [-pi, pi)
        b = np.rint((wrapped - angle_min) / inc).astype(np.int64) % n_bins
        # farther first, so the nearer range of a shared bin is written last and wins
        order = np.argsort(-rng, kind="stable")
        ranges[b[order]] = rng[order]
        intensities[b[order]] = np.asarray(quality, dtype=np.float32)[order]
    return angle_min, inc, ranges, intensities


def laser_scan(msg: t.LaserScan) -> Any:
    angle_min, inc, ranges, intensities = bin_scan(msg.angle, msg.range, msg.quality)
    n_bins = len(ranges)
    scan_time = float(msg.scan_time)
    return _T("sensor_msgs/msg/LaserScan")(
        header=header(msg.stamp, msg.frame_id), angle_min=angle_min, angle_max=angle_min + inc * (n_bins - 1),
        angle_increment=inc, time_increment=scan_time / n_bins if scan_time > 0 else 0.0, scan_time=scan_time,
        range_min=float(msg.range_min), range_max=float(msg.range_max), ranges=ranges, intensities=intensities)


def occupancy_grid(msg: t.OccupancyGridMsg) -> Any:
    rows, cols = msg.data.shape
    info = _T("nav_msgs/msg/MapMetaData")(map_load_time=ros_time(msg.stamp), resolution=float(msg.resolution),
                                          width=int(cols), height=int(rows),
                                          origin=pose(msg.origin_x, msg.origin_y, msg.origin_yaw))
    # row 0 at the origin, row-major: the ROS layout already
    return _T("nav_msgs/msg/OccupancyGrid")(header=header(msg.stamp, msg.frame_id), info=info,
                                            data=np.ascontiguousarray(msg.data, dtype=np.int8).reshape(-1))


def path(msg: t.Path) -> Any:
    pts = np.asarray(msg.points, dtype=np.float64)
    n = len(pts)
    headings = np.zeros(n)
    if n >= 2:
        d = np.diff(pts, axis=0)
        headings[:-1] = np.arctan2(d[:, 1], d[:, 0])
        headings[-1] = headings[-2]
    if n and msg.goal_theta is not None:
        headings[-1] = msg.goal_theta
    ps = _T("geometry_msgs/msg/PoseStamped")
    poses = [ps(header=header(msg.stamp, msg.frame_id), pose=pose(pts[i, 0], pts[i, 1], headings[i])) for i in range(n)]
    return _T("nav_msgs/msg/Path")(header=header(msg.stamp, msg.frame_id), poses=poses)


def pose_with_covariance_stamped(msg: t.Pose) -> Any:
    pwc = _T("geometry_msgs/msg/PoseWithCovariance")(pose=pose(msg.x, msg.y, msg.theta), covariance=covariance6(msg.covariance))
    return _T("geometry_msgs/msg/PoseWithCovarianceStamped")(header=header(msg.stamp, msg.frame_id), pose=pwc)


def odometry(msg: t.Pose) -> Any:
    pwc = _T("geometry_msgs/msg/PoseWithCovariance")(pose=pose(msg.x, msg.y, msg.theta), covariance=covariance6(msg.covariance))
    unknown = np.zeros(36)
    unknown[0] = -1.0  # the twist is not estimated (a -1 first element: "ignore this covariance")
    zero = _T("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
    twist = _T("geometry_msgs/msg/TwistWithCovariance")(twist=_T("geometry_msgs/msg/Twist")(linear=zero, angular=zero), covariance=unknown)
    return _T("nav_msgs/msg/Odometry")(header=header(msg.stamp, msg.frame_id), child_frame_id=msg.child_frame_id,
                                       pose=pwc, twist=twist)


def pose_array_cdr(msg: t.ParticleCloud) -> bytes:
    """``geometry_msgs/msg/PoseArray`` in CDR, the bytes ``serialize(pose_array(msg))`` gives,
    built with numpy: a pose array is a header and one run of float64s (7 per pose, 8-aligned),
    and building 5000 rosbags objects to say that cost ~100 ms a cloud. Checked byte for byte
    against rosbags' serializer (tests/test_record_mcap.py)."""
    p = np.asarray(msg.poses, dtype=np.float64).reshape(-1, 3)
    stamp = ros_time(msg.stamp)
    frame = msg.frame_id.encode() + b"\0"
    out = bytearray(b"\x00\x01\x00\x00")  # encapsulation: CDR little-endian
    out += struct.pack("<iII", stamp.sec, stamp.nanosec, len(frame)) + frame
    out += b"\0" * (-(len(out) - 4) % 4)  # alignment counts from after the encapsulation header
    out += struct.pack("<I", len(p))
    if len(p):
        out += b"\0" * (-(len(out) - 4) % 8)
        half = p[:, 2] / 2.0
        zero = np.zeros(len(p))
        out += np.column_stack((p[:, 0], p[:, 1], zero, zero, zero, np.sin(half), np.cos(half))).astype("<f8").tobytes()
    return bytes(out)


def pose_array(msg: t.ParticleCloud) -> Any:
    # 5000 particles are 15000 rosbags objects: the quaternions are computed at once and the
    # classes looked up once (a third of the cost of calling pose() per particle).
    p = np.asarray(msg.poses, dtype=np.float64)
    half = p[:, 2] / 2.0
    rows = np.column_stack((p[:, 0], p[:, 1], np.sin(half), np.cos(half))).tolist()
    P, Pt, Q = _T("geometry_msgs/msg/Pose"), _T("geometry_msgs/msg/Point"), _T("geometry_msgs/msg/Quaternion")
    poses = [P(position=Pt(x=x, y=y, z=0.0), orientation=Q(x=0.0, y=0.0, z=qz, w=qw)) for x, y, qz, qw in rows]
    return _T("geometry_msgs/msg/PoseArray")(header=header(msg.stamp, msg.frame_id), poses=poses)


def point_stamped(msg: t.TrackerTarget) -> Any:
    return _T("geometry_msgs/msg/PointStamped")(header=header(msg.stamp, msg.frame_id),
                                                point=_T("geometry_msgs/msg/Point")(x=float(msg.x), y=float(msg.y), z=0.0))


_DIAG_LEVEL = {"running": 0, "starting": 1, "degraded": 1, "restarting": 1, "stopped": 1, "failed": 2}


def diagnostics(msg: t.Health) -> Any:
    kv = _T("diagnostic_msgs/msg/KeyValue")
    values = [kv(key="state", value=msg.state), kv(key="restarts", value=str(msg.restarts))]
    values += [kv(key=str(k), value=str(v)) for k, v in sorted(msg.counters.items(), key=lambda item: str(item[0]))]
    status = _T("diagnostic_msgs/msg/DiagnosticStatus")(
        level=bytes([_DIAG_LEVEL.get(msg.state, 1)])[0], name=f"amrd/{msg.service}",
        message=msg.last_error or msg.state, hardware_id="amrd", values=values)
    return _T("diagnostic_msgs/msg/DiagnosticArray")(header=header(msg.stamp, ""), status=[status])


#: the wheel joints of /joint_states (ros2_control's diff_drive_controller and TurtleBot's names)
WHEEL_JOINTS = ("wheel_right_joint", "wheel_left_joint")


def joint_state(stamp: float, omega_right: float, omega_left: float) -> Any:
    """The wheel speeds the MCU reports (rad/s) as ``sensor_msgs/JointState`` velocities; no
    position (the MCU reports none) and no effort, which the message allows empty."""
    return _T("sensor_msgs/msg/JointState")(header=header(stamp, ""), name=list(WHEEL_JOINTS),
                                            position=np.zeros(0), velocity=np.array([omega_right, omega_left], np.float64),
                                            effort=np.zeros(0))


# --- the mapping from bus topics to ROS topics ------------------------------------------------
Converter = Callable[[str, Any], list[RosMessage]]


def _one(ros_topic: str, typename: str, fn: Callable[[Any], Any]) -> Converter:
    def convert(_topic: str, msg: Any) -> list[RosMessage]:
        return [RosMessage(ros_topic, typename, fn(msg))]
    return convert


def _odom(_topic: str, msg: t.Pose) -> list[RosMessage]:
    return [RosMessage("/odom", "nav_msgs/msg/Odometry", odometry(msg)),
            RosMessage("/tf", "tf2_msgs/msg/TFMessage",
                       tf_message(transform_stamped(msg.stamp, msg.frame_id, msg.child_frame_id, msg.x, msg.y, msg.theta)))]


def _map_odom(_topic: str, msg: t.Transform) -> list[RosMessage]:
    return [RosMessage("/tf", "tf2_msgs/msg/TFMessage",
                       tf_message(transform_stamped(msg.stamp, msg.parent, msg.child, msg.x, msg.y, msg.theta)))]


def _health(_topic: str, msg: t.Health) -> list[RosMessage]:
    return [RosMessage("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diagnostics(msg))]


def _mcu_feedback(_topic: str, msg: t.McuFeedback) -> list[RosMessage]:
    wheels = msg.frame("omega_wheels")
    if wheels is None:  # a round that lost its wheel-speed frame
        return []
    return [RosMessage("/joint_states", "sensor_msgs/msg/JointState",
                       joint_state(msg.stamp, wheels["omega_right"], wheels["omega_left"]))]


def _particles(_topic: str, msg: t.ParticleCloud) -> list[RosMessage]:
    return [RosMessage("/particlecloud", "geometry_msgs/msg/PoseArray", None, cdr=pose_array_cdr(msg))]


# bus topic -> (expected amrd type, converter)
CONVERSIONS: dict[str, tuple[type, Converter]] = {
    "scan": (t.LaserScan, _one("/scan", "sensor_msgs/msg/LaserScan", laser_scan)),
    "map": (t.OccupancyGridMsg, _one("/map", "nav_msgs/msg/OccupancyGrid", occupancy_grid)),
    "slam/map": (t.OccupancyGridMsg, _one("/slam/map", "nav_msgs/msg/OccupancyGrid", occupancy_grid)),
    "costmap/obstacles": (t.OccupancyGridMsg, _one("/costmap/obstacles", "nav_msgs/msg/OccupancyGrid", occupancy_grid)),
    "path": (t.Path, _one("/path", "nav_msgs/msg/Path", path)),
    "odom": (t.Pose, _odom),
    "amcl/pose": (t.Pose, _one("/amcl_pose", "geometry_msgs/msg/PoseWithCovarianceStamped", pose_with_covariance_stamped)),
    "pose": (t.Pose, _one("/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", pose_with_covariance_stamped)),
    "slam/pose": (t.Pose, _one("/slam/pose", "geometry_msgs/msg/PoseWithCovarianceStamped", pose_with_covariance_stamped)),
    "amcl/particles": (t.ParticleCloud, _particles),
    "tf/map_odom": (t.Transform, _map_odom),
    "tracker/target": (t.TrackerTarget, _one("/tracker/target", "geometry_msgs/msg/PointStamped", point_stamped)),
    "mcu/feedback": (t.McuFeedback, _mcu_feedback),
}


TYPENAMES = ("sensor_msgs/msg/LaserScan", "nav_msgs/msg/OccupancyGrid", "nav_msgs/msg/Path", "nav_msgs/msg/Odometry",
             "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseArray", "tf2_msgs/msg/TFMessage",
             "geometry_msgs/msg/PointStamped", "diagnostic_msgs/msg/DiagnosticArray", "sensor_msgs/msg/JointState")


def ros_views(topic: str, msg: Any) -> list[RosMessage]:
    """The ROS 2 messages that stand for bus message ``msg`` on relative ``topic`` (maybe none)."""
    if topic.startswith("health/") and isinstance(msg, t.Health):
        return _health(topic, msg)
    entry = CONVERSIONS.get(topic)
    if entry is None or not isinstance(msg, entry[0]):
        return []
    return entry[1](topic, msg)
