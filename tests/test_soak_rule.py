"""The soak's memory rule (``bench/bench_soak.py``, ``trend_verdict``) on synthetic series: a
leak fails, the daemon's trim sawtooth on a flat level passes, a one-time step passes only in
the warm-up (numbers only; no soak is run here)."""

from __future__ import annotations

import math
import random

import pytest

from bench.bench_soak import rest_series, trend_verdict

RUN_MIN = 30.0
WARMUP_MIN = 5.0
LIMIT_MB = 8.0
TRIM_PERIOD_MIN = 10.0 / 60.0 * 2  # the daemon's 10-s trim at time scale 2, in sim minutes


def _series(level, n: int = 90, seed: int = 1, sawtooth_mb: float = 10.0) -> tuple[list[float], list[float]]:
    """``n`` looks (the soak has one per trim of the daemon's, 90 in 30 sim minutes) at random
    moments, each falling anywhere in the trim cycle: the harder case than the soak's, whose looks
    come right after a trim. The freed memory the arenas keep grows from 0 to ``sawtooth_mb``
    between two trims and is given back at each."""
    rng = random.Random(seed)
    t = sorted(rng.uniform(0.0, RUN_MIN) for _ in range(n))
    y = [level(x) + sawtooth_mb * ((x % TRIM_PERIOD_MIN) / TRIM_PERIOD_MIN) for x in t]
    return t, y


def _judge(t, y):
    return trend_verdict(t, y, RUN_MIN, WARMUP_MIN, LIMIT_MB)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_a_leak_of_half_a_megabyte_a_minute_fails(seed):
    t, y = _series(lambda x: 400.0 + 0.5 * x, seed=seed)
    v = _judge(t, y)
    assert v["verdict"] == "FAIL", v
    assert v["growth"] == pytest.approx(15.0, abs=4.0) and v["low"] > LIMIT_MB, v
    # without the sawtooth the same leak is a straight line: its interval is tight around 15 MB
    clean = _judge(*_series(lambda x: 400.0 + 0.5 * x, seed=seed, sawtooth_mb=0.0))
    assert clean["verdict"] == "FAIL" and clean["growth"] == pytest.approx(15.0, abs=1e-6), clean


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_a_flat_level_under_a_ten_megabyte_trim_sawtooth_passes(seed):
    t, y = _series(lambda x: 400.0, seed=seed)
    assert max(y) - min(y) > 8.0  # two single looks could differ by more than the limit
    v = _judge(t, y)
    assert v["verdict"] == "PASS" and v["high"] <= LIMIT_MB, v
    assert abs(v["growth"]) < 4.0, v


def test_a_one_time_step_passes_in_the_warm_up_only():
    def step_at(t0):
        return lambda x: 400.0 + (10.0 if x >= t0 else 0.0)

    early = _judge(*_series(step_at(2.0)))
    assert early["verdict"] == "PASS", early
    # what the warm-up added is reported (against the first look, which falls anywhere in its trim cycle)
    assert early["step"] == pytest.approx(10.0, abs=6.0), early
    assert early["whole"] > LIMIT_MB or early["step"] > LIMIT_MB  # the old two-look rule would have failed it
    for t0 in (12.0, 17.5, 23.0):  # the same step after the warm-up is growth the rule cannot pass
        late = _judge(*_series(step_at(t0)))
        assert late["verdict"] != "PASS", (t0, late)


def test_serial_correlation_widens_the_interval():
    """A slow wander (a random walk of the level) is not evidence of growth or of its absence:
    its effective sample size is small and the interval wide, so it is not passed with
    the confidence of independent looks."""
    rng = random.Random(5)
    t = [i * RUN_MIN / 200 for i in range(200)]
    y, level = [], 400.0
    for _ in t:
        level += rng.gauss(0.0, 0.6)
        y.append(level)
    v = _judge(t, y)
    naive_n = sum(x >= WARMUP_MIN for x in t)
    assert v["r1"] > 0.8 and v["n_eff"] < naive_n / 5, v
    assert v["high"] - v["low"] > 8.0, v


def test_the_interval_is_students_t_on_the_post_warm_up_line():
    t = [6.0, 10.0, 14.0, 18.0, 22.0, 26.0, 30.0]
    y = [100.0, 101.0, 99.0, 102.0, 100.0, 101.0, 100.5]
    v = _judge(t, y)
    n = len(t)
    tm = sum(t) / n
    ym = sum(y) / n
    sxx = sum((x - tm) ** 2 for x in t)
    slope = sum((x - tm) * (z - ym) for x, z in zip(t, y)) / sxx
    e = [z - (ym + slope * (x - tm)) for x, z in zip(t, y)]
    r1 = sum(a * b for a, b in zip(e[1:], e[:-1])) / sum(a * a for a in e)
    assert v["slope"] == pytest.approx(slope) and v["r1"] == pytest.approx(r1)
    n_eff = n * (1 - r1) / (1 + r1) if r1 > 0 else n
    assert v["n_eff"] == pytest.approx(n_eff)
    from scipy import stats

    half = stats.t.ppf(0.975, n_eff - 2) * math.sqrt(sum(a * a for a in e) / (n_eff - 2) / sxx) * RUN_MIN
    assert (v["low"], v["high"]) == pytest.approx((slope * RUN_MIN - half, slope * RUN_MIN + half))
    # too few samples after the warm-up: no verdict either way
    assert _judge([1.0, 2.0, 6.0, 7.0], [0.0, 0.0, 0.0, 50.0])["verdict"] == "INCONCLUSIVE"


def test_the_series_takes_out_the_history_and_the_open_topics_key_state():
    trims = [{"t_min": 1.0, "rss_mb": 500.0, "hist_mb": 20.0, "live_topics": 0},
             {"t_min": 2.0, "rss_mb": 521.0, "hist_mb": 21.0, "live_topics": 1024}]
    assert rest_series(trims, kb_per_key=2.0) == [(1.0, 480.0), (2.0, 498.0)]
