"""The report folder of the final test: results.csv, a Table-6.3-like table, Fig. 6.7-6.11 plots.

``write_report(out_dir, records, grid=...)`` writes
  - ``results.csv``: one row per run, exactly ``analysis.RESULT_COLUMNS``;
  - ``runs.csv``: the same rows with every extra figure (ellipse coverage, seed-style key-point
    RMSE, path lengths, final distance to the goal);
  - ``table.md`` and ``table.csv``: per T the mean +- std over runs next to the seed's own figures
    (Table 6.3, travel time from §6.3), with the checks issue 7 asks for and a note on where the
    simulation is kinder than the seed's real robot;
  - ``paths_T<T>.png`` (Fig. 6.7-6.10: map, ideal/measured/AMCL paths, 95 % ellipses at the AMCL
    key points) and ``errors.png`` (Fig. 6.11: the point-by-point errors as bars).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from ..fsutil import atomic_write_text, atomic_writer
from . import analysis as A
from . import metrics as M
from .recorder import RunRecord

#: The seed's own figures, Table 6.3 (RMSE in m) and the travel times of §6.3 (s).
#: Table 6.2 gives AMCL-Ideal 0.248 for T = 0.45 where Table 6.3 gives 0.284 (a transposition in
#: one of the two); we compare with Table 6.3 and print both.
SEED_FIGURES: dict[float, dict[str, float]] = {
    0.15: {"rmse_measured_ideal_m": 0.079, "rmse_measured_amcl_m": 0.116, "rmse_amcl_ideal_m": 0.120, "travel_time_s": 37.6},
    0.25: {"rmse_measured_ideal_m": 0.119, "rmse_measured_amcl_m": 0.110, "rmse_amcl_ideal_m": 0.139, "travel_time_s": 26.6},
    0.35: {"rmse_measured_ideal_m": 0.135, "rmse_measured_amcl_m": 0.115, "rmse_amcl_ideal_m": 0.145, "travel_time_s": 19.4},
    0.45: {"rmse_measured_ideal_m": 0.167, "rmse_measured_amcl_m": 0.123, "rmse_amcl_ideal_m": 0.284, "travel_time_s": 16.9},
}
SEED_TABLE_6_2_AMCL_IDEAL_045 = 0.248

TABLE_FIGURES = (
    ("rmse_measured_ideal_m", "RMSE M.-I. [m]", 3),
    ("rmse_measured_amcl_m", "RMSE M.-A. [m]", 3),
    ("rmse_amcl_ideal_m", "RMSE A.-I. [m]", 3),
    ("travel_time_s", "Travel time [s]", 1),
)
EXTRA_FIGURES = (
    ("mean_amcl_error_m", "mean AMCL error [m]", 3),
    ("mean_pose_error_m", "mean control-pose error [m]", 3),
    ("share_truth_in_95_ellipse", "truth in 95 % ellipse", 2),
    ("seed_keypoint_rmse_measured_ideal_m", "seed-style key-point RMSE M.-I. [m]", 3),
    ("path_length_measured_m", "measured path length [m]", 2),
)


def _seed(T: float) -> dict[str, float] | None:
    for k, v in SEED_FIGURES.items():
        if abs(k - T) < 1e-9:
            return v
    return None


def _fmt(v: Any, nd: int) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    return "nan" if not math.isfinite(v) else f"{v:.{max(nd, 4)}f}"


def write_results_csv(path: str, rows: Sequence[dict[str, Any]], columns: Sequence[str] = A.RESULT_COLUMNS) -> None:
    with atomic_writer(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([_fmt(r.get(c), 4) for c in columns])


def _by_T(rows: Iterable[dict[str, Any]]) -> dict[float, list[dict[str, Any]]]:
    out: dict[float, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(round(float(r["T_m"]), 6), []).append(r)
    return dict(sorted(out.items()))


def _pm(mean: float, std: float, n: int, nd: int) -> str:
    if n == 0 or not math.isfinite(mean):
        return "n/a"
    return f"{mean:.{nd}f}" if n == 1 else f"{mean:.{nd}f} ± {std:.{nd}f}"


def trend_checks(rows: Sequence[dict[str, Any]]) -> dict[str, bool | None]:
    """Issue 7's checks over the per-T means: all reached, no collision, measured-ideal RMSE below
    the seed's at every T, measured-ideal RMSE non-decreasing and travel time decreasing in T."""
    groups = _by_T(rows)
    Ts = list(groups)
    mi = [A.summarize(groups[T], "rmse_measured_ideal_m")[0] for T in Ts]
    tt = [A.summarize(groups[T], "travel_time_s")[0] for T in Ts]
    seeds = [_seed(T) for T in Ts]
    known = [s for s in seeds if s is not None]
    below = None
    if Ts and len(known) == len(seeds):
        below = all(math.isfinite(v) and v < s["rmse_measured_ideal_m"] for v, s in zip(mi, known))
    mono = None
    if len(Ts) >= 2 and all(math.isfinite(v) for v in mi + tt):
        mono = all(b >= a for a, b in zip(mi, mi[1:])) and all(b < a for a, b in zip(tt, tt[1:]))
    return {
        "all_reached": all(bool(r["reached"]) for r in rows) if rows else None,
        "no_collision": all(int(r["collisions"]) == 0 for r in rows) if rows else None,
        "measured_ideal_below_seed_at_every_T": below,
        "seed_trend_rmse_up_time_down": mono,
    }


