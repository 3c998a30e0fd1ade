"""Baselines a Python engineer would pick: bounded nonlinear least squares (scipy), for eval and bench."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from service.core.kinematics import Array, Instrument, pose_error
from service.solvers.result import SolveResult, Tolerance, finish, pose_errors


class LeastSquaresSolver:
    """``scipy.optimize.least_squares`` (trf) with the joint limits as bounds and DLS's residual.

    The residual is the 6-vector pose error, the rotation part weighted by ``orientation_weight``
    (mm per rad, as :class:`service.solver.DLSConfig`); the analytic Jacobian is not passed, scipy
    differentiates numerically (the generic use).
    """

    name = "lsq"

    def __init__(self, instrument: Instrument | None = None, orientation_weight: float = 10.0,
                 tolerance: Tolerance | None = None, max_nfev: int = 200) -> None:
        self.instrument = instrument or Instrument.default()
        self.tolerance = tolerance or Tolerance()
        self.weights = np.array([1.0, 1.0, 1.0] + [orientation_weight] * 3)
        self.max_nfev = max_nfev

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        inst = self.instrument
        lower, upper = inst.lower, inst.upper
        x0 = np.clip(np.asarray(q_start, dtype=np.float64), lower, upper)

        def residual(q: Array) -> Array:
            return pose_error(inst.fk_batch(q[None]), target2base)[0] * self.weights

        sol = least_squares(residual, x0, bounds=(lower, upper), method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12,
                            max_nfev=self.max_nfev)
        path = np.stack([x0, np.clip(sol.x, lower, upper)])
        return finish(inst, self.name, path, target2base, tolerance or self.tolerance, int(sol.nfev),
                      pose_errors(inst, x0, target2base))
