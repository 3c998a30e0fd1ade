"""The C library's transcendental functions as numpy ufuncs, for bitwise agreement with the kernels.

The compiled kernels (:mod:`service.fused`) call ``atan2``, ``log10``, ``hypot`` and ``pow`` of the C
library, as numba lowers ``math``. numpy's own float64 versions of these four are vectorized
differently (on this project's AVX-512 machines they differ from the C library's in the last bit for
1–20 % of inputs), which is enough to make the numpy reference loop and the fused loop part ways on a
long best-effort path. The numpy definitions (:mod:`service.kinematics`, :mod:`service.formulation`,
:mod:`service.rotations`) therefore use these ufuncs, compiled by numba from the same ``math`` calls:
one implementation of each function on both paths. ``sin``, ``cos`` and ``sqrt`` need nothing: numpy's
agree with the C library's bit for bit (``tests/test_policy_solver.py`` checks all of it).
"""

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
