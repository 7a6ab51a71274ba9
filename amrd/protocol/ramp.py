"""The localization tuning ramp (seed §3.3, end).

The MCU's outlier filter holds each coordinate in a unit delay initialised at zero and accepts a
new value only when it is within the threshold of the held one, so a robot that starts at
x = 3 m would be rejected forever. Before normal sending, the computer therefore walks each
coordinate from the MCU's held value (zero after power-up) to the real one in steps just under the
threshold (``margin * threshold``), and the filter follows step by step.

Exact rules:
* Each coordinate moves in equal steps of at most ``margin * threshold`` minus the encoding's
  quantisation (so that rounding both ends cannot push a step over the threshold); the last
  step lands on the target; the coordinates advance together (the ramp is as long as the
  longest one).
* theta walks along the wrapped shortest difference, so a ramp from 3.0 to -3.0 crosses +-pi
  (0.28 rad), not zero (6 rad); intermediate values are wrapped to (-pi, pi].
* ``start`` is the MCU's held pose: (0, 0, 0) after power-up, or the pose the UART echoes when
  the computer re-locks a running MCU.

Pure: no I/O.
"""

from __future__ import annotations

import math

from ..geometry import wrap_angle
from ..validation import require_finite


class RampError(ValueError):
    """Parameters for which no ramp exists (e.g. a step smaller than the encoding resolution)."""


def _finite(name: str, v: float) -> float:
    return require_finite(name, v, RampError)


def tuning_ramp(
    target: tuple[float, float, float],
    linear_threshold_m: float,
    angular_threshold_rad: float,
    margin: float,
    start: tuple[float, float, float] = (0.0, 0.0, 0.0),
    resolution: float = 0.01,
) -> list[tuple[float, float, float]]:
    """Poses to send, in order, ending with ``target`` (theta wrapped). Empty when already there."""
    tx, ty, tt = (_finite(f"target[{i}]", v) for i, v in enumerate(target))
    sx, sy, st = (_finite(f"start[{i}]", v) for i, v in enumerate(start))
    lin_t = _finite("linear_threshold_m", linear_threshold_m)
    ang_t = _finite("angular_threshold_rad", angular_threshold_rad)
    m = _finite("margin", margin)
    res = _finite("resolution", resolution)
    if not 0.0 < m < 1.0:
        raise RampError(f"margin must be in (0, 1), got {m}")
    if lin_t <= 0 or ang_t <= 0 or res < 0:
        raise RampError("thresholds must be > 0 and the resolution >= 0")
    # each endpoint may be off by half a resolution unit after rounding
    lin_step = m * lin_t - res
    ang_step = m * ang_t - res
    if lin_step <= 0 or ang_step <= 0:
        raise RampError(
            f"ramp step {m} x threshold is not larger than the encoding resolution {res}: raise the margin or the thresholds"
        )
    dx, dy = tx - sx, ty - sy
    dt = wrap_angle(tt - st)
    n = max(
        math.ceil(abs(dx) / lin_step) if dx else 0,
        math.ceil(abs(dy) / lin_step) if dy else 0,
        math.ceil(abs(dt) / ang_step) if dt else 0,
    )
    out: list[tuple[float, float, float]] = []
    for k in range(1, n + 1):
        f = k / n
        out.append((sx + f * dx, sy + f * dy, wrap_angle(st + f * dt)))
    if out:
        out[-1] = (tx, ty, wrap_angle(tt))
    return out
