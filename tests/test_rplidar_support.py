"""Shared helpers of the RPLIDAR tests (holds no tests itself; named for the area's test prefix)."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np

from amrd.clock import Clock
from amrd.config.lidar import LidarConfig
from amrd.config.sim import SimLidarConfig
from amrd.sim.lidar_emulator import LidarEmulator
from amrd.sim.lidar_scenes import circular_room_source

ROOM_R = 4.0
LASER_AT = (0.6, -0.3)


def fast_sim_config(**kw) -> SimLidarConfig:
    base = dict(motor_spin_up_s=0.05, reset_boot_s=0.05, dropout_prob=0.0)
    base.update(kw)
    return SimLidarConfig(**base)


def fast_lidar_config(port: str, **kw) -> LidarConfig:
    base = dict(port=port, reset_settle_s=0.15, stop_settle_s=0.02, reconnect_initial_s=0.1, reconnect_max_s=0.3,
                read_timeout_s=1.0, command_timeout_s=0.5, min_points_per_scan=20)
    base.update(kw)
    return LidarConfig(**base)


def room_source():
    return circular_room_source(ROOM_R, LASER_AT)


@contextlib.asynccontextmanager
async def running_emulator(cfg: SimLidarConfig | None = None, source=None, link: str | None = None,
                           clock: Clock | None = None, seed: int = 5):
    emu = LidarEmulator(cfg or fast_sim_config(), source or room_source(), clock or Clock(), seed=seed, link=link)
    task = asyncio.get_running_loop().create_task(emu.run())
    try:
        yield emu
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await asyncio.wait_for(task, 2.0)
        emu.close()


def noise_sigma_m(true_m: np.ndarray, cfg: SimLidarConfig) -> np.ndarray:
    pct = np.where(true_m <= 3.0, cfg.noise_pct_near, np.where(true_m <= 5.0, cfg.noise_pct_mid, cfg.noise_pct_far))
    return true_m * pct / 100.0
