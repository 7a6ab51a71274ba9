"""Log readers (CARMEN, amrd recordings), the offline front end and the relation metric."""

import gzip
import math
import os
from pathlib import Path

import numpy as np
import pytest

from amrd.cli.main import main as amrd_main
from amrd.geometry import between, compose
from amrd.maps import load_map
from amrd.messages.types import LaserScan, Pose
from amrd.slam.evaluation import read_relations, relation_errors
from amrd.slam.logs import CarmenLog, LogError, carmen_beam_angles, read_log, write_recording
from amrd.slam.offline import read_trajectory

REPO = Path(__file__).resolve().parent.parent
ACES = Path(os.environ.get("AMRD_SLAM_DATA") or REPO.parent / "shared" / "data" / "slam") / "aces"
# a building log of our own simulated world, in ACES's formats (make_log.py beside it says how it
# is made): what the ACES tests check, on a clean checkout
SIM_BUILDING = REPO / "tests" / "data" / "sim_building"


def flaser(ranges, laser, robot, ts):
    return ("FLASER %d %s %f %f %f %f %f %f %f host %f\n"
            % (len(ranges), " ".join(f"{r:.2f}" for r in ranges), *laser, *robot, ts, ts - 1.0))


def test_carmen_flaser_conventions(tmp_path):
    p = tmp_path / "a.clf"
    ranges = [1.0] * 179 + [50.0]
    p.write_text("# comment\nPARAM robot_width 0.5\nODOM 0 0 0 0 0 0 1.0 host 0\n"
                 + flaser(ranges, compose((1.0, 2.0, 0.5), (0.1, 0.0, 0.0)), (1.0, 2.0, 0.5), 1.5)
                 + flaser(ranges, compose((1.1, 2.0, 0.5), (0.1, 0.0, 0.0)), (1.1, 2.0, 0.5), 1.7))
    scans = list(CarmenLog(p))
    assert len(scans) == 2
    s = scans[0]
    assert s.stamp == 1.5 and s.odom == (1.0, 2.0, 0.5)
    assert s.angles[0] == pytest.approx(-math.pi / 2) and s.angles[1] - s.angles[0] == pytest.approx(math.radians(1))
    assert np.isinf(s.ranges[-1]) and s.ranges[0] == 1.0  # the 50 m maximum means no return
    assert s.laser_pose == pytest.approx((0.1, 0.0, 0.0), abs=2e-6)  # the mount, from laser vs robot pose
    assert carmen_beam_angles(361)[-1] == pytest.approx(math.pi / 2)
    # gzip is detected by content
    g = tmp_path / "a.clf.gz"
    with gzip.open(g, "wt") as fh:
        fh.write(p.read_text())
    assert [x.stamp for x in read_log(g)] == [1.5, 1.7]


def test_carmen_robotlaser1(tmp_path):
    n = 5
    line = ("ROBOTLASER1 0 -1.0 2.0 0.5 30.0 0.01 0 %d %s 0 0.1 0.2 0.3 0.0 0.0 0.3 0 0 0 0 0 12.5 host 11.5\n"
            % (n, " ".join(["2.0"] * (n - 1) + ["30.0"])))
    p = tmp_path / "r.log"
    p.write_text(line)
    (s,) = list(CarmenLog(p))
    assert s.stamp == 12.5
    np.testing.assert_allclose(s.angles, -1.0 + 0.5 * np.arange(n))
    assert np.isinf(s.ranges[-1]) and s.odom == (0.0, 0.0, 0.3)
    assert s.laser_pose == pytest.approx(between((0.0, 0.0, 0.3), (0.1, 0.2, 0.3)))


