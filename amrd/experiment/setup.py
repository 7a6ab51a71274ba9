"""Setting up a run of the experiment: its options, the per-run config (T, seeds, the honesty
knobs, a private bus port) and the errors; shared by the final test (``runner``) and the mapping
phase (``mapping``)."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

from ..bus import free_tcp_port
from ..config import AmrdConfig, ConfigError, config_from_dict, load_config
from ..paths import resolve_data_path

SEED_THRESHOLDS = (0.15, 0.25, 0.35, 0.45)
SEED_START = (0.0, 0.0, 0.0)
SEED_GOAL = (3.8, 2.8)


class ExperimentError(RuntimeError):
    """The experiment could not be set up (a bad option or config), or a phase of it could not go on."""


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
    controller: str = "seed_p"             # controller.law: seed_p (the seed's), rpp (regulated pure pursuit)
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
        if self.controller not in ("seed_p", "rpp"):
            raise ExperimentError(f"--controller: must be 'seed_p' or 'rpp', got {self.controller!r}")
        if self.controller != "seed_p" and self.control_mode == "mcu":
            raise ExperimentError("--controller rpp needs --control-mode computer (the MCU runs the seed's controller)")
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


def set_dotted(d: dict, dotted: str, value: Any) -> None:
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


#: The experiment's fault options (``ExperimentOptions`` attribute, None: the config's) and the
#: sim config key each sets.
_FAULT_OPTIONS = (
    ("i2c_corruption", "sim.mcu.i2c_corruption_prob"),
    ("uart_corruption", "sim.mcu.uart_corruption_prob"),
    ("mcu_lag", "sim.mcu.cycle_lag_s"),
    ("latency", "sim.mcu.i2c_latency_s"),
    ("slip", "sim.physics.slip_pct"),
    ("blind_sector", "sim.lidar.blind_sector_width_rad"),
)


def run_config(base: AmrdConfig, opts: ExperimentOptions, T: float, run: int, *, map_yaml: str | None = None,
               port: int | None = None) -> AmrdConfig:
    """The config of one run: the base with T, the seeds, the honesty knobs and a private bus port."""
    d = base.model_dump(mode="python")
    seed = int(opts.seed) + int(run)
    set_dotted(d, "tracker.threshold_m", float(T))
    # the seed's tracker stopped once the final point was within T too (§5.4, §6.3.1)
    set_dotted(d, "tracker.goal_tolerance_m", float(T))
    set_dotted(d, "sim.seed", seed)
    set_dotted(d, "amcl.seed", seed)
    set_dotted(d, "sim.time_scale", float(opts.time_scale))
    set_dotted(d, "sim.start.x_m", float(opts.start[0]))
    set_dotted(d, "sim.start.y_m", float(opts.start[1]))
    set_dotted(d, "sim.start.theta_rad", float(opts.start[2]))
    # the seed set the AMCL initial pose on the known start (§6.2: "tune the robot localization")
    set_dotted(d, "amcl.initial_pose.x_m", float(opts.start[0]))
    set_dotted(d, "amcl.initial_pose.y_m", float(opts.start[1]))
    set_dotted(d, "amcl.initial_pose.theta_rad", float(opts.start[2]))
    set_dotted(d, "mcu.control_mode", opts.control_mode)
    # the law's look-ahead is T (controller.rpp.lookahead_m None: tracker.threshold_m)
    set_dotted(d, "controller.law", opts.controller)
    set_dotted(d, "slam.mode", "odometry")
    for option, key in _FAULT_OPTIONS:
        value = getattr(opts, option)
        if value is not None:
            set_dotted(d, key, float(value))
    if map_yaml:
        set_dotted(d, "map_server.map_file", map_yaml)
    port = free_tcp_port() if port is None else port
    set_dotted(d, "bus.listen", [f"tcp/127.0.0.1:{port}"])
    set_dotted(d, "bus.connect", [])
    set_dotted(d, "bus.multicast_scouting", False)
    for k, v in opts.extra.items():
        set_dotted(d, k, v)
    try:
        return config_from_dict(d, source=f"experiment run T={T} run={run}")
    except ConfigError as exc:
        raise ExperimentError(str(exc)) from None
