"""Typed bus messages (msgpack). ``DecodeError`` is the single error type for bad payloads."""

from .base import Array, DecodeError, Message, NonFinite, decode_any, message, registered_schemas
from .queries import (
    QUERIES,
    Done,
    GlobalLocalizationRequest,
    GoalReply,
    GoalRequest,
    InitialPoseRequest,
    MapListReply,
    MapListRequest,
    MapLoadReply,
    MapLoadRequest,
    MapReply,
    MapRequest,
    MapSaveReply,
    MapSaveRequest,
    PlanReply,
    PlanRequest,
    Refusal,
    StatusReply,
    StatusRequest,
    StopReply,
    StopRequest,
)
from .types import (
    ArbiterState,
    CollisionState,
    Health,
    KeyboardCommand,
    LaserScan,
    McuFeedback,
    OccupancyGridMsg,
    ParticleCloud,
    Path,
    Pose,
    SimTruth,
    TrackerTarget,
    Transform,
    VelocityCommand,
    WheelCommand,
)

__all__ = [
    "Array", "DecodeError", "Message", "NonFinite", "decode_any", "message", "registered_schemas",
    "Health", "KeyboardCommand", "LaserScan", "McuFeedback", "OccupancyGridMsg", "ParticleCloud",
    "Path", "Pose", "SimTruth", "TrackerTarget", "Transform", "WheelCommand",
    "ArbiterState", "CollisionState", "VelocityCommand",
    "QUERIES", "GlobalLocalizationRequest", "GoalRequest", "InitialPoseRequest", "MapListRequest", "MapLoadRequest",
    "MapRequest", "MapSaveRequest", "PlanRequest", "StatusRequest", "StopRequest",
    "Done", "GoalReply", "MapListReply", "MapLoadReply", "MapReply", "MapSaveReply", "PlanReply", "Refusal", "StatusReply", "StopReply",
]
