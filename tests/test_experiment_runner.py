"""Runner set-up (per-run config, option checks) and the recorder's intake, without a daemon."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from amrd.config import config_from_dict
from amrd.experiment.recorder import Recorder
from amrd.experiment.runner import ExperimentError, ExperimentOptions, run_config
from amrd.messages import types as T


def _base():
    return config_from_dict({"sim": {}, "mcu": {"i2c": {"backend": "sim"}}})


def test_run_config_sets_threshold_seeds_knobs_and_private_port():
    opts = ExperimentOptions(seed=7, i2c_corruption=0.1, uart_corruption=0.05, mcu_lag=0.4, latency=0.02, slip=3.0,
                             control_mode="mcu", time_scale=2.0, blind_sector=1.2)
    a = run_config(_base(), opts, 0.35, 2)
    assert a.tracker.threshold_m == 0.35
    assert a.tracker.goal_tolerance_m == 0.35           # the seed stopped within T of the final point
    assert a.sim.seed == 9 and a.amcl.seed == 9          # seed + run: common random numbers across T
    assert a.sim.mcu.i2c_corruption_prob == 0.1 and a.sim.mcu.uart_corruption_prob == 0.05
    assert a.sim.mcu.cycle_lag_s == 0.4 and a.sim.mcu.i2c_latency_s == 0.02 and a.sim.physics.slip_pct == 3.0
    assert a.mcu.control_mode == "mcu" and a.sim.time_scale == 2.0
    assert a.sim.lidar.blind_sector_width_rad == 1.2
    assert a.slam.mode == "odometry"
    assert (a.amcl.initial_pose.x_m, a.amcl.initial_pose.y_m) == (0.0, 0.0)
    assert len(a.bus.listen) == 1 and a.bus.listen[0].startswith("tcp/127.0.0.1:")
    assert not a.bus.multicast_scouting
    b = run_config(_base(), opts, 0.15, 2, map_yaml="maps/built.yaml")
    assert b.sim.seed == a.sim.seed and b.map_server.map_file == "maps/built.yaml"


def test_run_config_rejects_bad_override():
    with pytest.raises(ExperimentError, match="tracker.threshold_m"):
        run_config(_base(), ExperimentOptions(), -0.1, 0)


@pytest.mark.parametrize("kw, msg", [
    ({"thresholds": ()}, "--thresholds"),
    ({"thresholds": (0.2, float("nan"))}, "--thresholds"),
    ({"runs": 0}, "--runs"),
    ({"map": "painted"}, "--map"),
    ({"control_mode": "remote"}, "--control-mode"),
    ({"i2c_corruption": 1.5}, "--i2c-corruption"),
    ({"mcu_lag": -1.0}, "--mcu-lag"),
    ({"slip": 100.0}, "--slip"),
    ({"blind_sector": 7.0}, "--blind-sector"),
])
def test_options_are_checked(kw, msg):
    with pytest.raises(ExperimentError, match=msg):
        ExperimentOptions(**kw).validate()


class _FakeSub:
    def __init__(self):
        self.q: asyncio.Queue = asyncio.Queue()
        self.closed = False

    def __aiter__(self):
        return self

    async def __anext__(self):
        return await self.q.get()

    def close(self):
        self.closed = True


class _FakeBus:
    """Test double with the Bus subscribe contract (docs/architecture.md)."""

    def __init__(self):
        self.subs: dict[str, _FakeSub] = {}

    def subscribe(self, topic, cls, maxsize=8):
        s = self.subs[topic] = _FakeSub()
        return s

    def publish(self, topic, msg):
        self.subs[topic].q.put_nowait(msg)


async def test_recorder_keeps_one_run():
    bus = _FakeBus()
    rec = Recorder(bus)
    rec.start()
    try:
        bus.publish("path", T.Path(stamp=1.0, points=np.array([[0.0, 0.0], [1.0, 0.0]]), goal_id=1))
        bus.publish("path", T.Path(stamp=1.5, points=np.array([[9.0, 9.0], [1.0, 0.0]]), goal_id=2))
        for k in range(5):
            bus.publish("sim/truth", T.SimTruth(stamp=1.0 + k, x=0.1 * k, y=0.0, theta=0.0, v=0.1, omega=0.0,
                                                wheel_omega_right=1.0, wheel_omega_left=1.0, collision=k == 3))
            cov = np.diag([0.01, 0.01, 0.001])
            bus.publish("amcl/pose", T.Pose(stamp=1.0 + k, frame_id="map", x=0.1 * k, y=0.01, theta=0.0, covariance=cov))
            bus.publish("cmd/wheels", T.WheelCommand(stamp=1.0 + k, dc_right=20.0 if 0 < k < 4 else 0.0, dc_left=20.0 if 0 < k < 4 else 0.0))
        bus.publish("nav/status", T.NavStatus(**_status_kwargs(goal_id=1, state="succeeded")))
        rec.set_goal_id(1)
        await asyncio.wait_for(rec.wait_first("nav/status", 1.0), 2.0)
        for _ in range(20):
            await asyncio.sleep(0)
    finally:
        await rec.stop()
    r = rec.record({"T_m": 0.25, "run": 0})
    np.testing.assert_allclose(r.ideal, [[0, 0], [1, 0]])       # the first path of goal 1
    assert len(r.truth_t) == 5 and r.collisions == 1
    assert r.amcl_cov.shape == (5, 3, 3) and r.amcl_cov[0, 0, 0] == pytest.approx(0.01)
    assert r.wheels_dc.shape == (5, 2)
    assert r.status[-1]["state"] == "succeeded"
    assert all(s.closed for s in bus.subs.values())


def _status_kwargs(**kw):
    fields = T.NavStatus.__dataclass_fields__ if hasattr(T.NavStatus, "__dataclass_fields__") else {}
    base = {"stamp": 6.0, "goal_id": 1, "state": "succeeded", "distance_left_m": 0.0, "reason": ""}
    base.update(kw)
    return {k: v for k, v in base.items() if not fields or k in fields}
