"""Relative-pose error of Kümmerle et al., "On measuring the accuracy of SLAM algorithms" (2009).

A relation ``t1 t2 x y z roll pitch yaw`` is the true pose at t2 in the robot frame at t1. The
estimate is d = P(t1)^-1 (+) P(t2) with P(t) the pose of the scan stamped within ``tolerance_s``
of t; the translational error is |d_xy - ref_xy|, the rotational |wrap(d_theta - yaw)|.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np

from ..geometry import between, wrap_angle
from .logs import read_number_rows


@dataclasses.dataclass
class RelationError:
    trans: np.ndarray  # m, per used relation
    rot_deg: np.ndarray  # deg, per used relation
    used: int
    skipped: int  # relations whose stamps have no scan within the tolerance
    span_s: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # t2 - t1 (s), per used relation

    def by_span(self, split_s: float = 5.0) -> dict[str, float]:
        """The translational mean over the relations spanning less than ``split_s`` and over
        the others, and their counts: local ones measure the front end's scan-to-scan accuracy,
        the long ones (a revisit minutes later) what loop closure can correct."""
        short = self.span_s < split_s
        def mean(a):
            return float(a.mean()) if a.size else float("nan")
        return {"short_trans_mean_m": mean(self.trans[short]), "short": int(short.sum()),
                "long_trans_mean_m": mean(self.trans[~short]), "long": int((~short).sum())}

    def summary(self) -> dict[str, float]:
        def ms(a):
            if a.size == 0:
                return float("nan"), float("nan")
            return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0
        t, ts = ms(self.trans)
        r, rs = ms(self.rot_deg)
        t2, t2s = ms(self.trans ** 2)
        r2, r2s = ms(self.rot_deg ** 2)
        return {"trans_mean_m": t, "trans_std_m": ts, "rot_mean_deg": r, "rot_std_deg": rs,
                "trans2_mean_m2": t2, "trans2_std_m2": t2s, "rot2_mean_deg2": r2, "rot2_std_deg2": r2s,
                "used": self.used, "skipped": self.skipped}


def read_relations(path: str | os.PathLike[str]) -> np.ndarray:
    """(N, 5) array of t1, t2, x, y, yaw."""
    rows = read_number_rows(path, 8, exact=False, count_error="a relation has 8 fields (t1 t2 x y z roll pitch yaw), got {n}")
    return rows[:, [0, 1, 2, 3, 7]]


def relation_errors(stamps: np.ndarray, poses: np.ndarray, relations: np.ndarray,
                    tolerance_s: float = 0.1) -> RelationError:
    order = np.argsort(stamps)
    st = np.asarray(stamps, dtype=np.float64)[order]
    ps = np.asarray(poses, dtype=np.float64)[order]

    def nearest(t):
        i = int(np.searchsorted(st, t))
        best = None
        for j in (i - 1, i):
            if 0 <= j < st.size and (best is None or abs(st[j] - t) < abs(st[best] - t)):
                best = j
        if best is None or abs(st[best] - t) > tolerance_s:
            return None
        return best

    trans, rot, span = [], [], []
    skipped = 0
    for t1, t2, x, y, yaw in relations:
        i, j = nearest(t1), nearest(t2)
        if i is None or j is None:
            skipped += 1
            continue
        d = between(tuple(ps[i]), tuple(ps[j]))
        trans.append(math.hypot(d[0] - x, d[1] - y))
        rot.append(abs(math.degrees(wrap_angle(d[2] - yaw))))
        span.append(t2 - t1)
    return RelationError(np.asarray(trans), np.asarray(rot), len(trans), skipped, np.asarray(span, dtype=np.float64))
