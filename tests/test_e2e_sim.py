"""End to end: the whole daemon in the embedded simulated world drives to the seed's goal.

The robot's code is the robot's: LiDAR emulator -> pty -> RPLIDAR driver -> scan matcher
(virtual odometry) -> AMCL -> planner -> tracker/controller -> i2c_writer -> simulated I2C ->
MCU emulator -> physics. The ground truth is read only here, for the assertions.

1. In-process (the same code path as ``amrd sim --goal``): arrival within T of the goal
   (3.8, 2.8) in the seed room, and the true footprint never touched an obstacle -- checked on
   every physics step by the physics, and re-checked here on the whole truth history. The same
   drive proves AMCL's accuracy criteria (issue 5) through the pipeline: every ``amcl/pose``
   against the truth at its stamp (interpolated in the world's truth history) -- mean position
   error <= 3 cm, mean heading error <= 1 deg, and the 95 % covariance ellipse (chi-square 2 dof,
   5.991, on the x-y block) contains the true position on at least 90 % of the updates.
2. ``amrd sim --goal 1.0 0.5`` as a subprocess with 10 % of the I2C bytes corrupted and UART
   corruption on: exit status 0 and the result paragraph. A goal 1.1 m away goes through the
   same command line, lifecycle and corrupted links as the seed's 4.7 m drive (which 1. covers)
   in a quarter of the time.
"""

import argparse
import asyncio
import contextlib
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import free_tcp_port

REPO = Path(__file__).resolve().parents[1]
GOAL = (3.8, 2.8)
NEAR_GOAL = (1.0, 0.5)  # straight ahead of the start, left of the central obstacle
DRIVE_TIMEOUT_S = 90.0  # sim seconds after the goal was accepted
CHI2_2DOF_95 = 5.991


def sim_args(**kw) -> argparse.Namespace:
    ns = argparse.Namespace(config="etc/sim.yaml", goal=list(GOAL), time_scale=None, map_file=None, start=None,
                            i2c_corruption=None, uart_corruption=None, mcu_lag=None, timeout=DRIVE_TIMEOUT_S,
                            localization_timeout=30.0, seed=None, listen=f"tcp/127.0.0.1:{free_tcp_port()}",
                            log_level="warning", quiet=True)
    for k, v in kw.items():
        setattr(ns, k, v)
    return ns


def amcl_accuracy(poses, world) -> dict:
    """Each AMCL pose against the truth at its stamp: mean position / heading error and the share
    of updates whose 95 % x-y covariance ellipse contains the true position."""
    from amrd.geometry import wrap_angle

    hist = world.history
    pos, head, nees, std, inside, outside_history = [], [], [], [], 0, 0
    for p in poses:
        truth = hist.pose_at(p.stamp)  # None after the newest sample: not guessed
        if truth is None:
            outside_history += 1
            continue
        tx, ty, tth = truth
        d = np.array([tx - p.x, ty - p.y])
        pos.append(math.hypot(*d))
        head.append(abs(wrap_angle(p.theta - tth)))
        cov = np.asarray(p.covariance, dtype=np.float64)[:2, :2]
        std.append(math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov)[-1]))))
        try:
            m2 = float(d @ np.linalg.solve(cov, d))  # squared Mahalanobis distance (NEES, 2 dof)
        except np.linalg.LinAlgError:  # a singular covariance contains nothing but its mean
            m2 = math.inf
        nees.append(m2)
        inside += m2 <= CHI2_2DOF_95
    n = len(pos)
    if n == 0:
        return {"n": 0, "mean_pos_m": math.inf, "mean_heading_deg": math.inf, "inside_95": 0.0,
                "text": f"AMCL: no amcl/pose with a truth at its stamp ({len(poses)} received)"}
    pos_a, head_a = np.array(pos), np.degrees(np.array(head))
    out = {"n": n, "mean_pos_m": float(pos_a.mean()), "mean_heading_deg": float(head_a.mean()),
           "inside_95": inside / n}
    out["text"] = (f"AMCL through the pipeline: {n} updates ({outside_history} without truth); position error "
                   f"mean {100 * out['mean_pos_m']:.2f} cm, p95 {100 * np.percentile(pos_a, 95):.2f} cm, max "
                   f"{100 * pos_a.max():.2f} cm; heading error mean {out['mean_heading_deg']:.2f} deg, max "
                   f"{head_a.max():.2f} deg; true position inside the 95 % ellipse on {100 * out['inside_95']:.1f} % "
                   f"of the updates (largest position std dev median {100 * np.median(std):.1f} cm; NEES median "
                   f"{np.median(nees):.2f}, 1.39 if the covariance were exact)")
    return out