@pytest.mark.parametrize("text, problem", [
    ("FLASER x 1 2\n", "beam count"),
    ("FLASER 3 1.0 2.0\n", "fields"),
    ("FLASER 2 1.0 abc 0 0 0 0 0 0 5.0 h 5.0\n", "'abc' is not a number"),
    ("FLASER 2 1.0 1.0 0 0 nan 0 0 0 5.0 h 5.0\n", "non-finite"),
    ("ROBOTLASER1 0 0 1 0.5 30 0 0 3 1 1\n", "truncated"),
])
def test_carmen_errors_name_the_file_and_line(tmp_path, text, problem):
    p = tmp_path / "bad.clf"
    p.write_text("# header\n" + text)
    with pytest.raises(LogError, match=problem) as ei:
        list(CarmenLog(p))
    assert str(p) in str(ei.value)
    assert ei.value.where in ("2", "3")
    with pytest.raises(LogError, match="does not exist"):
        list(read_log(tmp_path / "missing.clf"))


def test_amrd_recording_round_trip_and_errors(tmp_path):
    msgs = []
    for k in range(3):
        n = 4
        msgs.append(Pose(stamp=k * 0.1, frame_id="odom", x=0.1 * k, y=0.0, theta=0.0))
        msgs.append(LaserScan(stamp=k * 0.1, angle=np.linspace(-1, 1, n, dtype=np.float32),
                              range=np.full(n, 2.0, np.float32), quality=np.zeros(n, np.uint8),
                              time_offset=np.linspace(0, 0.05, n, dtype=np.float32)))
    p = tmp_path / "run.amrdlog"
    assert write_recording(p, msgs) == 6
    scans = list(read_log(p))
    assert [s.stamp for s in scans] == pytest.approx([0.0, 0.1, 0.2])
    assert scans[2].odom == pytest.approx((0.2, 0.0, 0.0)) and scans[2].time_offsets[-1] == pytest.approx(0.05)
    data = p.read_bytes()
    (tmp_path / "cut.amrdlog").write_bytes(data[:-5])
    with pytest.raises(LogError, match="truncated"):
        list(read_log(tmp_path / "cut.amrdlog"))
    (tmp_path / "junk.amrdlog").write_bytes(data[:8] + b"\x05\x00\x00\x00hello")
    with pytest.raises(LogError, match="frame 0") as ei:
        list(read_log(tmp_path / "junk.amrdlog"))
    assert "@8" in str(ei.value)


def test_relation_metric():
    rng = np.random.default_rng(0)
    stamps = np.arange(50) * 0.2
    poses = [(0.0, 0.0, 0.0)]
    for _ in range(49):
        poses.append(compose(poses[-1], (rng.uniform(0, 0.2), rng.uniform(-0.02, 0.02), rng.uniform(-0.1, 0.1))))
    poses = np.array(poses)
    rel = []
    for i, j in [(0, 5), (3, 20), (10, 49)]:
        d = between(tuple(poses[i]), tuple(poses[j]))
        rel.append([stamps[i] + 0.05, stamps[j] - 0.05, d[0], d[1], d[2]])  # within the 0.1 s tolerance
    rel.append([100.0, 101.0, 0, 0, 0])  # no scan near: skipped
    e = relation_errors(stamps, poses, np.array(rel))
    assert e.used == 3 and e.skipped == 1 and e.trans.max() < 1e-9 and e.rot_deg.max() < 1e-7
    # the same trajectory in another frame gives the same relative errors
    moved = np.array([compose((5.0, -2.0, 1.0), tuple(p)) for p in poses])
    assert relation_errors(stamps, moved, np.array(rel)).trans.max() < 1e-9
    bad = poses.copy()
    bad[20, 0] += 0.3
    e = relation_errors(stamps, bad, np.array(rel))
    assert e.trans[1] > 0.25 and e.summary()["trans_mean_m"] > 0.08
    # split by the relations' span (the skipped one counts in neither): 0.9 s under 2 s; 3.3 and 7.7 s over
    split = e.by_span(2.0)
    assert split["short"] == 1 and split["long"] == 2
    assert split["short_trans_mean_m"] < 1e-9 and abs(split["long_trans_mean_m"] - 0.5 * (e.trans[1] + e.trans[2])) < 1e-12


