"""The C library's transcendental functions as numpy ufuncs, for bitwise agreement with the kernels.

The compiled kernels (:mod:`service.solvers.fused`) call ``atan2``, ``log10``, ``hypot`` and ``pow`` of the C
library, as numba lowers ``math``. numpy's own float64 versions of these four are vectorized
differently (on this project's AVX-512 machines they differ from the C library's in the last bit for
1–20 % of inputs), which is enough to make the numpy reference loop and the fused loop part ways on a
long best-effort path. The numpy definitions (:mod:`service.core.kinematics`, :mod:`service.core.formulation`,
:mod:`service.core.rotations`) therefore use these ufuncs, compiled by numba from the same ``math`` calls:
one implementation of each function on both paths. ``sin``, ``cos`` and ``sqrt`` need nothing: numpy's
agree with the C library's bit for bit (``tests/test_policy_solver.py`` checks all of it).

numba is imported on the first call, not with this module: the wire codec and the command-line
client import the rotations without paying for it.
"""

from __future__ import annotations

from functools import cache
from types import ModuleType
from typing import Any


@cache
def _ufuncs() -> ModuleType:
    from service.core import _libm_ufuncs

    return _libm_ufuncs


def atan2(y: Any, x: Any) -> Any:
    return _ufuncs().atan2(y, x)


def log10(x: Any) -> Any:
    return _ufuncs().log10(x)


def hypot(x: Any, y: Any) -> Any:
    return _ufuncs().hypot(x, y)


def power(x: Any, y: Any) -> Any:
    return _ufuncs().power(x, y)
