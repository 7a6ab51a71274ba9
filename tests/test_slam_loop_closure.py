"""Loop closure behind the front end (amrd/slam/loopclosure.py) on the seed room: a front end
that drifts (its poses bent on purpose; the scans are ray-cast at the true poses) is pulled
back when the robot comes round again; an injected false loop is dropped and moves nothing;
the offline run with loop closure on a real matcher."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from amrd.config.slam import SlamConfig
from amrd.geometry import between, compose
from amrd.maps import load_map
from amrd.sim.raycast import RayCaster
from amrd.slam.logs import LogScan
from amrd.slam.loopclosure import LoopCloser, LoopEvent
from amrd.slam.matcher import TRACKING
from amrd.slam.offline import run_offline
from amrd.slam.posegraph import EDGE_LOOP

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEED_ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")
BEARINGS = np.linspace(-math.pi, math.pi, 360, endpoint=False)


@pytest.fixture(scope="module")
def room():
    return RayCaster(load_map(SEED_ROOM).grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)


def laps(n_laps: int, v=0.4, w=1.2, rate_hz=10.0):
    """Laps round the seed room's central obstacle (straight legs, turns in place)."""
    corners = [(3.8, 0.0), (3.8, 2.9), (0.6, 2.9), (0.6, 0.0)] * n_laps
    poses = [(0.6, 0.0, 0.0)]
    x, y, th = poses[0]
    dt = 1.0 / rate_hz
    for x1, y1 in corners:
        goal = math.atan2(y1 - y, x1 - x)
        while abs(math.remainder(goal - th, 2 * math.pi)) > 1e-9:
            d = math.remainder(goal - th, 2 * math.pi)
            th = math.remainder(th + max(-w * dt, min(w * dt, d)), 2 * math.pi)
            poses.append((x, y, th))
        n = int(math.ceil(math.hypot(x1 - x, y1 - y) / (v * dt)))
        x0, y0 = x, y
        for k in range(1, n + 1):
            x, y = x0 + (x1 - x0) * k / n, y0 + (y1 - y0) * k / n
            poses.append((x, y, th))
    return poses


def scan(caster, pose, rng):
    r = caster.scan(pose, BEARINGS, 25.0)
    r = r + rng.normal(0.0, 0.005, r.shape)
    ok = np.isfinite(r)
    return r[ok], BEARINGS[ok]


def config(**loop):
    # small submaps for a small room: a loop is searched once two submaps lie behind the robot;
    # key poses (and searches) every 0.3 m, not the default 0.5 m: the room's legs are 3 m and
    # its front end drifts 3 % a metre, so the last correction must come from near the end; the
    # graph's model of the front end's heading drift is that drift (``drifted``: 0.03 rad/m; the
    # matcher's on the simulated hospital route: 0.0035 rad at most over 327 m)
    return SlamConfig().replaced(size_cells=512, loop_closure={**SlamConfig().loop_closure.model_dump(),
                                                               "submap_nodes": 10, "optimise_every_loops": 1,
                                                               "node_distance_m": 0.3, "search_every_nodes": 3,
                                                               "odometry_sigma_rad_per_m": 0.03, **loop})


def drifted(truth, heading_drift_per_m=0.03, scale=1.02):
    """The front end's poses with a heading drift and a scale error that grow as it travels."""
    out = [truth[0]]
    for a, b in zip(truth[:-1], truth[1:]):
        d = between(a, b)
        dist = math.hypot(d[0], d[1])
        out.append(compose(out[-1], (d[0] * scale, d[1] * scale, d[2] + heading_drift_per_m * dist)))
    return out


def feed(closer, truth, fe, caster, rng):
    for i, (p, q) in enumerate(zip(truth, fe)):
        r, a = scan(caster, p, rng)
        pts = np.column_stack([r * np.cos(a), r * np.sin(a)])
        closer.add(0.1 * i, q, np.diag([1e-4, 1e-4, 1e-5]), pts, TRACKING)


def errors(poses, truth):
    p, t = np.asarray(poses), np.asarray(truth)
    return np.hypot(p[:, 0] - t[:, 0], p[:, 1] - t[:, 1])


