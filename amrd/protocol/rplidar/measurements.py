"""Decoded measurements in the device's own units (see the package docstring)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

_EMPTY_I32 = np.zeros(0, np.int32)  # zero-length arrays, shared by every empty batch


_EMPTY_U8 = np.zeros(0, np.uint8)


_EMPTY_BOOL = np.zeros(0, bool)


for _a in (_EMPTY_I32, _EMPTY_U8, _EMPTY_BOOL):
    _a.flags.writeable = False


@dataclasses.dataclass
class Measurements:
    """A batch of decoded samples in device units (clockwise degrees x 64, mm x 4)."""

    angle_q6: np.ndarray  # int32, [0, 360*64)
    dist_q2: np.ndarray  # int32, 0 = invalid
    quality: np.ndarray  # uint8, SDK scale 0..255
    start: np.ndarray  # bool, first sample of a new revolution

    def __len__(self) -> int:
        return int(self.angle_q6.shape[0])

    @property
    def angle_deg(self) -> np.ndarray:
        return self.angle_q6.astype(np.float64) / 64.0

    @property
    def distance_mm(self) -> np.ndarray:
        return self.dist_q2.astype(np.float64) / 4.0

    @property
    def angle_z_q14(self) -> np.ndarray:
        """The SDK's "HQ" angle unit (degrees x 16384 / 90), a lossy conversion (§9.6)."""
        return (self.angle_q6.astype(np.int64) << 8) // 90

    @classmethod
    def empty(cls) -> Measurements:
        return cls(_EMPTY_I32, _EMPTY_I32, _EMPTY_U8, _EMPTY_BOOL)

    @classmethod
    def concat(cls, parts: Iterable[Measurements]) -> Measurements:
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(
            np.concatenate([p.angle_q6 for p in parts]),
            np.concatenate([p.dist_q2 for p in parts]),
            np.concatenate([p.quality for p in parts]),
            np.concatenate([p.start for p in parts]),
        )