KINDER_NOTE = """\
## Where the simulation is kinder than the seed's robot

- The "measured" path is the simulator's exact truth at 20 Hz; the seed measured a powder trail
  by hand at a few points near the ideal path points (hand-measurement error included).
- The world is the map: walls are where the map says, with no people, chair legs, glass or
  reflective panels; the LiDAR's noise is Gaussian and its dropouts independent.
- The LiDAR sees all around unless `--blind-sector RAD` is given; the seed's body hid the rear,
  which is why its localization degraded near the end wall (§6.3.1).
- The wheels follow the duty-cycle model the controller inverts (seed eq. 5.9-5.10) with a dead
  band, a first-order lag and seeded correlated speed noise only; the real motors had asymmetric
  wheels, a varying battery and a model fitted to a few points.
- The floor is flat and slip-free unless `--slip` is given; the I2C link is perfect unless
  `--i2c-corruption` is given; the MCU keeps up unless `--mcu-lag` is given (the seed's MCU fell
  seconds behind, which is why its control moved to the computer, §6.2); I2C writes arrive at
  once unless `--latency` is given.
- Our AMCL and scan matcher see the same sensor noise model they were tuned for.

Options that make it more honest: `--slip PCT`, `--mcu-lag S`, `--latency S`, `--blind-sector RAD`,
`--i2c-corruption P`, `--uart-corruption P`, `--control-mode mcu`, `--map built`.

## Why the travel times are longer than the seed's

- The controller commands v = Kv d_e (Kv = 0.3, Table 5.1) with the target T to T + the path
  spacing (`planner.path_spacing_m`, 0.25 m by default) ahead: 0.05-0.21 m/s, mostly under the
  dead band's 0.138 m/s, where the wheels run at dc_min. The simulated wheels move as eq.
  5.9-5.10 say, so the robot averages little more than that speed (the table's measured path
  length over its travel time).
- The seed's times mean 0.15-0.33 m/s over a path of about this length, faster than eq. 5.9
  gives for those commands: its fit came from 1-s runs from rest (which under-reads the steady
  speed), and its ray-neighbour A* may have put the path points farther apart (the target
  farther ahead). The seed gives neither in numbers, so neither is modelled.
"""