@pytest.fixture(scope="module")
def looped(room):
    """Three laps of a drifting front end through the loop closer: (truth, front end, closer)."""
    rng = np.random.default_rng(3)
    truth = laps(3)
    fe = drifted(truth)
    closer = LoopCloser(config())
    closer.warm_up()
    feed(closer, truth, fe, room, rng)
    closer.finish()
    return truth, fe, closer


def test_a_drifting_front_end_is_pulled_back_round_the_loop(looped):
    truth, fe, closer = looped
    stamps = 0.1 * np.arange(len(truth))
    out = closer.corrected(stamps, np.asarray(fe))
    before, after = errors(fe, truth), errors(out, truth)
    print(f"loops: {closer.candidates} searched, {closer.accepted_loops} accepted, {closer.rejected_loops} dropped; "
          f"position error worst {before.max():.2f} -> {after.max():.2f} m, final {before[-1]:.2f} -> {after[-1]:.2f} m")
    assert before.max() > 1.0  # the front end's drift is real
    assert closer.accepted_loops >= 3
    assert after.max() < 0.3 * before.max()
    assert after[-1] < 0.15
    # the map drawn again from the optimised key poses: the room's walls where they are
    grid = closer.render().to_occupancy_grid()
    truth_grid = load_map(SEED_ROOM).grid
    occ = np.argwhere(grid.data == 100)
    wx = grid.origin[0] + (occ[:, 1] + 0.5) * grid.resolution
    wy = grid.origin[1] + (occ[:, 0] + 0.5) * grid.resolution
    c = ((wx - truth_grid.origin[0]) / truth_grid.resolution).astype(int)
    rr = ((wy - truth_grid.origin[1]) / truth_grid.resolution).astype(int)
    near = np.zeros(len(c), bool)
    for dr in (-2, -1, 0, 1, 2):
        for dc in (-2, -1, 0, 1, 2):
            cc, r2 = np.clip(c + dc, 0, truth_grid.width - 1), np.clip(rr + dr, 0, truth_grid.height - 1)
            near |= truth_grid.data[r2, cc] == 100
    assert near.mean() > 0.9


def test_the_map_from_the_optimised_poses_draws_the_scans_between_key_poses_too(looped):
    """``render`` draws the scans kept between key poses (one every ``render_distance_m``), each
    moved with the optimised key pose before it, in the order they came; the map stays right."""
    import copy

    closer = looped[2]
    cfg = closer.cfg
    kept = closer.render_scans
    assert len(kept) > len(closer.estimate)  # key poses every 0.3 m, kept scans every 0.1 m
    drawn = list(closer.scans_to_draw(0, 0))
    # key pose k, then the scans kept after it (before key pose k + 1), each at the optimised key
    # pose composed with the front end's motion since it
    want = []
    for k in range(len(closer.estimate)):
        want.append((closer.estimate[k], closer.points[k]))
        want += [(compose(closer.estimate[i], between(closer.frontend[i], fe)), closer.kept_points(j))
                 for j, (i, fe, _) in enumerate(kept) if i == k]
    assert len(drawn) == len(want) == len(closer.estimate) + len(kept)
    for (pose, pts), (pose_w, pts_w) in zip(drawn, want):
        assert np.allclose(pose, pose_w, atol=1e-12) and np.array_equal(pts, pts_w)
    for (_i, a, _p), (_j, b, _q) in zip(kept[:-1], kept[1:]):
        assert math.hypot(b[0] - a[0], b[1] - a[1]) >= cfg.render_distance_m or abs(math.remainder(b[2] - a[2], math.tau)) >= cfg.render_angle_rad

    truth_grid = load_map(SEED_ROOM).grid

    def on_walls(grid):
        occ = np.argwhere(grid.data == 100)
        c = ((grid.origin[0] + (occ[:, 1] + 0.5) * grid.resolution - truth_grid.origin[0]) / truth_grid.resolution).astype(int)
        r = ((grid.origin[1] + (occ[:, 0] + 0.5) * grid.resolution - truth_grid.origin[1]) / truth_grid.resolution).astype(int)
        near = np.zeros(len(c), bool)
        for dr in (-2, -1, 0, 1, 2):
            for dc in (-2, -1, 0, 1, 2):
                near |= truth_grid.data[np.clip(r + dr, 0, truth_grid.height - 1), np.clip(c + dc, 0, truth_grid.width - 1)] == 100
        return int(near.sum()), float(near.mean())

    keys_only = copy.deepcopy(closer)
    keys_only.render_scans.clear()
    grid_all, grid_keys = closer.render().to_occupancy_grid(), keys_only.render().to_occupancy_grid()
    n_all, share_all = on_walls(grid_all)
    n_keys, share_keys = on_walls(grid_keys)
    print(f"wall cells drawn: key poses only {n_keys} ({100 * share_keys:.1f} % on true walls), "
          f"with the kept scans {n_all} ({100 * share_all:.1f} %)")
    # the room's walls are seen from every key pose (0.3 m apart): the kept scans change the
    # map, not what it holds (on the hospital route, key poses 0.5 m apart, they add walls:
    # bench.slam_hospital)
    assert grid_all.data.shape != grid_keys.data.shape or not np.array_equal(grid_all.data, grid_keys.data)
    assert share_all > 0.9


