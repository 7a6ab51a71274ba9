"""Offline front end: the same ``ScanMatcher`` over a recorded log, one pose per scan.

``run_offline`` is pure (scans in, trajectory out); ``amrd slam`` (``amrd/cli/slam.py``) wraps it
with file I/O. Timing covers ``ScanMatcher.process`` only (matching + map update), not parsing.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable

import numpy as np

from ..config.slam import SlamConfig
from ..fsutil import atomic_writer
from .logs import LogScan, read_number_rows
from .loopclosure import LoopCloser
from .matcher import LOST, ScanMatcher


@dataclasses.dataclass
class OfflineResult:
    stamps: np.ndarray  # (N,)
    poses: np.ndarray  # (N, 3)
    status: list[str]
    process_s: np.ndarray  # (N,) wall time of each ScanMatcher.process call
    matcher: ScanMatcher
    frontend_poses: np.ndarray | None = None  # (N, 3) before loop closure (``poses`` is after), None without it
    loop_closer: LoopCloser | None = None
    loop_s: float = 0.0  # wall time of the loop closure (key poses, submaps, searches, optimisation)
    # CPU time of the process over the matcher's calls and over the loop closure's: on a
    # loaded machine the steadier figure of what each costs
    match_cpu_s: float = 0.0
    loop_cpu_s: float = 0.0

    @property
    def lost_scans(self) -> int:
        return sum(1 for s in self.status if s == LOST)


def run_offline(scans: Iterable[LogScan], params: SlamConfig, *, use_odom: bool = False,
                progress: Callable[[int, ScanMatcher], None] | None = None,
                max_scans: int | None = None, laser_pose=(0.0, 0.0, 0.0),
                loop_closure: bool | None = None) -> OfflineResult:
    """Match every scan in order. ``use_odom`` feeds the log's odometry as the prediction;
    ``laser_pose`` is the laser mount when the log does not carry one; ``loop_closure`` (None:
    ``params.loop_closure.enabled``) runs the back end behind the matcher and returns the
    optimised poses (``frontend_poses`` keeps the matcher's)."""
    if loop_closure is None:
        loop_closure = params.loop_closure.enabled
    closer: LoopCloser | None = None
    loop_s = 0.0
    match_cpu = loop_cpu = 0.0
    it = iter(scans)
    matcher: ScanMatcher | None = None
    stamps: list[float] = []
    poses: list[tuple[float, float, float]] = []
    status: list[str] = []
    times: list[float] = []
    for i, scan in enumerate(it):
        if max_scans is not None and i >= max_scans:
            break
        if matcher is None:
            mount = laser_pose
            if scan.laser_pose is not None and all(math.isfinite(v) for v in scan.laser_pose):
                mount = tuple(float(v) for v in scan.laser_pose)  # the log's own laser mount wins
            matcher = ScanMatcher(params, laser_pose=mount)
            matcher.warm_up()
            if loop_closure:
                closer = LoopCloser(params, laser_pose=mount)
                closer.warm_up()
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = matcher.process(scan.stamp, scan.ranges, scan.angles, scan.time_offsets,
                              odom=scan.odom if use_odom else None)
        t1 = time.perf_counter()
        c1 = time.process_time()
        match_cpu += c1 - c0
        times.append(t1 - t0)
        if closer is not None:
            closer.add(scan.stamp, res.pose, res.covariance, matcher.points, res.status)
            loop_s += time.perf_counter() - t1
            loop_cpu += time.process_time() - c1
        stamps.append(scan.stamp)
        poses.append(res.pose)
        status.append(res.status)
        if progress is not None:
            progress(i, matcher)
    if matcher is None:
        raise ValueError("the log holds no laser scans")
    st = np.asarray(stamps)
    fe = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    if closer is None:
        return OfflineResult(st, fe, status, np.asarray(times), matcher, match_cpu_s=match_cpu)
    t1 = time.perf_counter()
    c1 = time.process_time()
    closer.finish()
    out = closer.corrected(st, fe)
    loop_s += time.perf_counter() - t1
    loop_cpu += time.process_time() - c1
    return OfflineResult(st, out, status, np.asarray(times), matcher, fe, closer, loop_s, match_cpu, loop_cpu)


def write_trajectory(path: str | os.PathLike[str], stamps: np.ndarray, poses: np.ndarray) -> None:
    """One line per scan: ``timestamp x y theta``."""
    with atomic_writer(path, "w", encoding="utf-8") as fh:
        for t, (x, y, th) in zip(stamps, poses):
            fh.write(f"{t:.6f} {x:.6f} {y:.6f} {th:.6f}\n")


def write_trajectory_tum(path: str | os.PathLike[str], stamps: np.ndarray, poses: np.ndarray) -> None:
    """TUM RGB-D format (what ``evo`` reads): ``timestamp tx ty tz qx qy qz qw`` per scan, the
    planar pose with z = 0 and the yaw as a rotation about z."""
    with atomic_writer(path, "w", encoding="utf-8") as fh:
        for t, (x, y, th) in zip(stamps, poses):
            fh.write(f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 {np.sin(th / 2):.9f} {np.cos(th / 2):.9f}\n")


def read_trajectory(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    a = read_number_rows(path, 4, exact=True, count_error="expected 'timestamp x y theta', got {n} fields")
    return a[:, 0], a[:, 1:]
