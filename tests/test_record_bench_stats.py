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