def test_an_injected_false_loop_is_dropped_and_bends_nothing(looped):
    import copy

    closer = copy.deepcopy(looped[2])
    clean = np.asarray(closer.estimate)
    # a loop 1.5 m and 0.3 rad off between two key poses a lap apart
    n = closer.graph.nodes
    i, j = n // 4, n // 4 + n // 3
    z = compose(between(closer.estimate[i], closer.estimate[j]), (1.5, 0.0, 0.3))
    info = np.diag([1 / 0.05 ** 2, 1 / 0.05 ** 2, 1 / 0.01 ** 2])
    bad = closer.graph.add_edge(i, j, z, info, EDGE_LOOP)
    closer.optimise()
    assert bad in closer.graph.dropped
    moved = np.hypot(*(np.asarray(closer.estimate)[:, :2] - clean[:, :2]).T)
    assert moved.max() < 0.02


def test_a_lone_loop_enters_the_graph_only_when_a_second_one_agrees_or_its_score_is_strong(looped):
    """A false loop 3 m off next to true ones: the optimisation's chi-square test cannot tell
    which of two loops is false, so a loop waits for a second that closes a consistent cycle
    with it, or needs a strong score alone."""
    import copy

    truth, _fe, base = looped
    closer = copy.deepcopy(base)
    closer._candidates.clear()
    t = [truth[int(round(s / 0.1))] for s in closer.node_stamps]
    n = len(t)
    q1 = n - 12
    sm = min(closer.submaps[: len(closer.submaps) // 2],
             key=lambda s: math.hypot(t[s.first_node][0] - t[q1][0], t[s.first_node][1] - t[q1][1]))

    def event(q, offset, score):
        # the key pose where it is in the submap's frame, moved by offset (in its own frame)
        pose = compose(sm.anchor, compose(between(t[sm.first_node], t[q]), offset))
        return LoopEvent(q, sm.index, score, 0.9, pose, False, 0.0)

    loops = closer.graph.loop_edges
    false = event(q1, (3.0, 0.0, 0.0), 0.7)
    assert not closer.propose(false) and closer.graph.loop_edges == loops  # alone, not strong: it waits
    first_true = event(q1 + 3, (0.0, 0.0, 0.0), 0.7)
    assert not closer.propose(first_true) and closer.graph.loop_edges == loops  # the false one disagrees
    second_true = event(q1 + 6, (0.0, 0.0, 0.0), 0.7)
    assert closer.propose(second_true)  # agrees with the first true one: both go in, the false one does not
    assert closer.graph.loop_edges == loops + 2
    assert first_true.accepted and second_true.accepted and not false.accepted
    closer._candidates.clear()
    strong_false = event(n - 1, (3.0, 0.0, 0.0), closer.cfg.lone_loop_min_score)
    assert closer.propose(strong_false) and strong_false.accepted  # strong enough alone (the optimisation judges it)
    waiting = event(n - 4, (0.0, 0.0, 0.0), 0.75)
    assert not closer.propose(waiting)  # a true loop the strong false one contradicts
    assert closer.graph.loop_edges == loops + 3


def test_offline_run_with_loop_closure_returns_optimised_poses(room):
    rng = np.random.default_rng(5)
    truth = laps(2)
    scans = []
    for i, p in enumerate(truth):
        r, a = scan(room, p, rng)
        scans.append(LogScan(0.1 * i, r, a, where=f"#{i}"))
    res = run_offline(scans, config(), loop_closure=True)
    assert res.loop_closer is not None and res.frontend_poses is not None
    assert res.poses.shape == res.frontend_poses.shape == (len(truth), 3)
    assert np.all(np.isfinite(res.poses))
    assert res.loop_closer.graph.nodes > 20 and res.loop_s > 0.0
    # the front end is already right here: loop closure must not make it worse
    rel = lambda p: np.asarray([between(tuple(p[0]), tuple(q)) for q in p])  # noqa: E731
    t = rel(np.asarray(truth))
    assert errors(rel(res.poses), t).max() <= errors(rel(res.frontend_poses), t).max() + 0.02
    off = run_offline(scans, config(), loop_closure=False)
    assert off.loop_closer is None and off.frontend_poses is None


def test_amrd_slam_loop_closure_cli_on_a_robotlaser_log(room, tmp_path, capsys):
    """``amrd slam`` (loop closure on by default) on a CARMEN ROBOTLASER1 log (180 beams over 180 degrees, the
    hospital log's kind) of two laps: it prints what the back end did and writes the trajectory
    and the map drawn from the optimised poses, read back by the map reader; ``--no-loop-closure``
    runs the matcher alone."""
    from amrd.cli.main import main as amrd_main
    from amrd.slam.offline import read_trajectory

    rng = np.random.default_rng(6)
    truth = laps(2)
    bear = np.radians(np.arange(180) - 90.0)
    lines = []
    for i, p in enumerate(truth):
        r = room.scan(p, bear, 25.0)
        r = np.where(np.isfinite(r), r + rng.normal(0.0, 0.005, r.shape), 81.9)
        odom = " ".join(f"{v:.6f}" for v in p)
        lines.append(f"ROBOTLASER1 0 {-math.pi / 2:.6f} {math.pi:.6f} {math.radians(1):.6f} 81.9 0.01 0 180 "
                     + " ".join(f"{v:.3f}" for v in r) + f" 0 {odom} {odom} 0 0 0 0 0 {0.1 * i:.3f} host {0.1 * i:.3f}")
    log = tmp_path / "laps.log"
    log.write_text("\n".join(lines) + "\n")
    cfg = tmp_path / "amrd.yaml"
    cfg.write_text("slam:\n  size_cells: 512\n  loop_closure:\n    submap_nodes: 10\n    optimise_every_loops: 1\n")
    out = tmp_path / "traj.txt"
    rc = amrd_main(["slam", "--log", str(log), "--out", str(out), "--config", str(cfg),  # loop closure on by default
                    "--map-out", str(tmp_path / "laps"), "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "loop closure:" in text and "loops accepted" in text and "optimisations in" in text
    assert "(drawn from the optimised poses)" in text
    off = tmp_path / "front_end.txt"
    assert amrd_main(["slam", "--log", str(log), "--out", str(off), "--config", str(cfg), "--no-loop-closure", "--quiet"]) == 0
    assert "loop closure:" not in capsys.readouterr().out
    assert len(read_trajectory(off)[0]) == len(truth)
    stamps, poses = read_trajectory(out)
    assert len(stamps) == len(truth) and np.isfinite(poses).all()
    grid = load_map(tmp_path / "laps.yaml").grid
    assert (grid.data == 100).sum() > 200


async def test_the_live_scan_matcher_closes_loops_off_the_scan_path(room, tmp_path):
    """Mapping mode with loop closure over a real zenoh session: the back end runs on its own
    thread (the scan path only queues), loops are found and optimised, the pose is published in
    the optimised frame and the published and saved map is the one drawn from the graph."""
    import asyncio

    from amrd.clock import Clock
    from amrd.messages.types import OccupancyGridMsg, Pose
    from amrd.services.scan_matcher import ScanMatcherService

    from test_mapserver_service import running
    from test_slam_service import scan_msg, slam_buses, wait_for

    loop = {**SlamConfig().loop_closure.model_dump(), "enabled": True, "submap_nodes": 4, "node_distance_m": 0.2,
            "optimise_every_loops": 1}
    async with slam_buses({"mode": "mapping", "map_publish_period_s": 0.3, "map_dir": str(tmp_path),
                           "loop_closure": loop}) as (config, bus, client):
        async with running(ScanMatcherService, config, bus, Clock(), start_timeout_s=60) as svc:
            assert svc.loops is not None
            poses = client.subscribe("slam/pose", Pose, maxsize=500)
            maps = client.subscribe("slam/map", OccupancyGridMsg, maxsize=2)
            await asyncio.sleep(0.5)
            truth = laps(1, v=1.5, w=2.0, rate_hz=15.0)
            truth = truth[: len(truth) // 2]  # half a lap: in this room every submap sees all of it
            for k, p in enumerate(truth):
                client.publish("scan", scan_msg(room, (p[0] - 0.6, p[1], p[2]), 10.0 + k / 15, n=360))
                await wait_for(lambda: svc.health.counters["scans"] >= k + 1)
            await wait_for(lambda: svc.loops.backlog == 0 and svc.health.counters.get("optimisations", 0) >= 1, timeout=20)
            h = svc.health.counters
            assert h["key_poses"] > 15 and h["loops_accepted"] >= 1 and h["loop_errors"] == 0
            assert h["state"] == "tracking"
            last = None
            while poses.pending():
                last = await poses.get(timeout=1)
            assert last is not None and last.frame_id == "map"
            end = (truth[-1][0] - 0.6, truth[-1][1])
            assert math.hypot(last.x - end[0], last.y - end[1]) < 0.1
            await wait_for(lambda: svc.loops.grid() is not None)
            msg = await maps.get(timeout=5)
            assert (msg.data == 100).any()
            reply = await client.query("map/save", {"name": "looped"}, timeout=10)
            assert reply["ok"] is True, reply
            assert (load_map(reply["yaml"]).grid.data == 100).sum() > 100


def test_a_corridor_loop_is_ambiguous_a_corner_is_not():
    """The ambiguity of a fit: the best score of the pose moved 0.5 m over its own. Along a
    corridor (two walls, 5 cm cells) the scan fits as well a metre on; in a corner it does not."""
    closer = LoopCloser(SlamConfig())
    grid = np.zeros((100, 400), dtype=np.float32)  # 5 m x 20 m, origin (0, 0)
    grid[30, :] = grid[70, :] = 0.9  # walls at y = 1.5 m and 3.5 m
    xs = np.linspace(-3.0, 3.0, 60)
    pts = np.concatenate([np.column_stack([xs, np.full_like(xs, -0.975)]), np.column_stack([xs, np.full_like(xs, 1.025)])])
    pose = (10.0, 2.5, 0.0)
    assert closer._ambiguity(grid, (0.0, 0.0), pts, pose) > closer.cfg.max_ambiguity
    corner = grid.copy()
    corner[:, 260] = 0.9  # a wall across the corridor at x = 13 m, which the scan sees too
    ys = np.linspace(-0.9, 0.9, 40)
    pts_c = np.concatenate([pts, np.column_stack([np.full_like(ys, 3.025), ys])])
    amb = closer._ambiguity(corner, (0.0, 0.0), pts_c, pose)
    assert amb < closer.cfg.max_ambiguity, amb


def test_background_closer_finds_the_loops_off_the_callers_thread(room):
    """The live service's closer: ``submit`` only queues; its thread closes the loops of a
    drifting front end, and its correction and its map follow. ``close`` joins the thread once
    every queued result is in (a wall bound far from the normal case)."""
    from amrd.slam.loopclosure import BackgroundLoopCloser

    rng = np.random.default_rng(3)
    truth = laps(2)
    fe = drifted(truth)
    bg = BackgroundLoopCloser(config())
    bg.warm_up()
    try:
        for i, (p, q) in enumerate(zip(truth, fe)):
            r, a = scan(room, p, rng)
            bg.submit(0.1 * i, q, np.diag([1e-4, 1e-4, 1e-5]), np.column_stack([r * np.cos(a), r * np.sin(a)]), TRACKING)
        bg.grid()  # asks for one: the thread draws it from the optimised key poses
    finally:
        bg.close(timeout_s=300.0)
    assert not bg._thread.is_alive(), f"the loop-closure thread still has {bg.backlog} results queued"
    fig = bg.figures()
    assert fig["loop_errors"] == 0, bg.last_error
    assert fig["key_poses"] > 20 and fig["loops_accepted"] >= 3 and fig["optimisations"] >= 1, fig
    # the newest front-end pose, corrected, lies nearer the truth than the front end's
    x, y, _ = bg.correct(fe[-1])
    assert math.hypot(x - truth[-1][0], y - truth[-1][1]) < 0.5 * math.hypot(fe[-1][0] - truth[-1][0], fe[-1][1] - truth[-1][1])
    assert bg.grid() is not None


def test_background_closer_flush_optimises_the_loops_found_since_the_last_optimisation(room):
    """``map/save`` flushes the live closer first: every queued result goes in, the loops found
    since the last optimisation are optimised and the grid is drawn from them, so a saved map does
    not miss the last loops (here no optimisation would run before: one every 1000 loops)."""
    from amrd.slam.loopclosure import BackgroundLoopCloser

    rng = np.random.default_rng(3)
    truth = laps(2)
    fe = drifted(truth)
    bg = BackgroundLoopCloser(config(optimise_every_loops=1000))
    bg.warm_up()
    try:
        for i, (p, q) in enumerate(zip(truth, fe)):
            r, a = scan(room, p, rng)
            bg.submit(0.1 * i, q, np.diag([1e-4, 1e-4, 1e-5]), np.column_stack([r * np.cos(a), r * np.sin(a)]), TRACKING)
        assert bg.flush(timeout_s=300.0)
        fig = bg.figures()
        assert fig["loop_errors"] == 0, bg.last_error
        assert fig["loops_accepted"] >= 3 and fig["optimisations"] == 1 and fig["loop_backlog"] == 0, fig
        assert bg.grid() is not None
        x, y, _ = bg.correct(fe[-1])
        assert math.hypot(x - truth[-1][0], y - truth[-1][1]) < 0.5 * math.hypot(fe[-1][0] - truth[-1][0], fe[-1][1] - truth[-1][1])
        assert bg.flush(timeout_s=60.0)  # nothing new: no second optimisation
        assert bg.figures()["optimisations"] == 1
    finally:
        bg.close(timeout_s=60.0)


def test_a_loop_edge_is_measured_from_the_submaps_first_key_pose_or_the_one_drawn_nearest(room):
    """``loop_anchor``: ``first`` measures a loop from the submap's first key pose as it was
    drawn; ``nearest`` from the submap's key pose drawn nearest to where the scan matched, the
    same pose in the submap's frame seen from there; both close the room's loop."""
    rng = np.random.default_rng(3)
    truth = laps(3)
    fe = drifted(truth)
    for anchor in ("first", "nearest"):
        closer = LoopCloser(config(loop_anchor=anchor))
        feed(closer, truth, fe, room, np.random.default_rng(rng.integers(1 << 30)))
        closer.finish()
        _p, ij, z, _L, kind = closer.graph.arrays()
        loops = [e for e in closer.events if e.accepted]
        rows = np.flatnonzero(kind == EDGE_LOOP)
        assert len(loops) == rows.size >= 3
        anchors = set()
        for e, row in zip(loops, rows):
            sm = closer.submaps[e.submap]
            nodes = range(sm.first_node, sm.first_node + sm.nodes)
            want = sm.first_node if anchor == "first" else min(
                nodes, key=lambda k: math.hypot(closer.drawn[k][0] - e.pose[0], closer.drawn[k][1] - e.pose[1]))
            assert tuple(ij[row]) == (want, e.node)
            assert np.allclose(compose(closer.drawn[want], tuple(z[row])), e.pose, atol=1e-9)
            anchors.add(int(ij[row][0]) - sm.first_node)
        if anchor == "nearest":
            assert anchors != {0}  # the loops do not all fall next to their submaps' first key poses
        out = closer.corrected(0.1 * np.arange(len(truth)), np.asarray(fe))
        before, after = errors(fe, truth), errors(out, truth)
        print(f"{anchor}: {len(loops)} loops, position error worst {before.max():.2f} -> {after.max():.2f} m")
        assert after.max() < 0.3 * before.max()
