"""The seed's final test (§6.2), run in the simulated seed room: ``amrd experiment``.

For each reach threshold T and each run: a fresh ``SimWorld`` and a full in-process ``Daemon``
(sim world, LiDAR driver, scan matcher as virtual odometry, AMCL, map server, planner, tracker +
controller, I2C writer, MCU emulator, UART reader) with ``tracker.threshold_m = T`` and
``tracker.goal_tolerance_m = T`` (the seed stopped within T of the final point); wait until
the robot is localized, send the goal (3.8, 2.8) from the start (0, 0), record every topic of
the run (``Recorder``) until the controller reports the goal reached (or failed, a collision, a
timeout), and save the run. Then the report folder (``report.write_report``).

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

import asyncio
import contextlib
import math
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ..config import AmrdConfig, ConfigError, config_from_dict, load_config
from ..paths import resolve_data_path
from .recorder import Recorder, RunRecord

SEED_THRESHOLDS = (0.15, 0.25, 0.35, 0.45)
SEED_START = (0.0, 0.0, 0.0)
SEED_GOAL = (3.8, 2.8)


class ExperimentError(RuntimeError):
    """The experiment could not be set up (bad option, missing piece of the stack)."""


@dataclass
class ExperimentOptions:
    thresholds: tuple[float, ...] = SEED_THRESHOLDS
    runs: int = 1
    seed: int = 1
    out: str = "experiment"
    config: str = "etc/sim.yaml"
    map: str = "true"                      # "true": the simulator's map; "built": the mapping phase's
    built_map: str = ""                    # YAML of a built map (empty with --map built: run the mapping phase)
    control_mode: str = "computer"
    time_scale: float = 1.0
    i2c_corruption: float | None = None
    uart_corruption: float | None = None
    mcu_lag: float | None = None
    latency: float | None = None
    slip: float | None = None
    blind_sector: float | None = None      # rad, centred on the rear (sim.lidar.blind_sector_width_rad)
    goal: tuple[float, float] = SEED_GOAL
    start: tuple[float, float, float] = SEED_START
    run_timeout_s: float = 150.0           # sim seconds from the goal to giving up
    localize_timeout_s: float = 30.0       # sim seconds for the first pose / AMCL pose
    settle_s: float = 1.0                  # sim seconds recorded after the end (the last zero DCs)
    plots: bool = True
    extra: dict[str, Any] = field(default_factory=dict)  # dotted config overrides, e.g. {"amcl.max_particles": 2000}

    def validate(self) -> None:
        if not self.thresholds:
            raise ExperimentError("--thresholds: give at least one reach threshold")
        for t in self.thresholds:
            if not (t > 0 and math.isfinite(t)):
                raise ExperimentError(f"--thresholds: every T must be a finite number > 0 m, got {t!r}")
        if self.runs < 1:
            raise ExperimentError(f"--runs: must be >= 1, got {self.runs}")
        if self.map not in ("true", "built"):
            raise ExperimentError(f"--map: must be 'true' or 'built', got {self.map!r}")
        if self.control_mode not in ("computer", "mcu"):
            raise ExperimentError(f"--control-mode: must be 'computer' or 'mcu', got {self.control_mode!r}")
        if not (0 < self.time_scale <= 20):
            raise ExperimentError(f"--time-scale: must be in (0, 20], got {self.time_scale!r}")
        for name in ("i2c_corruption", "uart_corruption"):
            v = getattr(self, name)
            if v is not None and not (0 <= v <= 1):
                raise ExperimentError(f"--{name.replace('_', '-')}: a probability in [0, 1], got {v!r}")
        for name in ("mcu_lag", "latency"):
            v = getattr(self, name)
            if v is not None and not (v >= 0 and math.isfinite(v)):
                raise ExperimentError(f"--{name.replace('_', '-')}: seconds >= 0, got {v!r}")
        if self.slip is not None and not (0 <= self.slip < 100):
            raise ExperimentError(f"--slip: a percentage in [0, 100), got {self.slip!r}")
        if self.blind_sector is not None and not (0 <= self.blind_sector < 2 * math.pi):
            raise ExperimentError(f"--blind-sector: an angle in [0, 2 pi) rad, got {self.blind_sector!r}")
        if self.run_timeout_s <= 0 or self.localize_timeout_s <= 0:
            raise ExperimentError("timeouts must be > 0 s")


resolve = resolve_data_path


def free_tcp_port() -> int:
    """A loopback port nobody listens on now (each run's daemon gets its own bus endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _set(d: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    cur = d
    for k in keys[:-1]:
        nxt = cur.get(k)
        if nxt is None:
            nxt = cur[k] = {}
        if not isinstance(nxt, dict):
            raise ExperimentError(f"config override {dotted!r}: {k!r} is not a section")
        cur = nxt
    cur[keys[-1]] = value


def load_base_config(path: str) -> AmrdConfig:
    p = resolve(path)
    if not os.path.exists(p):
        raise ExperimentError(f"--config {path}: file not found (the simulation config, etc/sim.yaml)")
    cfg = load_config(p)
    if cfg.sim is None:
        raise ExperimentError(f"--config {path}: has no 'sim' section; the experiment runs in simulation")
    return cfg


def run_config(base: AmrdConfig, opts: ExperimentOptions, T: float, run: int, *, map_yaml: str | None = None,
               port: int | None = None) -> AmrdConfig:
    """The config of one run: the base with T, the seeds, the honesty knobs and a private bus port."""
    d = base.model_dump(mode="python")
    seed = int(opts.seed) + int(run)
    _set(d, "tracker.threshold_m", float(T))
    # the seed's tracker stopped once the final point was within T too (§5.4, §6.3.1)
    _set(d, "tracker.goal_tolerance_m", float(T))
    _set(d, "sim.seed", seed)
    _set(d, "amcl.seed", seed)
    _set(d, "sim.time_scale", float(opts.time_scale))
    _set(d, "sim.start.x_m", float(opts.start[0]))
    _set(d, "sim.start.y_m", float(opts.start[1]))
    _set(d, "sim.start.theta_rad", float(opts.start[2]))
    # the seed set the AMCL initial pose on the known start (§6.2: "tune the robot localization")
    _set(d, "amcl.initial_pose.x_m", float(opts.start[0]))
    _set(d, "amcl.initial_pose.y_m", float(opts.start[1]))
    _set(d, "amcl.initial_pose.theta_rad", float(opts.start[2]))
    _set(d, "mcu.control_mode", opts.control_mode)
    _set(d, "slam.mode", "odometry")
    if opts.i2c_corruption is not None:
        _set(d, "sim.mcu.i2c_corruption_prob", float(opts.i2c_corruption))
    if opts.uart_corruption is not None:
        _set(d, "sim.mcu.uart_corruption_prob", float(opts.uart_corruption))
    if opts.mcu_lag is not None:
        _set(d, "sim.mcu.cycle_lag_s", float(opts.mcu_lag))
    if opts.latency is not None:
        _set(d, "sim.mcu.i2c_latency_s", float(opts.latency))
    if opts.slip is not None:
        _set(d, "sim.physics.slip_pct", float(opts.slip))
    if opts.blind_sector is not None:
        _set(d, "sim.lidar.blind_sector_width_rad", float(opts.blind_sector))
    if map_yaml:
        _set(d, "map_server.map_file", map_yaml)
    port = free_tcp_port() if port is None else port
    _set(d, "bus.listen", [f"tcp/127.0.0.1:{port}"])
    _set(d, "bus.connect", [])
    _set(d, "bus.multicast_scouting", False)
    for k, v in opts.extra.items():
        _set(d, k, v)
    try:
        return config_from_dict(d, source=f"experiment run T={T} run={run}")
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None


def _stack():
    """The pieces of the stack the runner drives; a clear error naming what has not landed."""
    try:
        from ..daemon import Daemon
    except ImportError as exc:
        raise ExperimentError(f"the daemon core (amrd.daemon) is not available: {exc}") from None
    try:
        from ..sim.world import SimWorld
    except ImportError as exc:
        raise ExperimentError(f"the simulated world (amrd.sim.world) is not available: {exc}") from None
    return Daemon, SimWorld


def _daemon_bus(daemon):
    bus = getattr(daemon, "bus", None)
    if bus is None:
        raise ExperimentError("amrd.daemon.Daemon exposes no 'bus' after start(): the recorder needs it")
    return bus


Progress = Callable[[str], None]


async def run_once(cfg: AmrdConfig, opts: ExperimentOptions, T: float, run: int, *,
                   progress: Progress | None = None) -> RunRecord:
    """One run of the final test; never raises for a failed *run* (the record says why)."""
    from ..clock import Clock

    Daemon, SimWorld = _stack()
    say = progress or (lambda _s: None)
    clock = Clock(cfg.sim.time_scale)
    world = SimWorld(cfg, clock)
    extras = world.prepare(cfg)
    daemon = Daemon(cfg, clock=clock, extras=extras)
    meta: dict[str, Any] = {
        "T_m": float(T), "run": int(run), "seed": int(cfg.sim.seed), "goal": list(opts.goal), "start": list(opts.start),
        "control_mode": cfg.mcu.control_mode, "map": opts.map, "map_file": cfg.map_server.map_file,
        "true_map_file": cfg.sim.map_file, "time_scale": cfg.sim.time_scale, "reached": False, "reason": "",
        "knobs": {"i2c_corruption_prob": cfg.sim.mcu.i2c_corruption_prob, "uart_corruption_prob": cfg.sim.mcu.uart_corruption_prob,
                  "mcu_cycle_lag_s": cfg.sim.mcu.cycle_lag_s, "i2c_latency_s": cfg.sim.mcu.i2c_latency_s,
                  "slip_pct": cfg.sim.physics.slip_pct},
    }
    recorder: Recorder | None = None
    wall0 = time.monotonic()
    try:
        await daemon.start()
        bus = _daemon_bus(daemon)
        recorder = Recorder(bus)
        recorder.start()
        # -- localize: the continuous pose and the first AMCL estimate
        to = opts.localize_timeout_s / cfg.sim.time_scale
        try:
            await recorder.wait_first("pose", to)
        except asyncio.TimeoutError:
            meta["reason"] = f"no localization: no 'pose' within {opts.localize_timeout_s:.0f} s"
            return _finish(recorder, meta, cfg, world, wall0)
        with contextlib.suppress(asyncio.TimeoutError):
            await recorder.wait_first("amcl/pose", to)
        say(f"T={T:.2f} run {run}: localized, sending goal ({opts.goal[0]:.2f}, {opts.goal[1]:.2f})")
        # -- goal
        try:
            reply = await bus.query("goal", {"op": "set", "x": float(opts.goal[0]), "y": float(opts.goal[1])},
                                    timeout=max(2.0, cfg.bus.query_timeout_s))
        except Exception as exc:  # noqa: BLE001 - a timeout or refused query ends this run, not the experiment
            meta["reason"] = f"goal query failed: {exc}"
            return _finish(recorder, meta, cfg, world, wall0)
        if not reply.get("ok"):
            meta["reason"] = f"goal refused: {reply.get('error', reply)}"
            return _finish(recorder, meta, cfg, world, wall0)
        if "goal_id" in reply:
            recorder.set_goal_id(int(reply["goal_id"]))
        meta["goal_id"] = reply.get("goal_id")
        meta["goal_sent_stamp"] = clock.now()
        # -- drive: until the controller reports the end, a collision, or the timeout
        deadline = clock.now() + opts.run_timeout_s
        last_report = clock.now()
        while True:
            with contextlib.suppress(asyncio.TimeoutError):
                await recorder.wait_status(0.25 / cfg.sim.time_scale)
            st = recorder.latest_status()
            truth = recorder.latest_truth()
            if st is not None and st.get("state") == "reached":
                meta["reached"] = True
                meta["reason"] = "reached"
                break
            if st is not None and st.get("state") in ("failed", "aborted"):
                meta["reason"] = f"navigation {st.get('state')}: {st.get('reason') or ''}".strip()
                break
            if truth is not None and truth[4]:
                meta["reason"] = f"collision at ({truth[1]:.2f}, {truth[2]:.2f})"
                break
            if clock.now() > deadline:
                d = st.get("distance_left_m") if st else None
                meta["reason"] = f"timeout after {opts.run_timeout_s:.0f} s" + (f", {d:.2f} m left" if d is not None else "")
                break
            if clock.now() - last_report >= 5.0:
                last_report = clock.now()
                if st is not None and truth is not None:
                    say(f"T={T:.2f} run {run}: {st.get('state')} {st.get('distance_left_m', float('nan')):.2f} m left, "
                        f"at ({truth[1]:.2f}, {truth[2]:.2f})")
        await clock.sleep(opts.settle_s)
        return _finish(recorder, meta, cfg, world, wall0)
    except ExperimentError:
        raise
    except Exception as exc:  # noqa: BLE001 - the run failed; keep what was recorded and say why
        meta["reason"] = f"error: {type(exc).__name__}: {exc}"
        return _finish(recorder, meta, cfg, world, wall0)
    finally:
        if recorder is not None:
            await recorder.stop()
        with contextlib.suppress(Exception):
            await daemon.stop()
        with contextlib.suppress(Exception):
            world.close()


def _finish(recorder: Recorder | None, meta: dict[str, Any], cfg: AmrdConfig, world, wall0: float) -> RunRecord:
    meta["wall_time_s"] = time.monotonic() - wall0
    with contextlib.suppress(Exception):
        meta["world"] = world.summary()
    if recorder is None:
        return RunRecord(meta=meta)
    return recorder.record(meta, use_mcu_feedback=cfg.mcu.control_mode == "mcu")


async def run_experiment(opts: ExperimentOptions, *, progress: Progress | None = None) -> dict[str, Any]:
    """Every T and run, then the report; returns write_report's result plus the records."""
    from ..maps.io import load_map
    from . import report as R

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
            from .mapping import MappingOptions, run_mapping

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
            say(f"T={T:.2f} run {k}: starting (seed {cfg.sim.seed})")
            rec = await run_once(cfg, opts, T, k, progress=say)
            records.append(rec)
            say(f"T={T:.2f} run {k}: {rec.meta.get('reason')} ({rec.meta.get('wall_time_s', 0):.0f} s wall)")
    grid = load_map(resolve(map_yaml or base.map_server.map_file)).grid
    title = f"Final test reproduced (seed Table 6.3): {'built' if map_yaml else 'true'} map, {opts.control_mode} control, {opts.runs} run(s) per T"
    knobs = {k: getattr(opts, k) for k in ("i2c_corruption", "uart_corruption", "mcu_lag", "latency", "slip", "blind_sector") if getattr(opts, k) is not None}
    if knobs:
        notes.append("Honesty options: " + ", ".join(f"{k} = {v}" for k, v in knobs.items()))
    res = R.write_report(opts.out, records, grid=grid, title=title, notes=notes, plots=opts.plots)
    for rec in records:
        rec.save(runs_dir, f"run_T{rec.meta['T_m']:.2f}_r{rec.meta['run']}")
    res["records"] = records
    return res
