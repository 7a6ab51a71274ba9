"""The match's covariance against the truth: a drive down the hospital floor's corridor among
the people walking it, with the drifting wheel odometry the hospital scenario gives the matcher;
each one-scan increment's error along the corridor and across it against the covariance the
matcher claims for its two ends."""

import math
import os

import numpy as np

from amrd.config.slam import SlamConfig
from amrd.geometry import between
from amrd.maps import load_map
from amrd.sim.obstacles import ObstacleSet, cast_shapes, load_scenario
from amrd.sim.raycast import RayCaster
from amrd.sim.synthetic import DriftingOdometry
from amrd.slam import ScanMatcher

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLOOR = os.path.join(REPO, "etc", "maps", "hospital_floor.yaml")
PEOPLE = os.path.join(REPO, "etc", "scenarios", "hospital_ten_people.yaml")
RATE_HZ = 15.0


def _scans(truth, rng):
    """The sim A3 (1 % of the range up to 3 m, 2 % to 5 m, 2.5 % beyond, 2 % dropouts, 25 m,
    1067 beams) with the scenario's people walking past."""
    caster = RayCaster(load_map(FLOOR).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    people = ObstacleSet(load_scenario(PEOPLE))
    bear = -math.pi + (np.arange(1067) + 0.5) * (2.0 * math.pi / 1067)
    for k, p in enumerate(truth):
        r = caster.scan(p, bear, 25.0)
        shapes = people.shapes_at(k / RATE_HZ)
        if len(shapes):
            rr = np.full(r.shape, np.inf)
            cast_shapes(np.full(r.shape, p[0]), np.full(r.shape, p[1]), p[2] + bear, shapes, rr)
            r = np.minimum(r, rr)
        pct = np.where(r <= 3.0, 1.0, np.where(r <= 5.0, 2.0, 2.5))
        with np.errstate(invalid="ignore"):
            r = r * (1.0 + 0.01 * pct * rng.standard_normal(r.shape))
        keep = np.isfinite(r) & (r < 25.0) & (rng.random(r.shape) >= 0.02)
        yield r[keep], bear[keep]


def test_the_match_covariance_covers_its_error_along_and_across_a_corridor():
    """Down the corridor at y = 18 (2.6 m wide, the hospital scenario's first trip) at 0.5 m/s:
    across it the walls fix the match to millimetres, along it the walls' cells hold it only by
    their raster, so the match lands within a cell of where the prediction put it. The error of
    every one-scan increment must lie within the claimed 95 % bound (1.96 sigma of its two ends'
    covariances) about as often as a 95 % bound says, in both directions, and the bound must
    not be so wide that it says nothing (its median within 3x the error's spread)."""
    truth = [(14.0 + 0.5 * k / RATE_HZ, 18.0, 0.0) for k in range(int(37.0 / 0.5 * RATE_HZ))]
    rng = np.random.default_rng(3)
    odo = DriftingOdometry(rng, pose=truth[0])
    m = ScanMatcher(SlamConfig(), initial_pose=truth[0])
    res = []
    for k, (r, a) in enumerate(_scans(truth, rng)):
        if k:
            odo.step(truth[k - 1], truth[k])
        res.append(m.process(k / RATE_HZ, r, a, odom=odo.pose))
    rows = []
    for i in range(len(res) - 1):
        a, b = res[i], res[i + 1]
        if a.status not in ("tracking", "degenerate") or b.status not in ("tracking", "degenerate"):
            continue
        d_true = between(truth[i], truth[i + 1])
        d_est = between(a.pose, b.pose)
        th = a.pose[2]
        rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
        cov = rot @ (a.covariance[:2, :2] + b.covariance[:2, :2]) @ rot.T
        rows.append((d_est[0] - d_true[0], d_est[1] - d_true[1], math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])))
    e = np.asarray(rows)
    assert len(e) > 0.95 * (len(res) - 1)
    for axis, name in ((0, "along"), (1, "across")):
        err, sigma = e[:, axis], e[:, 2 + axis]
        outside = float(np.mean(np.abs(err) > 1.96 * sigma))
        print(f"{name} the corridor: error std {err.std():.4f} m, p95 |error| {np.percentile(np.abs(err), 95):.4f} m; "
              f"claimed sigma median {np.median(sigma):.4f} m; outside the 95 % bound {outside:.1%}")
        assert outside < 0.15, name
        assert np.median(sigma) < 3.0 * err.std(), name
