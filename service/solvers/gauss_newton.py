"""The compiled numerical peer: bounded damped Gauss-Newton from the request's start, in numba.

What an IK engineer would pick against a learned solver: the analytic Jacobian, damped normal equations
``Δq = (JᵀWJ + λ²I)⁻¹JᵀWe`` with DLS's weighting (``weight_mm_per_rad`` on the rotation rows), a joint at
an active limit held, each step clamped to the limits and halved until the weighted error falls; stop
once both errors are within the request's tolerance, or when no step lowers the error (a best effort,
the bounded optimum of DLS's measure). It is the polish's kernel (:mod:`service.core.polish_kernel`) run
from the start instead of from the policy's answer.

Its path is the start and the answer only: a Gauss-Newton step can be long, and the service commands a
policy's path whose steps are bounded. It is a peer for ``endo-ik eval`` and ``endo-ik bench``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.core.kernels import chain_array, errors_of
from service.core.kinematics import Array, Instrument
from service.core.polish_kernel import polish
from service.solvers.result import SolveResult, Tolerance, finish


@dataclass(frozen=True)
class GaussNewtonConfig:
    """:param weight_mm_per_rad: mm of position error that weigh as much as 1 rad of orientation error (DLS's).
    :param damping: λ of the damped step (mm). :param max_iterations: iteration cap.
    :param tolerance: the default reach tolerance (a request's own replaces it)."""

    weight_mm_per_rad: float = 10.0
    damping: float = 1e-3
    max_iterations: int = 100
    tolerance: Tolerance = field(default_factory=Tolerance)

    def __post_init__(self) -> None:
        for name in ("weight_mm_per_rad", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"GaussNewtonConfig.{name}: expected a positive finite number, got {value!r}")
        if self.max_iterations < 1:
            raise ValueError(f"GaussNewtonConfig.max_iterations: expected at least 1, got {self.max_iterations!r}")


class GaussNewtonSolver:
    """Bounded damped Gauss-Newton, compiled (numba), from the request's start."""

    name = "gn"

    def __init__(self, instrument: Instrument | None = None, config: GaussNewtonConfig | None = None) -> None:
        self.instrument = instrument or Instrument.default()
        self.config = config or GaussNewtonConfig()
        self.chain = chain_array(self.instrument)

    @property
    def tolerance(self) -> Tolerance:
        return self.config.tolerance

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        """Solve for ``target2base`` ``(4, 4)`` from ``q_start`` ``(J,)``; ``steps`` counts iterations."""
        c, tol = self.config, tolerance or self.config.tolerance
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        start = self.instrument.clamp(np.asarray(q_start, dtype=np.float64))
        start_errors = errors_of(start, target, self.chain)
        q = start.copy()
        iterations = polish(q, target, self.chain, c.weight_mm_per_rad, 2.0, c.damping, c.max_iterations,
                            tol.position_mm, math.radians(tol.orientation_deg))
        errors = errors_of(q, target, self.chain)
        return finish(self.instrument, self.name, np.stack([start, q]), target2base, tol, int(iterations),
                      start_errors, errors)
