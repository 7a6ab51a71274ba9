"""The one rule of whether a pose can be driven on (``amrd.control.trust``), and what a reason of
it says is wrong: the goal's failure reason when the robot was held on it."""

import numpy as np

from amrd.control.trust import NOT_LOCALIZED, POSE_STALE, distrust_kind, pose_distrust

LIMITS = {"stale_pose_s": 0.3, "max_position_std_m": 0.5, "max_heading_std_rad": 0.3}
SURE = np.diag([0.01, 0.01, 0.01])


def test_each_distrust_reason_names_what_is_wrong_and_its_kind():
    assert pose_distrust(10.0, "map", SURE, 10.2, **LIMITS) == ""
    assert distrust_kind("") == ""
    stale = pose_distrust(10.0, "map", SURE, 10.45, **LIMITS)
    assert stale.startswith("pose is stale: 0.45 s old") and distrust_kind(stale) == POSE_STALE
    odom = pose_distrust(10.0, "odom", SURE, 10.1, **LIMITS)
    assert "not 'map'" in odom and distrust_kind(odom) == NOT_LOCALIZED
    wide = pose_distrust(10.0, "map", np.diag([0.36, 0.01, 0.01]), 10.1, **LIMITS)
    assert "position std 0.60 m > 0.5 m" in wide and distrust_kind(wide) == NOT_LOCALIZED
    turned = pose_distrust(10.0, "map", np.diag([0.01, 0.01, 0.16]), 10.1, **LIMITS)
    assert "heading std 0.40 rad" in turned and distrust_kind(turned) == NOT_LOCALIZED
    # quoted inside another text (the controller's status, a goal's detail)
    assert distrust_kind(f"pose untrusted for 30.1 s: {stale}") == POSE_STALE
    assert distrust_kind(f"holding: {wide}") == NOT_LOCALIZED
    assert distrust_kind("no pose") == POSE_STALE
    # a NaN covariance is never trusted
    assert distrust_kind(pose_distrust(10.0, "map", np.full((3, 3), np.nan), 10.1, **LIMITS)) == NOT_LOCALIZED
