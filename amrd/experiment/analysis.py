"""The figures of one run (Table 6.3's row) from its ``RunRecord``. Pure: no I/O.

Missing data gives NaN for the figures that need it (a run with no AMCL pose has no AMCL RMSE),
never an exception: a failed run still gets its row in the report.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from . import metrics as M
from .recorder import RunRecord

#: the columns of results.csv, in order (issue 7: other tools read them)
RESULT_COLUMNS = ("T_m", "run", "reached", "travel_time_s", "rmse_measured_ideal_m", "rmse_measured_amcl_m",
                  "rmse_amcl_ideal_m", "mean_amcl_error_m", "collisions")

NAN = float("nan")


def motion_window(rec: RunRecord) -> tuple[float, float] | None:
    """(first, last) stamp of a non-zero duty cycle: the seed's travel-time window."""
    if len(rec.wheels_t) == 0:
        return None
    dc = np.asarray(rec.wheels_dc, dtype=np.float64).reshape(-1, 2)
    moving = ((np.abs(dc[:, 0]) > 1e-6) | (np.abs(dc[:, 1]) > 1e-6)) & np.asarray(rec.wheels_enabled, dtype=bool)
    idx = np.flatnonzero(moving)
    if len(idx) == 0:
        return None
    return float(rec.wheels_t[idx[0]]), float(rec.wheels_t[idx[-1]])


def _xy(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).reshape(-1, 3)[:, :2] if np.size(a) else np.zeros((0, 2))


def run_figures(rec: RunRecord, spacing_m: float = 0.05) -> dict[str, Any]:
    """Every figure of one run; the RESULT_COLUMNS plus the extras the report prints."""
    ideal = np.asarray(rec.ideal, dtype=np.float64).reshape(-1, 2)
    truth = _xy(rec.truth_xyt)
    amcl = _xy(rec.amcl_xyt)
    has_ideal, has_truth, has_amcl = len(ideal) > 0, len(truth) > 0, len(amcl) > 0
    f: dict[str, Any] = {
        "T_m": float(rec.meta.get("T_m", NAN)),
        "run": int(rec.meta.get("run", 0)),
        "reached": bool(rec.meta.get("reached", False)),
        "travel_time_s": NAN,
        "rmse_measured_ideal_m": M.path_rmse(truth, ideal, spacing_m) if has_truth and has_ideal else NAN,
        "rmse_measured_amcl_m": M.path_rmse(amcl, truth, spacing_m) if has_amcl and has_truth else NAN,
        "rmse_amcl_ideal_m": M.path_rmse(amcl, ideal, spacing_m) if has_amcl and has_ideal else NAN,
        "mean_amcl_error_m": NAN,
        "collisions": rec.collisions,
    }
    if len(rec.wheels_t):
        f["travel_time_s"] = M.travel_time(rec.wheels_t, rec.wheels_dc[:, 0], rec.wheels_dc[:, 1], rec.wheels_enabled)
    if has_amcl and len(truth) >= 1:
        f["mean_amcl_error_m"] = M.mean_localization_error(rec.amcl_t, amcl, rec.truth_t, truth)
        f["share_truth_in_95_ellipse"] = M.share_inside_ellipses(rec.amcl_t, amcl, rec.amcl_cov, rec.truth_t, truth)
        err = M.localization_errors(rec.amcl_t, amcl, rec.truth_t, truth)
        fin = err[np.isfinite(err)]
        f["max_amcl_error_m"] = float(fin.max()) if len(fin) else NAN
    # the continuous pose the controller drives on (odometry composed with AMCL's map->odom; the
    # seed's slam_out_pose in map, §6.3 "AMCL - ideal"): its error is what steers the robot
    pose = _xy(rec.pose_xyt)
    if len(pose) and len(truth):
        f["mean_pose_error_m"] = M.mean_localization_error(rec.pose_t, pose, rec.truth_t, truth)
    f["path_length_ideal_m"] = M.path_length(ideal) if has_ideal else NAN
    f["path_length_measured_m"] = M.path_length(truth) if has_truth else NAN
    goal = rec.meta.get("goal")
    if goal is not None and has_truth:
        f["final_goal_distance_m"] = float(math.hypot(truth[-1, 0] - goal[0], truth[-1, 1] - goal[1]))
    if has_ideal and has_truth and has_amcl:
        k = M.keypoint_errors(ideal, truth, amcl)
        for name, v in k.rmse().items():
            f[f"seed_keypoint_rmse_{name}_m"] = v
    return f


def keypoints(rec: RunRecord) -> M.KeypointErrors | None:
    ideal = np.asarray(rec.ideal, dtype=np.float64).reshape(-1, 2)
    truth, amcl = _xy(rec.truth_xyt), _xy(rec.amcl_xyt)
    if len(ideal) == 0 or len(truth) == 0 or len(amcl) == 0:
        return None
    return M.keypoint_errors(ideal, truth, amcl)


def summarize(rows: list[dict[str, Any]], key: str) -> tuple[float, float, int]:
    """(mean, sample std, count) of one figure over runs, ignoring NaN; std is 0 for one run."""
    vals = np.array([float(r[key]) for r in rows if key in r and r[key] is not None], dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    if len(vals) == 0:
        return NAN, NAN, 0
    return float(vals.mean()), float(vals.std(ddof=1)) if len(vals) > 1 else 0.0, int(len(vals))