@pytest.mark.slow
@pytest.mark.timeout(150)
async def test_daemon_in_sim_drives_to_the_goal_without_touching_an_obstacle():
    from amrd.cli import sim as sim_cli
    from amrd.messages.types import Pose
    from amrd.simulation import drive_to_goal, sim_daemon

    args = sim_args()
    config = sim_cli.build_config(args)
    amcl_poses: list = []
    async with sim_daemon(config) as run:
        world = run.world
        amcl_sub = run.bus.subscribe("amcl/pose", Pose, maxsize=4096)  # every update, none dropped

        async def record() -> None:
            async for p in amcl_sub:
                amcl_poses.append(p)

        recorder = asyncio.ensure_future(record())
        try:
            result = await drive_to_goal(run, args.goal, timeout_s=args.timeout, localize_timeout_s=args.localization_timeout)
            await run.clock.sleep(0.3)  # the updates of the last scans still on their way
        finally:
            recorder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await recorder
            amcl_sub.close()
        paragraph = sim_cli.result_paragraph(result, run, args.goal)
        code = sim_cli.exit_code(result, run)
    print(paragraph)
    accuracy = amcl_accuracy(amcl_poses, world)
    print(accuracy["text"])
    assert code == sim_cli.EXIT_REACHED and result.outcome == "succeeded", paragraph
    st = world.state
    T = config.tracker.threshold_m
    assert math.hypot(st.x - GOAL[0], st.y - GOAL[1]) <= T, paragraph
    # the footprint never touched an obstacle: the physics refused no step ...
    assert world.physics.collisions == 0 and world.physics.collision_events == 0, paragraph
    # ... and every recorded true pose is clear (independent re-check of the whole run)
    hist = world.history.array()
    assert len(hist) > 100 and not hist[:, 6].any()
    for row in hist[:: max(1, len(hist) // 2000)]:
        c = world.physics.contact((row[1], row[2], row[3]))
        assert not c.collides, f"footprint on an obstacle at {tuple(row[1:4])}"
    assert world.physics.distance_m > math.hypot(*GOAL)  # it went round the obstacle
    errs = [e for _, e, _ in result.samples if math.isfinite(e)]
    assert errs and sum(errs) / len(errs) < 0.05, "mean localization error (robot belief vs truth)"
    # AMCL's accuracy criteria (issue 5) on the same drive
    assert accuracy["n"] >= 100, accuracy["text"]  # the filter updated all along the route
    assert accuracy["mean_pos_m"] <= 0.03, accuracy["text"]
    assert accuracy["mean_heading_deg"] <= 1.0, accuracy["text"]
    assert accuracy["inside_95"] >= 0.90, accuracy["text"]


@pytest.mark.slow
@pytest.mark.timeout(150)
def test_amrd_sim_goal_arrives_with_i2c_and_uart_corruption():
    port = free_tcp_port()
    cmd = [sys.executable, "-m", "amrd", "sim", "--goal", str(NEAR_GOAL[0]), str(NEAR_GOAL[1]),
           "--i2c-corruption", "0.1", "--uart-corruption", "0.01", "--timeout", str(DRIVE_TIMEOUT_S),
           "--localization-timeout", "30", "--listen", f"tcp/127.0.0.1:{port}", "--log-level", "warning"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=140, check=False)
    out = proc.stdout
    print(out[-3000:])
    print(proc.stderr[-3000:], file=sys.stderr)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{out[-2000:]}\n{proc.stderr[-2000:]}"
    assert "Reached the goal (1, 0.5)" in out
    m = re.search(r"Final true position \(([-\d.]+), ([-\d.]+)\), ([\d.]+) m from the goal", out)
    assert m, out[-2000:]
    assert float(m.group(3)) <= 0.25
    assert "Collisions: 0" in out
    assert re.search(r"distance left +[\d.]+ m", out)  # progress lines were printed
