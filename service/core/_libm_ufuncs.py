"""The numba-compiled ufuncs behind :mod:`service.core.libm` (imported on first use: numba takes ~0.8 s to import)."""

from __future__ import annotations

import math
from typing import Any

from numba import vectorize

_F2 = ["float64(float64, float64)"]


@vectorize(_F2, cache=True)
def _atan2(y: float, x: float) -> float:
    return math.atan2(y, x)


@vectorize(["float64(float64)"], cache=True)
def _log10(x: float) -> float:
    return math.log10(x)


@vectorize(_F2, cache=True)
def _hypot(x: float, y: float) -> float:
    return math.hypot(x, y)


@vectorize(_F2, cache=True)
def _power(x: float, y: float) -> float:
    return x**y


atan2: Any = _atan2
log10: Any = _log10
hypot: Any = _hypot
power: Any = _power
