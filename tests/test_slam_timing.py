"""Real-log timing: records out of order and duplicated, irregular clocks (bursts, jitter)."""

import math
import os
from pathlib import Path

import numpy as np
import pytest

from amrd.config.slam import SlamConfig
from amrd.maps import load_map
from amrd.sim.raycast import RayCaster
from amrd.slam import LOST, ScanMatcher
from amrd.slam.logs import LogError, LogScan, TimeOrdered, read_log

from conftest import SIM_OBSTACLE_THRESHOLD

REPO = Path(__file__).resolve().parent.parent
ACES = Path(os.environ.get("AMRD_SLAM_DATA") or REPO.parent / "shared" / "data" / "slam") / "aces"


def rec(stamp, where, value=1.0):
    return LogScan(stamp, np.full(3, value), np.zeros(3), where=str(where))


def test_time_order_reorders_within_the_window_and_drops_exact_duplicates():
    recs = [rec(1.0, 1), rec(1.3, 2), rec(1.1, 3), rec(1.3, 4), rec(1.3, 5, value=2.0), rec(2.0, 6), rec(1.5, 7),
            rec(3.0, 8)]
    o = TimeOrdered(recs, 0.6)
    out = list(o)
    assert [(s.stamp, s.where) for s in out] == [(1.0, "1"), (1.1, "3"), (1.3, "2"), (1.3, "5"), (1.5, "7"),
                                                 (2.0, "6"), (3.0, "8")]
    # line 4 repeats line 2 exactly; line 5 has the same stamp but other readings (kept, in file order)
    assert o.duplicates == 1 and o.reordered == 2 and o.scans == 7
    assert list(TimeOrdered([], 1.0)) == []
    with pytest.raises(ValueError, match="reorder window"):
        TimeOrdered(recs, -1.0)


def flaser(ts, r=1.0):
    return "FLASER 3 %f %f %f 0 0 0 0 0 0 %f host %f\n" % (r, r, r, ts, ts)


def test_a_record_far_out_of_order_is_an_error_naming_its_line(tmp_path):
    p = tmp_path / "late.clf"
    p.write_text("# log\n" + flaser(10.0) + flaser(10.5) + flaser(11.0) + flaser(12.5) + flaser(10.2))
    with pytest.raises(LogError, match=r"timestamp 10.2 is .* earlier than the scan at 5 \(stamp 12.5\): more .*reorder window of 1 s") as ei:
        list(read_log(p, reorder_window_s=1.0))
    assert ei.value.where == "6" and str(p) in str(ei.value)
    # within a wider window it is put back in its place
    o = read_log(p, reorder_window_s=3.0)
    assert [s.stamp for s in o] == [10.0, 10.2, 10.5, 11.0, 12.5] and o.reordered == 1


