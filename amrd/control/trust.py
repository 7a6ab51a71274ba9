"""Whether a pose can be driven on, or a goal declared reached on: the one rule the controller
(every cycle, ``controller.stale_pose_s`` and ``max_*_std_*``) and the navigator (at the goal,
with AMCL's ``localized_max_std_xy_m``) both apply. Pure: values in, a reason out."""

from __future__ import annotations

import math

import numpy as np

#: the failure reasons a goal held by an untrusted pose ends with (``distrust_kind``)
POSE_STALE, NOT_LOCALIZED = "pose_stale", "not_localized"
_UNCERTAIN = "localization too uncertain"


def pose_distrust(stamp: float, frame_id: str, covariance: np.ndarray, now: float, *, stale_pose_s: float,
                  max_position_std_m: float, max_heading_std_rad: float) -> str:
    """Why a pose stamped ``stamp`` in ``frame_id``, with the localization's 3x3 ``covariance``
    (x, y, theta), is not trusted at ``now`` ('' when it is)."""
    if frame_id != "map":
        return f"pose is in frame {frame_id!r}, not 'map'"
    age = now - stamp
    if age > stale_pose_s:
        return f"pose is stale: {age:.2f} s old (limit {stale_pose_s} s)"
    cov = np.asarray(covariance, dtype=np.float64)
    if not np.all(np.isfinite(cov)):
        return f"{_UNCERTAIN}: the covariance is not finite"  # max(0, nan) would be 0: trusted
    pos_std = math.sqrt(max(0.0, float(cov[0, 0]), float(cov[1, 1])))
    head_std = math.sqrt(max(0.0, float(cov[2, 2])))
    if not (pos_std <= max_position_std_m):
        return f"{_UNCERTAIN}: position std {pos_std:.2f} m > {max_position_std_m} m"
    if not (head_std <= max_heading_std_rad):
        return f"{_UNCERTAIN}: heading std {head_std:.2f} rad > {max_heading_std_rad} rad"
    return ""


def distrust_kind(why: str) -> str:
    """What a ``pose_distrust`` reason (also one quoted inside another text) says is wrong:
    ``not_localized`` (no pose in ``map``, or too uncertain), ``pose_stale`` (no pose, or too
    old), '' for no reason."""
    if not why:
        return ""
    if _UNCERTAIN in why or "not 'map'" in why:
        return NOT_LOCALIZED
    return POSE_STALE