def write_table(out_dir: str, rows: Sequence[dict[str, Any]], *, title: str = "", notes: Sequence[str] = ()) -> tuple[str, str]:
    """``table.md`` and ``table.csv``: ours (mean ± std over runs) next to the seed's figures."""
    groups = _by_T(rows)
    md_path = os.path.join(out_dir, "table.md")
    csv_path = os.path.join(out_dir, "table.csv")
    head = ["T [m]", "runs", "reached"]
    for _k, label, _nd in TABLE_FIGURES:
        head += [f"{label} ours", f"{label} seed"]
    head += [label for _k, label, _nd in EXTRA_FIGURES] + ["collisions"]
    lines = [f"# {title or 'Final test reproduced (seed Table 6.3)'}", ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    csv_rows = []
    csv_head = ["T_m", "runs", "reached"]
    for k, _label, _nd in TABLE_FIGURES:
        csv_head += [f"{k}_mean", f"{k}_std", f"seed_{k}"]
    for k, _label, _nd in EXTRA_FIGURES:
        csv_head += [f"{k}_mean", f"{k}_std"]
    csv_head += ["collisions"]
    for T, rs in groups.items():
        seed = _seed(T) or {}
        reached = sum(bool(r["reached"]) for r in rs)
        cells = [f"{T:.2f}", str(len(rs)), f"{reached}/{len(rs)}"]
        crow: list[Any] = [f"{T:.2f}", len(rs), reached]
        for k, _label, nd in TABLE_FIGURES:
            mean, std, n = A.summarize(rs, k)
            s = seed.get(k)
            cells += [_pm(mean, std, n, nd), "—" if s is None else f"{s:.{nd}f}"]
            crow += [_fmt(mean, nd), _fmt(std, nd), "" if s is None else s]
        for k, _label, nd in EXTRA_FIGURES:
            mean, std, n = A.summarize(rs, k)
            cells.append(_pm(mean, std, n, nd))
            crow += [_fmt(mean, nd), _fmt(std, nd)]
        coll = sum(int(r["collisions"]) for r in rs)
        cells.append(str(coll))
        crow.append(coll)
        lines.append("| " + " | ".join(cells) + " |")
        csv_rows.append(crow)
    checks = trend_checks(rows)
    lines += ["", "## Checks", ""]
    for k, v in checks.items():
        lines.append(f"- {k.replace('_', ' ')}: {'n/a' if v is None else ('yes' if v else 'NO')}")
    lines += ["", "## Notes", "",
              "- RMSE: for each point of path A (resampled every 0.05 m of arc length) the distance to the "
              "closest point of polyline B; M.-I. takes the measured (true) path as A, M.-A. and A.-I. the "
              "AMCL poses. The seed took the closest collected points at each ideal path point "
              "(`seed-style key-point RMSE`, also in runs.csv).",
              "- Travel time: from the first non-zero duty cycle sent to the last one (seed §6.2).",
              f"- The seed's AMCL-Ideal RMSE for T = 0.45 m is 0.284 m in Table 6.3 and "
              f"{SEED_TABLE_6_2_AMCL_IDEAL_045:.3f} m in Table 6.2; the seed column uses Table 6.3.",
              "- Mean control-pose error: the same for the continuous `pose` (odometry in map) the controller drives on.",
              "- Mean AMCL error: Euclidean distance of each AMCL pose to the truth at its stamp; "
              "ellipse share: AMCL poses whose truth lies in their 95 % covariance ellipse (chi-square, 2 dof, 5.991)."]
    lines += [f"- {n}" for n in notes]
    lines += ["", KINDER_NOTE]
    atomic_write_text(md_path, "\n".join(lines) + "\n")
    with atomic_writer(csv_path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(csv_head)
        w.writerows(csv_rows)
    return md_path, csv_path


# --------------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------------
class ReportDependencyMissing(RuntimeError):
    """A figure was asked for but matplotlib (the ``amrd[report]`` extra) is not installed."""


MATPLOTLIB_MISSING = ("the report's figures need matplotlib, which the robot does not install: "
                      "pip install 'amrd[report]' (or pass --no-plots for the tables only)")


def require_matplotlib() -> None:
    """Raise ``ReportDependencyMissing`` when matplotlib cannot be imported (checked before a
    run, so the operator does not wait for the runs to learn it)."""
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        raise ReportDependencyMissing(MATPLOTLIB_MISSING)


def _plt():
    require_matplotlib()
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _draw_map(ax, grid) -> None:
    if grid is None:
        return
    data = np.asarray(grid.data)
    img = np.full(data.shape, 0.8)          # unknown: light grey
    img[(data >= 0) & (data < 25)] = 1.0    # free: white
    img[data >= 65] = 0.15                  # occupied: near black
    x0, y0, x1, y1 = grid.bounds()
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, origin="lower", extent=(x0, x1, y0, y1), interpolation="nearest")


def plot_paths(path: str, rec: RunRecord, grid=None, *, zoom_margin_m: float = 0.6) -> str:
    """Fig. 6.7-6.10: the three paths on the map, 95 % ellipses at the AMCL key points."""
    from matplotlib.patches import Ellipse

    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 6.0), dpi=110)
    try:
        _draw_map(ax, grid)
        ideal = np.asarray(rec.ideal).reshape(-1, 2)
        truth = np.asarray(rec.truth_xyt).reshape(-1, 3)
        amcl = np.asarray(rec.amcl_xyt).reshape(-1, 3)
        if len(ideal):
            ax.plot(ideal[:, 0], ideal[:, 1], "o--", color="tab:blue", ms=4, lw=1.2, label="ideal (planned)")
        if len(truth):
            ax.plot(truth[:, 0], truth[:, 1], "-", color="tab:green", lw=1.6, label="measured (truth)")
        if len(amcl):
            ax.plot(amcl[:, 0], amcl[:, 1], ".", color="tab:red", ms=2.5, alpha=0.6, label="AMCL")
        k = A.keypoints(rec)
        if k is not None:
            ax.plot(k.amcl[:, 0], k.amcl[:, 1], "s", color="tab:red", ms=4, label="AMCL key points")
            ell = M.covariance_ellipses(np.asarray(rec.amcl_cov)[k.amcl_index])
            for (cx, cy), (a, b, ang) in zip(k.amcl, ell):
                ax.add_patch(Ellipse((cx, cy), 2 * a, 2 * b, angle=math.degrees(ang), fill=False, ec="tab:red", lw=0.9))
        goal = rec.meta.get("goal")
        if goal is not None:
            ax.plot([goal[0]], [goal[1]], "*", color="gold", mec="k", ms=13, label="goal")
        pts = [p for p in (ideal, truth[:, :2] if len(truth) else None) if p is not None and len(p)]
        if pts:
            allp = np.vstack(pts)
            lo, hi = allp.min(axis=0) - zoom_margin_m, allp.max(axis=0) + zoom_margin_m
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        T = rec.meta.get("T_m")
        ax.set_title(f"Ideal, measured and AMCL paths (T = {T:.2f} m, run {rec.meta.get('run', 0)})" if T is not None else "paths")
        ax.set_xlabel("x [m] (map)")
        ax.set_ylabel("y [m] (map)")
        ax.set_aspect("equal")
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
        _save(fig, path)
    finally:
        plt.close(fig)
    return path