@pytest.mark.skipif(not (ACES / "aces.clf.gz").exists(), reason="shared ACES log not beside the repo")
def test_amrd_slam_cli_on_the_start_of_aces(tmp_path, capsys):
    out = tmp_path / "traj.txt"
    rc = amrd_main(["slam", "--log", str(ACES / "aces.clf.gz"), "--out", str(out), "--map-out", str(tmp_path / "aces"),
                    "--max-scans", "400", "--relations", str(ACES / "aces.relations"), "--quiet"])
    assert rc == 0
    stamps, poses = read_trajectory(out)
    assert len(stamps) == 400 and np.isfinite(poses).all()
    assert out.read_text().splitlines()[0].split()[0] == f"{stamps[0]:.6f}"
    text = capsys.readouterr().out
    assert "relations:" in text and "translational" in text
    rel = read_relations(ACES / "aces.relations")
    e = relation_errors(stamps, poses, rel[rel[:, 1] <= stamps[-1]])
    assert e.used > 30 and e.trans.mean() < 0.1  # the published scan-matching baseline is 0.173 m
    grid = load_map(tmp_path / "aces.yaml").grid
    assert (grid.data == 100).sum() > 500 and (grid.data == 0).sum() > 5000
    # a bad log is a clear error and exit code 1
    bad = tmp_path / "bad.clf"
    bad.write_text("FLASER 2 1 1\n")
    assert amrd_main(["slam", "--log", str(bad), "--out", str(tmp_path / "x.txt")]) == 1
    assert f"{bad}:1" in capsys.readouterr().err


def test_amrd_slam_cli_on_our_simulated_building_log(tmp_path, capsys):
    """The ACES check on a clean checkout: ``amrd slam`` on a CARMEN log of a 60 m drive along
    a generated office building's corridor (a SICK-like laser: 180 beams, 1 cm noise written in
    centimetres, 1 % dropouts; ``tests/data/sim_building``), against the truth. Bounds from the
    physics, not from a run: the map has 5 cm cells and the readings 1 cm noise, so a relation
    over 1-5 s is off by well under half a cell (2.5 cm) and 0.5 deg (2.5 cm over the 3 m a
    wall's points lie away); over the drive the pose may drift, not by a corridor's half width."""
    out = tmp_path / "traj.txt"
    rc = amrd_main(["slam", "--log", str(SIM_BUILDING / "sim_building.clf.gz"), "--out", str(out),
                    "--map-out", str(tmp_path / "built"), "--relations", str(SIM_BUILDING / "sim_building.relations"),
                    "--quiet"])
    assert rc == 0
    assert "relations:" in capsys.readouterr().out
    stamps, poses = read_trajectory(out)
    true_stamps, truth = read_trajectory(SIM_BUILDING / "sim_building.truth")
    assert np.array_equal(stamps, true_stamps)  # every scan in the trajectory, none lost to the reader
    rel = read_relations(SIM_BUILDING / "sim_building.relations")
    e = relation_errors(stamps, poses, rel)
    summary = e.summary()
    # the matcher's frame starts at the first scan: into the building's frame through the first true pose
    in_building = np.array([compose(tuple(truth[0]), tuple(p)) for p in poses])
    drift = np.hypot(*(in_building[:, :2] - truth[:, :2]).T)
    print(f"simulated building: {e.used} relations, trans {summary['trans_mean_m']:.4f} m, rot "
          f"{summary['rot_mean_deg']:.3f} deg; drift max {drift.max():.3f} m")
    assert e.used == len(rel) and e.skipped == 0
    assert e.trans.mean() < 0.025 and e.rot_deg.mean() < 0.5, summary
    assert drift.max() < 1.25 / 2, f"drifted {drift.max():.2f} m"
    grid = load_map(tmp_path / "built.yaml").grid
    assert (grid.data == 100).sum() > 500 and (grid.data == 0).sum() > 5000
