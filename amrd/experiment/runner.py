"""The seed's final test (§6.2), run in the simulated seed room: ``amrd experiment``.

For each reach threshold T and each run: ``amrd.simulation.sim_daemon`` (a fresh ``SimWorld``
and a full in-process ``Daemon``: sim world, LiDAR driver, scan matcher as virtual odometry, AMCL,
map server, planner, navigator, tracker + controller, I2C writer, MCU emulator, UART reader) with
``tracker.threshold_m = T`` and ``tracker.goal_tolerance_m = T`` (the seed stopped within T of
the final point); ``drive_to_goal`` waits until the robot is localized, sends the goal (3.8, 2.8)
from the start (0, 0) and follows it until the navigator reports its end (or a collision, a
timeout), while the ``Recorder`` records every topic of the run; then the run is saved. Then the report folder (``report.write_report``).

Repeatability: run ``k`` of every T uses the noise seed ``seed + k`` for the simulator and for
AMCL, so the T values are compared on the same noise realisation (common random numbers) and the
same command gives the same table.

The options that make the simulation more honest map onto the simulator's knobs:
``--slip`` (sim.physics.slip_pct), ``--mcu-lag`` (sim.mcu.cycle_lag_s), ``--latency``
(sim.mcu.i2c_latency_s: every I2C write reaches the MCU this late), ``--blind-sector``
(sim.lidar.blind_sector_width_rad: the rear the seed's robot body hid), ``--i2c-corruption``
and ``--uart-corruption`` (byte corruption probabilities).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable
from typing import Any

from ..config import AmrdConfig
from ..maps.io import load_map
from ..simulation import drive_to_goal, sim_daemon
from . import report as R
from .mapping import MappingOptions, run_mapping
from .recorder import Recorder, RunRecord
from .setup import (  # noqa: F401 - the experiment's set-up is part of this module's interface
    SEED_GOAL,
    SEED_START,
    SEED_THRESHOLDS,
    ExperimentError,
    ExperimentOptions,
    free_tcp_port,
    load_base_config,
    resolve,
    run_config,
)

Progress = Callable[[str], None]


async def run_once(cfg: AmrdConfig, opts: ExperimentOptions, T: float, run: int, *,
                   progress: Progress | None = None) -> RunRecord:
    """One run of the final test; never raises for a failed *run* (the record says why)."""
    assert cfg.sim is not None  # run_config() builds it from a simulation config
    say = progress or (lambda _s: None)
    meta: dict[str, Any] = {
        "T_m": float(T), "run": int(run), "seed": int(cfg.sim.seed), "goal": list(opts.goal), "start": list(opts.start),
        "control_mode": cfg.mcu.control_mode, "controller": cfg.controller.law, "map": opts.map, "map_file": cfg.map_server.map_file,
        "true_map_file": cfg.sim.map_file, "time_scale": cfg.sim.time_scale, "reached": False, "reason": "",
        "knobs": {"i2c_corruption_prob": cfg.sim.mcu.i2c_corruption_prob, "uart_corruption_prob": cfg.sim.mcu.uart_corruption_prob,
                  "mcu_cycle_lag_s": cfg.sim.mcu.cycle_lag_s, "i2c_latency_s": cfg.sim.mcu.i2c_latency_s,
                  "slip_pct": cfg.sim.physics.slip_pct},
    }
    recorder: Recorder | None = None
    wall0 = time.monotonic()
    world = None
    try:
        async with sim_daemon(cfg) as sim:
            world = sim.world
            rec = recorder = Recorder(sim.bus)
            recorder.start()
            last_report = [-math.inf]

            def localized(_pose, after_s):
                say(f"T={T:.2f} run {run}: localized after {after_s:.1f} s, sending goal ({opts.goal[0]:.2f}, {opts.goal[1]:.2f})")

            def accepted(reply):
                if "goal_id" in reply:
                    rec.set_goal_id(int(reply["goal_id"]))
                meta["goal_id"] = reply.get("goal_id")
                meta["goal_sent_stamp"] = sim.clock.now()

            def report(t, fb, _res):
                if t - last_report[0] >= 5.0 and fb is not None:
                    last_report[0] = t
                    st = sim.world.state
                    say(f"T={T:.2f} run {run}: {fb.state} {fb.distance_left_m:.2f} m left, at ({st.x:.2f}, {st.y:.2f})")

            try:
                res = await drive_to_goal(sim, opts.goal, timeout_s=opts.run_timeout_s, localize_timeout_s=opts.localize_timeout_s,
                                          progress=report, on_localized=localized, on_accepted=accepted, poll_s=0.1)
                meta["reached"] = res.succeeded
                meta["outcome"] = res.outcome
                meta["reason"] = "reached" if res.succeeded else (f"{res.reason}: {res.detail}" if res.detail else res.reason)
                await sim.clock.sleep(opts.settle_s)
            finally:
                with contextlib.suppress(Exception):
                    await recorder.stop()
                meta["world"] = world.summary()
    except ExperimentError:
        raise
    except Exception as exc:  # noqa: BLE001 - the run failed; keep what was recorded and say why
        meta["reason"] = f"error: {type(exc).__name__}: {exc}"
    return _finish(recorder, meta, cfg, world, wall0)


def _finish(recorder: Recorder | None, meta: dict[str, Any], cfg: AmrdConfig, world, wall0: float) -> RunRecord:
    meta["wall_time_s"] = time.monotonic() - wall0
    if world is not None and "world" not in meta:
        with contextlib.suppress(Exception):
            meta["world"] = world.summary()
    if recorder is None:
        return RunRecord(meta=meta)
    return recorder.record(meta, use_mcu_feedback=cfg.mcu.control_mode == "mcu")


async def run_experiment(opts: ExperimentOptions, *, progress: Progress | None = None) -> dict[str, Any]:
    """Every T and run, then the report; returns write_report's result plus the records."""
    opts.validate()
    say = progress or (lambda _s: None)
    base = load_base_config(opts.config)
    os.makedirs(opts.out, exist_ok=True)
    map_yaml = None
    notes: list[str] = []
    if opts.map == "built":
        if opts.built_map:
            map_yaml = resolve(opts.built_map)
        else:
            say("mapping phase: driving the scripted route with the scan matcher in mapping mode")
            mres = await run_mapping(base, MappingOptions(out=os.path.join(opts.out, "mapping"), seed=opts.seed,
                                                          time_scale=opts.time_scale), progress=say)
            map_yaml = mres["yaml"]
            notes.append(f"Built map: {os.path.basename(map_yaml)}; {mres['recall']:.1%} of the true (visible) occupied cells "
                         f"have a built occupied cell within 1 cell (precision {mres['precision']:.1%}).")
        if not os.path.exists(map_yaml):
            raise ExperimentError(f"--map built: {map_yaml} not found")
    records: list[RunRecord] = []
    runs_dir = os.path.join(opts.out, "runs")
    for T in opts.thresholds:
        for k in range(opts.runs):
            cfg = run_config(base, opts, T, k, map_yaml=map_yaml)
            say(f"T={T:.2f} run {k}: starting (seed {cfg.sim.seed if cfg.sim else '-'})")
            rec = await run_once(cfg, opts, T, k, progress=say)
            # each run is on disk as soon as it finished: a crash later loses no finished run
            rec.save(runs_dir, f"run_T{rec.meta['T_m']:.2f}_r{rec.meta['run']}")
            records.append(rec)
            say(f"T={T:.2f} run {k}: {rec.meta.get('reason')} ({rec.meta.get('wall_time_s', 0):.0f} s wall)")
    grid = load_map(resolve(map_yaml or base.map_server.map_file)).grid
    law = "seed P-controller" if opts.controller == "seed_p" else "regulated pure pursuit (look-ahead T)"
    title = f"Final test reproduced (seed Table 6.3): {'built' if map_yaml else 'true'} map, {opts.control_mode} control, {law}, {opts.runs} run(s) per T"
    knobs = {k: getattr(opts, k) for k in ("i2c_corruption", "uart_corruption", "mcu_lag", "latency", "slip", "blind_sector") if getattr(opts, k) is not None}
    if knobs:
        notes.append("Honesty options: " + ", ".join(f"{k} = {v}" for k, v in knobs.items()))
    res = R.write_report(opts.out, records, grid=grid, title=title, notes=notes, plots=opts.plots)
    res["records"] = records
    return res
