"""One T of the seed's final test end to end: full daemon in the simulated seed room, recorded,
analysed and reported. Bounded: one run, one T, the whole test under 120 s."""

from __future__ import annotations

import asyncio
import csv
import math
import os

import pytest

from amrd.experiment import report as R
from amrd.experiment.runner import ExperimentOptions, load_base_config, run_config, run_once


@pytest.mark.timeout(120)
async def test_one_threshold_reaches_the_goal_without_collision(tmp_path):
    T = 0.45
    # half speed: the 2-core CI machine is shared, and every timing in the stack is on the sim
    # clock, so this gives the services twice the CPU per sim second without changing the result
    opts = ExperimentOptions(thresholds=(T,), runs=1, seed=3, out=str(tmp_path), run_timeout_s=70.0,
                             localize_timeout_s=15.0, settle_s=0.5, time_scale=0.5)
    base = load_base_config(opts.config)
    cfg = run_config(base, opts, T, 0)
    rec = await asyncio.wait_for(run_once(cfg, opts, T, 0), timeout=112.0)
    assert rec.meta["reached"], rec.meta.get("reason")
    assert rec.collisions == 0 and rec.meta["world"]["collisions"] == 0
    res = R.write_report(str(tmp_path), [rec], plots=False)
    row = res["rows"][0]
    # the robot drove along the planned path and stopped near the goal
    assert len(rec.ideal) >= 2 and row["path_length_ideal_m"] > 4.0
    assert row["final_goal_distance_m"] < T + 0.2
    assert 0.0 < row["rmse_measured_ideal_m"] < 0.3
    assert math.isfinite(row["mean_amcl_error_m"]) and row["mean_amcl_error_m"] < 0.3
    assert 3.0 < row["travel_time_s"] < 70.0
    with open(os.path.join(tmp_path, "results.csv"), newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows[0]["reached"] == "1" and rows[0]["collisions"] == "0"
