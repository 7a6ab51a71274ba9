"""The record bench's verdict on "within 5 %": block ratios and the t-interval of their mean
(numbers only; no benchmark is run here)."""

from __future__ import annotations

import math

import pytest

from bench.bench_record import block_ratios, ratio_summary


def test_block_ratios_pair_each_kinds_legs_with_the_no_recorder_legs_of_their_block():
    off = [10.0, 12.0, 20.0, 22.0, 30.0]  # the fifth leg has no block of its own
    kind = [11.0, 13.2, 21.0, 21.0]
    assert block_ratios(off, kind) == pytest.approx([1.1, 1.0])
    # a leg without a figure (a failed leg) leaves its block out, not the run
    assert block_ratios([10.0, math.nan, 20.0, 20.0], [11.0, 11.0, 22.0, 22.0]) == pytest.approx([1.1])


def test_the_interval_is_students_t_over_blocks_and_the_verdict_follows_its_ends():
    r = [1.00, 1.01, 0.99, 1.02, 0.98, 1.00]
    s = ratio_summary(r)
    sd = math.sqrt(sum((x - 1.0) ** 2 for x in r) / 5)
    half = 2.5706 * sd / math.sqrt(6)  # t(0.975, 5 degrees of freedom)
    assert s["mean"] == pytest.approx(1.0) and s["median"] == pytest.approx(1.0)
    assert (s["low"], s["high"]) == pytest.approx((1.0 - half, 1.0 + half), abs=1e-4)
    assert s["verdict"] == "PASS"
    assert ratio_summary([1.10, 1.12, 1.08])["verdict"] == "FAIL"
    # a mean under the target whose interval reaches past it proves nothing either way
    wide = ratio_summary([0.95, 1.09, 1.00, 1.05])
    assert wide["mean"] < 1.05 < wide["high"] and wide["verdict"] == "INCONCLUSIVE"
    one = ratio_summary([1.0])
    assert one["verdict"] == "INCONCLUSIVE" and math.isnan(one["high"])


def test_leg_figures_take_the_worlds_and_the_benchs_loop_cpu_out_of_the_process():
    from bench.bench_record import BENCH, WORLD, Sample, _leg_figures

    first = Sample(10.0, 9.9, 1.0, {WORLD: 0.2, BENCH: 0.05}, 0.0, {"tx": 0.1}, 100, 50)
    last = Sample(20.0, 19.9, 4.0, {WORLD: 1.2, BENCH: 0.15}, 0.5, {"tx": 0.3}, 2100, 150, 250)
    f = _leg_figures([first, last], [10.0, 20.05], "succeeded", 15.0)
    # 100 scans: the process spent 3 s, the world 1 s and the bench 0.1 s of it on the loop thread
    assert f["process_ms_per_scan"] == pytest.approx(30.0)
    assert f["world_ms_per_scan"] == pytest.approx(10.0) and f["bench_ms_per_scan"] == pytest.approx(1.0)
    assert f["cpu_ms_per_scan"] == pytest.approx(19.0)
    assert f["cpu_per_world"] == pytest.approx(1.9)  # the judged figure: the daemon's CPU over the world's
    assert f["rec_ms_per_scan"] == pytest.approx(5.0) and f["tx_ms_per_scan"] == pytest.approx(2.0)
    assert f["batches_per_scan"] == pytest.approx(2.5)
    assert f["msgs_per_scan"] == pytest.approx(20.0) and f["lat_med_ms"] == pytest.approx(150.0)
    short = _leg_figures([first], [], "failed", 15.0)  # a leg that ended before its second pose
    assert math.isnan(short["cpu_ms_per_scan"]) and math.isnan(short["cpu_per_world"]) and short["scans"] == 0
    # a leg that ended early (a stall, a refused goal) has no figures rather than a few poses' worth
    few = _leg_figures([first, last], [10.0, 20.05], "succeeded", 15.0, min_scans=75)
    assert math.isnan(few["cpu_ms_per_scan"]) and math.isnan(few["lat_med_ms"])


def test_loop_cpu_counts_the_sim_worlds_and_the_benchs_tasks_and_leaves_the_rest_to_the_daemon():
    import asyncio
    import time

    from bench.bench_record import BENCH, WORLD, LoopCpu

    spent = {"world": 0.0, "daemon": 0.0}

    async def spin(who: str) -> None:
        for _ in range(5):
            t0 = time.thread_time()
            x = 0
            while time.thread_time() - t0 < 0.002:  # CPU, not a wait: what the step itself spends
                x += 1
            spent[who] += time.thread_time() - t0
            await asyncio.sleep(0)

    async def main() -> None:
        await asyncio.gather(asyncio.get_running_loop().create_task(spin("world"), name="sim_world.physics"),
                             asyncio.get_running_loop().create_task(spin("daemon"), name="supervise:amcl"))

    import asyncio.events

    before = asyncio.events.Handle._run
    with LoopCpu() as loop_cpu:
        asyncio.run(main())
    assert asyncio.events.Handle._run is before  # uninstalled
    # the world's task is counted whole (its steps bracket what it measured itself), the daemon's
    # not at all; this test's own coroutines are not the bench's
    assert loop_cpu.cpu_s[WORLD] >= spent["world"] > 0
    assert loop_cpu.cpu_s[WORLD] < spent["world"] + spent["daemon"]
    assert loop_cpu.cpu_s[BENCH] == 0.0


def test_the_census_asks_the_recorders_for_every_topic_but_the_sim_only_ones():
    from bench.bench_record import TopicCensus

    census = TopicCensus.__new__(TopicCensus)  # its counts only: no bus
    census.counts = {"scan": [150, 2_000_000], "sim/truth": [200, 40_000], "health/amcl": [10, 3000],
                     "health/lidar": [10, 2000], "cmd/vel/nav": [200, 30_000], "mcu/feedback": [500, 225_000]}
    census.scans = 150
    patterns = census.deployed_patterns()
    assert patterns == ["cmd/**", "health/**", "mcu/**", "scan/**"]
    from amrd.record.topics import matches

    assert not any(matches(p, "sim/truth") for p in patterns)
    assert all(any(matches(p, t) for p in patterns) for t in census.counts if t != "sim/truth")
    rows = census.per_scan()
    assert rows["health/*"] == pytest.approx((20 / 150, 250.0)) and rows["scan"] == pytest.approx((1.0, 2_000_000 / 150))
    census.counts["controller/status"] = [40, 4000]  # every topic of the daemon is one the recorder's config takes
    from amrd.config.recorder import RecorderConfig

    assert RecorderConfig(topics=census.deployed_patterns()).topics == ["cmd/**", "controller/**", "health/**", "mcu/**", "scan/**"]
    census.counts["sim/other"] = [1, 10]  # a deployed topic beside a sim-only one under the same chunk: named alone
    assert "sim/other" in census.deployed_patterns() and "sim/**" not in census.deployed_patterns()
