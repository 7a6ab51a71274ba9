"""What counts as a number in a request, a file or an argument, defined once: a real number
(int, float, numpy scalar), never a bool or a string, so ``"5"`` and ``True`` are refused rather
than read as 5 and 1. Callers raise their own error type naming the field."""

from __future__ import annotations

import math
import numbers


def as_number(v: object) -> float | None:
    """``v`` as a float when it is a real number (possibly inf or NaN), else None."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    return float(v)


def as_finite(v: object) -> float | None:
    """``v`` as a float when it is a finite real number, else None."""
    f = as_number(v)
    return f if f is not None and math.isfinite(f) else None


def require_finite(name: str, v: object, error: type[Exception] = ValueError) -> float:
    """``v`` as a float, or ``error`` saying that ``name`` must be a finite number."""
    f = as_finite(v)
    if f is None:
        raise error(f"{name} must be a finite number, got {v!r}")
    return f
