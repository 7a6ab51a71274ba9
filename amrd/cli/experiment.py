"""``amrd experiment``: the seed's final test (chapter 6) in the simulated seed room, and its report.

    amrd experiment [--thresholds 0.15 0.25 0.35 0.45] [--runs N] [--seed S] [--out DIR]
                    [--map true|built] [--built-map YAML] [--control-mode computer|mcu] [--controller seed_p|rpp]
                    [--time-scale S] [--i2c-corruption P] [--uart-corruption P] [--mcu-lag S]
                    [--latency S] [--slip PCT] [--blind-sector RAD] [--config etc/sim.yaml]
    amrd experiment mapping [--out DIR] [--name NAME] [--seed S] [--time-scale S]

The first writes DIR/results.csv, DIR/table.md + table.csv (next to the seed's Table 6.3),
DIR/paths_T*.png (Fig. 6.7-6.10), DIR/errors.png (Fig. 6.11) and DIR/runs/ (every run's record).
Exit status 0 when every run reached the goal without a collision, 1 otherwise, 2 on bad options.
The second is the mapping phase (§4.1): a scripted route with the scan matcher in mapping mode,
the map saved through ``map/save`` and compared with the true map.
"""

from __future__ import annotations

import argparse
import asyncio
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", nargs="?", choices=("run", "mapping"), default="run",
                   help="run: the final test (default); mapping: the mapping phase only")
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.15, 0.25, 0.35, 0.45], metavar="T",
                   help="reach thresholds T (m), seed §6.2 (default: 0.15 0.25 0.35 0.45)")
    p.add_argument("--runs", type=int, default=1, help="runs per T; the table shows mean ± std (default 1)")
    p.add_argument("--seed", type=int, default=1, help="noise seed of run 0; run k uses seed + k (default 1)")
    p.add_argument("--out", default="experiment", help="report folder (default ./experiment)")
    p.add_argument("--config", default="etc/sim.yaml", help="simulation config (default etc/sim.yaml)")
    p.add_argument("--map", choices=("true", "built"), default="true",
                   help="robot's map: the true one, or the mapping phase's (built first unless --built-map)")
    p.add_argument("--built-map", default="", metavar="YAML", help="with --map built: use this saved map instead of mapping first")
    p.add_argument("--control-mode", choices=("computer", "mcu"), default="computer",
                   help="computer: the daemon sends duty cycles (the seed's final set-up); mcu: the MCU runs the control")
    p.add_argument("--controller", choices=("seed_p", "rpp"), default="seed_p",
                   help="control law: seed_p, the seed's P-controller (default); rpp, regulated pure pursuit with look-ahead T")
    p.add_argument("--time-scale", type=float, default=1.0, help="sim seconds per wall second (default 1)")
    p.add_argument("--i2c-corruption", type=float, default=None, metavar="P", help="probability each I2C byte is corrupted")
    p.add_argument("--uart-corruption", type=float, default=None, metavar="P", help="probability each UART byte is corrupted")
    p.add_argument("--mcu-lag", type=float, default=None, metavar="S", help="MCU processing lag (s), the seed's overloaded MCU")
    p.add_argument("--latency", type=float, default=None, metavar="S", help="delivery latency of every I2C write to the MCU (s)")
    p.add_argument("--slip", type=float, default=None, metavar="PCT", help="systematic wheel slip (%%)")
    p.add_argument("--blind-sector", type=float, default=None, metavar="RAD",
                   help="LiDAR blind sector width at the rear (rad), as the seed's robot body hid it")
    p.add_argument("--timeout", type=float, default=150.0, metavar="S", help="sim seconds allowed per run after the goal (default 150)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--name", default="built_seed_room", help="mapping: name of the saved map (default built_seed_room)")
    p.add_argument("--log-level", choices=("debug", "info", "warning", "error"), default="warning",
                   help="daemon log level; logs go to stderr (default warning)")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from ..experiment.runner import ExperimentError, ExperimentOptions, run_experiment
    from ..log import configure_logging

    configure_logging(args.log_level, "auto", stream=sys.stderr)
    if not args.no_plots and args.action != "mapping":
        from ..experiment.report import ReportDependencyMissing, require_matplotlib

        try:
            require_matplotlib()
        except ReportDependencyMissing as exc:
            print(f"amrd experiment: {exc}", file=sys.stderr)
            return 2
    try:
        if args.action == "mapping":
            from ..experiment.mapping import mapping_main
            from ..experiment.runner import load_base_config

            base = load_base_config(args.config)
            assert base.sim is not None  # load_base_config refuses a config without one
            base.sim.seed = args.seed
            base.sim.time_scale = args.time_scale
            return mapping_main(base, args.name, args.out)
        opts = ExperimentOptions(
            thresholds=tuple(args.thresholds), runs=args.runs, seed=args.seed, out=args.out, config=args.config,
            map=args.map, built_map=args.built_map, control_mode=args.control_mode, controller=args.controller, time_scale=args.time_scale,
            i2c_corruption=args.i2c_corruption, uart_corruption=args.uart_corruption, mcu_lag=args.mcu_lag,
            latency=args.latency, slip=args.slip, blind_sector=args.blind_sector, run_timeout_s=args.timeout, plots=not args.no_plots,
        )
        res = asyncio.run(run_experiment(opts, progress=_say))
    except ExperimentError as exc:
        print(f"amrd experiment: {exc}", file=sys.stderr)
        return 2
    with open(f"{args.out}/table.md", encoding="utf-8") as fh:
        print(fh.read())
    ok = bool(res["checks"].get("all_reached")) and bool(res["checks"].get("no_collision"))
    return 0 if ok else 1