def _save(fig, path: str) -> None:
    """The figure laid out and written whole to ``path`` (its format from the file's extension)."""
    fig.tight_layout()
    with atomic_writer(path) as fh:
        fig.savefig(fh, format=os.path.splitext(path)[1].lstrip(".") or "png")


def plot_errors(path: str, records: Sequence[RunRecord]) -> str:
    """Fig. 6.11: at each ideal path point, the three pairwise errors as bars; one panel per run."""
    plt = _plt()
    n = max(1, len(records))
    fig, axes = plt.subplots(n, 1, figsize=(8.0, 2.4 * n), dpi=110, squeeze=False)
    try:
        for ax, rec in zip(axes[:, 0], records):
            k = A.keypoints(rec)
            if k is None:
                ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
                continue
            x = np.arange(1, len(k.ideal) + 1)
            w = 0.27
            ax.bar(x - w, k.measured_ideal, w, label="measured - planned", color="tab:green")
            ax.bar(x, k.measured_amcl, w, label="measured - AMCL", color="tab:orange")
            ax.bar(x + w, k.amcl_ideal, w, label="AMCL - planned", color="tab:red")
            ax.set_ylabel("error [m]")
            ax.set_title(f"T = {rec.meta.get('T_m', float('nan')):.2f} m, run {rec.meta.get('run', 0)}", fontsize=9)
            ax.grid(True, axis="y", lw=0.3)
        axes[-1, 0].set_xlabel("ideal path point")
        if axes[0, 0].get_legend_handles_labels()[0]:
            axes[0, 0].legend(fontsize=7, ncol=3, loc="upper left")
        _save(fig, path)
    finally:
        plt.close(fig)
    return path


def write_report(out_dir: str, records: Sequence[RunRecord], *, grid=None, title: str = "",
                 notes: Sequence[str] = (), plots: bool = True) -> dict[str, Any]:
    """Compute every run's figures, write the folder; returns {'rows', 'checks', 'files'}."""
    os.makedirs(out_dir, exist_ok=True)
    rows = []
    for rec in records:
        f = A.run_figures(rec)
        rec.figures = f
        rows.append(f)
    files = [os.path.join(out_dir, "results.csv"), os.path.join(out_dir, "runs.csv")]
    write_results_csv(files[0], rows)
    extra = sorted({k for r in rows for k in r} - set(A.RESULT_COLUMNS))
    write_results_csv(files[1], rows, list(A.RESULT_COLUMNS) + extra)
    files += list(write_table(out_dir, rows, title=title, notes=notes))
    if plots and records:
        first: dict[float, RunRecord] = {}
        for rec in records:
            first.setdefault(round(float(rec.meta.get("T_m", float("nan"))), 6), rec)
        for T, rec in first.items():
            files.append(plot_paths(os.path.join(out_dir, f"paths_T{T:.2f}.png"), rec, grid))
        files.append(plot_errors(os.path.join(out_dir, "errors.png"), list(first.values())))
    return {"rows": rows, "checks": trend_checks(rows), "files": files}
