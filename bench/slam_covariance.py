"""Is the scan matcher's covariance honest? Its increments' errors against the truth, along the
robot's heading (in the hospital's corridors: along the corridor) and across it, against the
covariance it claims for them.

The drive is ``bench_floor_localization``'s: the hospital floor's five trips among the
scenario's ten people, the sim A3's scans (range noise 1-2.5 %, dropouts), 15 Hz, the matcher
with the shipped ``slam`` config, without odometry or with the drifting wheel odometry the
hospital scenario gives it (2 % scale, 1 deg/m). For every pair of matched scans ``B`` scans
apart while the robot moves, the error of the estimated increment (in the estimate's frame at
the first scan) is compared with

- ``match``: the sum of the two matches' own covariances (``MatchResult.covariance``: what
  mapping mode publishes on ``slam/pose`` and what the loop closure weighs the front end's edges
  by), as if each match's error against its map were independent of the other's;
- ``odom`` (with wheel odometry): the step's covariance AMCL reads from two ``odom`` poses'
  accumulated covariances (``ScanMatcher.odom_covariance``, ``amrd.amcl.filter.odom_step_covariance``,
  what ``amcl.odom_use_covariance`` spreads the cloud by).

Printed per baseline and direction: the error's std and 95th percentile of its size, the claimed
sigma's median, and the share of increments outside the claimed 95 % bound (1.96 sigma; an
honest covariance has about 5 % there). Offline numerics, not timings: run it outside the
benchmark lock, ``python -m bench.slam_covariance [--seed N] [--odometry none,wheel]``.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

BASELINES = (1, 5, 15)  # scans: one scan, a third of a second, a second at 15 Hz


def drive(seed: int, wheel_odometry: bool):
    """(truth, estimates, match covariances, odom covariances, statuses) of the drive."""
    try:
        from bench import bench_floor_localization as floor
    except ImportError:  # run as a script from bench/
        import bench_floor_localization as floor  # type: ignore[no-redef]
    from amrd.sim.synthetic import DriftingOdometry
    from amrd.slam.matcher import ScanMatcher

    w = floor._floor(1.0, 5.0)
    truth, rate = w["truth"], w["rate"]
    rng = np.random.default_rng(seed)
    odo = DriftingOdometry(rng, pose=tuple(truth[0]))
    m = ScanMatcher(w["config"].slam, initial_pose=tuple(truth[0]), laser_pose=floor.MOUNT)
    poses, covs, odom_covs, status = [], [], [], []
    for k in range(len(truth)):
        if k:
            odo.step(tuple(truth[k - 1]), tuple(truth[k]))
        r, b = floor._scan(w, tuple(float(v) for v in truth[k]), k / rate, rng)
        res = m.process(k / rate, r, b, odom=odo.pose if wheel_odometry else None)
        poses.append(res.pose)
        covs.append(res.covariance)
        odom_covs.append(m.odom_covariance)
        status.append(res.status)
    return np.asarray(truth), np.asarray(poses), np.asarray(covs), np.asarray(odom_covs), status, m


def increments(truth, poses, covs, odom_covs, status, baseline: int, wheel_odometry: bool) -> dict[str, np.ndarray]:
    """Rows (error along, error across, claimed sigma along, across) per claim ('match', 'odom')."""
    from amrd.amcl.filter import odom_step_covariance
    from amrd.geometry import between

    good = {"tracking", "degenerate"}
    rows: dict[str, list[tuple[float, float, float, float]]] = {"match": [], "odom": []}
    for k in range(baseline, len(poses), baseline):
        i = k - baseline
        if status[i] not in good or status[k] not in good:
            continue
        d_true = between(tuple(truth[i]), tuple(truth[k]))
        if math.hypot(d_true[0], d_true[1]) < 1e-3:
            continue  # standing at a goal: no heading to be along
        d_est = between(tuple(poses[i]), tuple(poses[k]))
        ex, ey = d_est[0] - d_true[0], d_est[1] - d_true[1]
        th = poses[i][2]
        rot = np.array([[math.cos(th), math.sin(th)], [-math.sin(th), math.cos(th)]])
        c = rot @ (covs[i][:2, :2] + covs[k][:2, :2]) @ rot.T
        rows["match"].append((ex, ey, math.sqrt(max(c[0, 0], 0.0)), math.sqrt(max(c[1, 1], 0.0))))
        if wheel_odometry:
            q = odom_step_covariance(tuple(poses[i]), odom_covs[i], tuple(poses[k]), odom_covs[k])
            if q is not None:
                rows["odom"].append((ex, ey, math.sqrt(max(q[0, 0], 0.0)), math.sqrt(max(q[1, 1], 0.0))))
    return {name: np.asarray(r).reshape(-1, 4) for name, r in rows.items() if r}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.slam_covariance", description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--odometry", default="none,wheel", help="comma-separated: none, wheel")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    kinds = [k for k in args.odometry.split(",") if k]
    for kind in kinds:
        if kind not in ("none", "wheel"):
            ap.error(f"--odometry: expected none or wheel, got {kind!r}")
    print("scan matcher covariance on the hospital floor with its ten people: increment errors (m) against the "
          "claimed sigma; 'outside' is the share beyond the claimed 95 % bound (honest: about 5 %)")
    print("| odometry | claim | baseline scans | increments | direction | error std | p95 abs error | claimed sigma median | outside |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in kinds:
        wheel = kind == "wheel"
        truth, poses, covs, odom_covs, status, m = drive(args.seed, wheel)
        for b in BASELINES:
            for claim, e in increments(truth, poses, covs, odom_covs, status, b, wheel).items():
                for axis, direction in ((0, "along"), (1, "across")):
                    err, sigma = e[:, axis], e[:, 2 + axis]
                    outside = float(np.mean(np.abs(err) > 1.96 * sigma))
                    print(f"| {kind} | {claim} | {b} | {len(e)} | {direction} | {err.std():.4f} | "
                          f"{np.percentile(np.abs(err), 95):.4f} | {np.median(sigma):.4f} | {outside:.1%} |", flush=True)
        print(f"  ({kind}: {len(poses)} scans, lost {m.lost_scans}, recoveries {m.recoveries}, jumps {m.jumps})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