def test_amrd_slam_prints_reordered_and_duplicate_counts(tmp_path, capsys):
    from amrd.cli.main import main as amrd_main

    rng = np.random.default_rng(3)
    caster = RayCaster(load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bear = np.radians(np.arange(-90.0, 90.0, 1.0))
    lines = []
    for k in range(30):
        r = caster.scan((1.0 + 0.02 * k, 1.5, 0.0), bear) + rng.normal(0.0, 0.005, bear.size)
        r = np.where(np.isfinite(r), r, 50.0)
        ts = 100.0 + 0.2 * k
        lines.append("FLASER 180 %s %f 1.5 0 %f 1.5 0 %f host %f\n" % (" ".join(f"{v:.3f}" for v in r), 1.0 + 0.02 * k,
                                                                      1.0 + 0.02 * k, ts, ts))
    lines[10], lines[11] = lines[11], lines[10]
    lines.insert(20, lines[19])
    p = tmp_path / "drive.clf"
    p.write_text("".join(lines))
    assert amrd_main(["slam", "--log", str(p), "--out", str(tmp_path / "t.txt"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "30 scans in time order; 1 put back in order" in out and "1 exact duplicates dropped" in out


def test_a_burst_of_stamps_cannot_make_a_turn_a_runaway_prediction():
    """The issue's failure: a turn stamped 9 ms after the previous scan read as a turn rate
    (here 0.04 rad / 9 ms = 4.4 rad/s) and extrapolated over the next 0.39 s gap. The robot
    turns 0.04 rad per scan, scans every 0.2 s, stamped in pairs 9 ms apart: the matcher must
    follow without losing track."""
    rng = np.random.default_rng(4)
    caster = RayCaster(load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    m = ScanMatcher(SlamConfig().replaced(size_cells=512))
    t = 0.0
    worst = 0.0
    for k in range(60):
        truth = (0.0, 0.0, 0.04 * k)  # 0.04 rad per scan
        r = caster.scan(truth, bear) + rng.normal(0.0, 0.005, bear.size)
        ok = np.isfinite(r)
        t += 0.009 if k % 2 else 0.391
        res = m.process(t, r[ok], bear[ok])
        assert res.status != LOST, k
        worst = max(worst, abs(math.remainder(res.pose[2] - truth[2], 2 * math.pi)))
        assert abs(m.velocity[2]) < 1.0  # never the 4.4 rad/s reading
    assert math.degrees(worst) < 1.0


@pytest.mark.skipif(not (ACES / "aces.clf.gz").exists(), reason="shared ACES log not beside the repo")
def test_re_timed_aces_keeps_its_trajectory_error():
    """The start of ACES with every stamp jittered by +-50 ms (neighbours swap order): the
    relative-pose error stays that of the original clock, within noise. The whole log and the
    other variants: ``python -m bench slam``."""
    from amrd.slam.evaluation import read_relations
    from bench.slam_variants import jitter, original, run_variant

    scans = []
    for s in read_log(ACES / "aces.clf.gz"):
        if len(scans) >= 1500:
            break
        scans.append(s)
    rel = read_relations(ACES / "aces.relations")
    rel = rel[rel[:, 1] <= scans[-1].stamp]
    cfg = SlamConfig()
    base, _res, _o = run_variant(scans, original, cfg, rel)
    jit, res, o = run_variant(scans, jitter, cfg, rel, seed=1)
    print(f"ACES start: original {base['trans_mean_m']:.4f} m, jittered {jit['trans_mean_m']:.4f} m "
          f"({o.reordered} reordered, lost {res.matcher.lost_scans})")
    assert o.reordered > 0 and res.matcher.lost_scans == 0
    assert jit["trans_mean_m"] < 1.3 * base["trans_mean_m"] + 0.005


def test_re_timed_simulated_building_log_keeps_its_trajectory_error():
    """The ACES check above on a clean checkout: our simulated office building's log (one scan
    every 0.2 s, ``tests/data/sim_building``) with every stamp jittered by +-0.15 s, so
    neighbours swap order; the relation error stays that of the original clock within noise."""
    import functools

    from amrd.slam.evaluation import read_relations
    from bench.slam_variants import jitter, original, run_variant

    sim = REPO / "tests" / "data" / "sim_building"
    scans = list(read_log(sim / "sim_building.clf.gz"))
    rel = read_relations(sim / "sim_building.relations")
    cfg = SlamConfig()
    base, _res, _o = run_variant(scans, original, cfg, rel)
    jit, res, o = run_variant(scans, functools.partial(jitter, amplitude_s=0.15), cfg, rel, seed=1)
    print(f"simulated building: original {base['trans_mean_m']:.4f} m, jittered {jit['trans_mean_m']:.4f} m "
          f"({o.reordered} reordered, lost {res.matcher.lost_scans})")
    assert o.reordered > 0 and res.matcher.lost_scans == 0
    assert jit["trans_mean_m"] < 1.3 * base["trans_mean_m"] + 0.005


def test_a_turn_in_a_pause_stamped_in_a_burst_is_found_without_a_lost_scan():
    """A middleware hands scans on in bursts stamped on receipt: the robot stood, turned 80 deg
    during a 3 s pause of the log, and the scan after the turn is stamped 9 ms after the one
    before it. The stamps say 9 ms; the time went by in the gap before the burst, and the
    recovery search must cover what the robot can do in that time (a window grown by 9 ms
    cannot hold an 80 deg turn)."""
    rng = np.random.default_rng(5)
    caster = RayCaster(load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    m = ScanMatcher(SlamConfig().replaced(size_cells=512))
    start = (1.0, 1.5, 0.0)
    # (stamp, heading): at rest every 0.2 s; the scan before the pause stamped 3 s late (with the burst)
    plan = [(0.2 * k, 0.0) for k in range(15)] + [(5.8, 0.0), (5.809, math.radians(80.0)), (6.0, math.radians(80.0)),
                                                  (6.2, math.radians(80.0))]
    statuses = []
    for t, th in plan:
        truth = (start[0], start[1], th)
        r = caster.scan(truth, bear) + rng.normal(0.0, 0.005, bear.size)
        ok = np.isfinite(r)
        res = m.process(t, r[ok], bear[ok])
        statuses.append(res.status)
    assert LOST not in statuses and m.lost_events == 0, statuses
    assert abs(math.degrees(math.remainder(res.pose[2] - math.radians(80.0), 2 * math.pi))) < 1.0
    assert math.hypot(res.pose[0], res.pose[1]) < 0.05  # the matcher's frame starts at the first scan


def test_a_turn_at_the_end_of_a_long_burst_is_found_without_a_lost_scan():
    """The same pause, handed on in a burst of five scans 9 ms apart, the turn seen by the
    burst's last one: every scan of the burst was taken in the pause that opened it, so the
    recovery search must cover what the robot can do in that pause, however many scans lie
    between (ACES in bursts of four: a 3.7 s pause ending in an 80 deg turn)."""
    rng = np.random.default_rng(6)
    caster = RayCaster(load_map(REPO / "etc" / "maps" / "seed_room.yaml").grid, occupied_threshold=SIM_OBSTACLE_THRESHOLD)
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    m = ScanMatcher(SlamConfig().replaced(size_cells=512))
    start = (1.0, 1.5, 0.0)
    turn = math.radians(80.0)
    plan = ([(0.2 * k, 0.0) for k in range(15)] + [(5.8 + 0.009 * k, 0.0) for k in range(4)]
            + [(5.836, turn), (6.0, turn), (6.2, turn)])
    statuses = []
    for t, th in plan:
        r = caster.scan((start[0], start[1], th), bear) + rng.normal(0.0, 0.005, bear.size)
        ok = np.isfinite(r)
        res = m.process(t, r[ok], bear[ok])
        statuses.append(res.status)
    assert LOST not in statuses and m.lost_events == 0, statuses
    assert abs(math.degrees(math.remainder(res.pose[2] - turn, 2 * math.pi))) < 1.0


def test_short_gaps_beyond_the_clock_noise_are_the_sensors_own_period():
    """A fast sensor (every 25 ms, under velocity_baseline_s) after one 0.5 s dropout: the
    scans after it are no burst of that dropout once their stamps span the baseline, so the
    time the robot may have moved returns to the sensor's period."""
    m = ScanMatcher(SlamConfig().replaced(size_cells=512))
    bear = np.radians(np.arange(-180.0, 180.0, 1.0))
    r = np.full(bear.size, 2.0)
    stamps = [0.025 * k for k in range(5)] + [0.6 + 0.025 * k for k in range(8)]
    for t in stamps:
        m.process(t, r, bear)
    assert m._elapsed(0.025) == pytest.approx(0.025)
