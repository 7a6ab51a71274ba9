"""Report generation on synthetic runs: files, exact CSV columns, figures that follow the data."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

from amrd.experiment import analysis as A
from amrd.experiment import report as R
from amrd.experiment.recorder import RecordError, RunRecord
from amrd.maps.grid import OccupancyGrid

IDEAL = np.array([[0, 0], [1.0, 0], [1.0, 1.0], [3.0, 1.0]])


def synthetic_run(T: float, run: int, offset: float, travel: float, *, collide: bool = False) -> RunRecord:
    """A run whose measured path is the ideal one shifted by ``offset`` along y and whose duty
    cycles are non-zero for exactly ``travel`` seconds from t = 10 s."""
    rng = np.random.default_rng(run)
    s = np.linspace(0, 1, 400)
    from amrd.experiment.metrics import resample_polyline

    dense = resample_polyline(IDEAL, 0.01)
    truth_xy = dense + np.array([0.0, offset])
    t_truth = 10.0 + np.linspace(0, travel, len(truth_xy))
    truth = np.column_stack([truth_xy, np.zeros(len(truth_xy))])
    idx = np.arange(0, len(truth_xy), 10)
    amcl = truth[idx] + np.column_stack([rng.normal(0, 0.02, (len(idx), 2)), np.zeros(len(idx))])
    cov = np.stack([np.diag([0.03**2, 0.03**2, 0.01])] * len(idx))
    wt = np.arange(0, 10.0 + travel + 2.0, 0.05)
    moving = (wt >= 10.0) & (wt <= 10.0 + travel + 1e-9)
    dc = np.where(moving[:, None], 25.0, 0.0) * np.ones((1, 2))
    coll = np.zeros(len(t_truth), dtype=bool)
    if collide:
        coll[100:110] = True
    del s
    return RunRecord(
        meta={"T_m": T, "run": run, "reached": True, "goal": [3.0, 1.0 + offset]},
        ideal=IDEAL.copy(), truth_t=t_truth, truth_xyt=truth, truth_collision=coll,
        amcl_t=t_truth[idx], amcl_xyt=amcl, amcl_cov=cov, pose_t=t_truth, pose_xyt=truth,
        wheels_t=wt, wheels_dc=dc, wheels_enabled=np.ones(len(wt), dtype=bool),
        status=[{"stamp": 10.0 + travel, "goal_id": 1, "state": "reached", "distance_left_m": 0.0}],
    )


def _grid() -> OccupancyGrid:
    d = np.zeros((50, 90), dtype=np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    return OccupancyGrid(d, 0.05, (-0.5, -0.5, 0.0))


def test_run_figures_follow_the_synthetic_data():
    rec = synthetic_run(0.25, 0, offset=0.04, travel=20.0)
    f = A.run_figures(rec)
    assert f["travel_time_s"] == pytest.approx(20.0, abs=0.051)
    # measured path = ideal shifted 0.04 m in y: away from the corners the distance is 0.04
    assert 0.03 < f["rmse_measured_ideal_m"] <= 0.0401
    assert f["mean_amcl_error_m"] == pytest.approx(0.02 * math.sqrt(math.pi / 2), rel=0.3)
    assert f["collisions"] == 0
    assert f["path_length_ideal_m"] == pytest.approx(4.0)
    assert 0.8 <= f["share_truth_in_95_ellipse"] <= 1.0
    assert synthetic_run(0.25, 1, 0.0, 5.0, collide=True).collisions == 1


def test_report_files_and_exact_columns(tmp_path):
    runs = []
    for T, off, travel in ((0.15, 0.02, 36.0), (0.25, 0.03, 25.0), (0.35, 0.04, 19.0), (0.45, 0.05, 16.0)):
        runs += [synthetic_run(T, r, off + 0.002 * r, travel + 0.5 * r) for r in range(2)]
    out = str(tmp_path / "rep")
    res = R.write_report(out, runs, grid=_grid(), title="synthetic")
    for name in ("results.csv", "runs.csv", "table.md", "table.csv", "errors.png",
                 "paths_T0.15.png", "paths_T0.25.png", "paths_T0.35.png", "paths_T0.45.png"):
        p = os.path.join(out, name)
        assert os.path.getsize(p) > 0, name
    with open(os.path.join(out, "results.csv"), newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["T_m", "run", "reached", "travel_time_s", "rmse_measured_ideal_m", "rmse_measured_amcl_m",
                       "rmse_amcl_ideal_m", "mean_amcl_error_m", "collisions"]
    assert len(rows) == 1 + 8
    assert [float(r[0]) for r in rows[1:]] == [0.15, 0.15, 0.25, 0.25, 0.35, 0.35, 0.45, 0.45]
    assert float(rows[2][3]) == pytest.approx(36.5, abs=0.051)
    # PNGs are real images
    with open(os.path.join(out, "paths_T0.15.png"), "rb") as fh:
        assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    md = open(os.path.join(out, "table.md")).read()
    assert "0.079" in md and "37.6" in md and "0.284" in md and "0.248" in md
    assert "measured ideal below seed at every T: yes" in md
    assert "seed trend rmse up time down: yes" in md
    assert res["checks"] == {"all_reached": True, "no_collision": True,
                             "measured_ideal_below_seed_at_every_T": True, "seed_trend_rmse_up_time_down": True}
    with open(os.path.join(out, "table.csv"), newline="") as fh:
        t = list(csv.DictReader(fh))
    assert [row["T_m"] for row in t] == ["0.15", "0.25", "0.35", "0.45"]
    assert float(t[0]["seed_travel_time_s"]) == 37.6
    assert float(t[0]["travel_time_s_mean"]) == pytest.approx(36.25, abs=0.06)
    assert float(t[0]["travel_time_s_std"]) == pytest.approx(math.sqrt(0.125), abs=0.01)


def test_checks_catch_a_broken_trend_and_collisions(tmp_path):
    runs = [synthetic_run(0.15, 0, 0.10, 20.0), synthetic_run(0.25, 0, 0.02, 30.0, collide=True)]
    res = R.write_report(str(tmp_path), runs, plots=False)
    assert res["checks"]["no_collision"] is False
    assert res["checks"]["measured_ideal_below_seed_at_every_T"] is False  # 0.10 > 0.079
    assert res["checks"]["seed_trend_rmse_up_time_down"] is False
    assert "NO" in open(tmp_path / "table.md").read()


def test_failed_run_gets_a_row_with_nan(tmp_path):
    empty = RunRecord(meta={"T_m": 0.35, "run": 0, "reached": False})
    res = R.write_report(str(tmp_path), [empty], plots=True)
    row = res["rows"][0]
    assert row["reached"] is False and math.isnan(row["travel_time_s"]) and math.isnan(row["rmse_measured_ideal_m"])
    assert (tmp_path / "errors.png").exists()


def test_run_record_round_trip_and_errors(tmp_path):
    rec = synthetic_run(0.45, 3, 0.05, 16.0)
    rec.figures = A.run_figures(rec)
    rec.save(tmp_path, "run_T0.45_r3")
    back = RunRecord.load(tmp_path, "run_T0.45_r3")
    for k in RunRecord._ARRAYS:
        np.testing.assert_array_equal(getattr(back, k), getattr(rec, k))
    assert back.meta["run"] == 3 and back.status[0]["state"] == "reached"
    assert back.figures["travel_time_s"] == pytest.approx(rec.figures["travel_time_s"])
    with pytest.raises(RecordError, match="file not found"):
        RunRecord.load(tmp_path, "nope")
    (tmp_path / "bad.json").write_text(json.dumps({"version": 99}))
    with pytest.raises(RecordError, match="version 1"):
        RunRecord.load(tmp_path, "bad")
