"""Baselines a Python engineer would pick: bounded nonlinear least squares (scipy), for eval and bench."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.optimize import least_squares

from service.core.goals import GOALS, Goal
from service.core.kinematics import Array, Instrument, pose_error
from service.solvers.result import SolveResult, Tolerance, finish, pose_errors


class LeastSquaresSolver:
    """``scipy.optimize.least_squares`` (trf) with the joint limits as bounds and DLS's residual.

    The residual is the 6-vector pose error, the rotation part weighted by ``orientation_weight``
    (mm per rad, as :class:`service.solvers.dls.DLSConfig`); the analytic Jacobian is not passed, scipy
    differentiates numerically (the generic use). It solves the goals below a pose too (:meth:`solve`).
    """

    name = "lsq"

    def __init__(self, instrument: Instrument | None = None, orientation_weight: float = 10.0,
                 tolerance: Tolerance | None = None, max_nfev: int = 200) -> None:
        self.instrument = instrument or Instrument.default()
        self.tolerance = tolerance or Tolerance()
        self.weights = np.array([1.0, 1.0, 1.0] + [orientation_weight] * 3)
        self.max_nfev = max_nfev

    goals: tuple[Goal, ...] = GOALS
    displacement_weight = 1e-3  # position goal: the residual's share for the scaled joint motion from the start
    position_weight = 1e3  # position priority's second stage: the position held by a stiff residual (per mm)

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose") -> SolveResult:
        """``goal`` (:mod:`service.core.goals`): ``pose`` (DLS's residual); ``position`` (the position error,
        then ``displacement_weight`` × the range-scaled motion from the start: the least motion among the
        answers); ``position_priority`` (that, then the weighted orientation with the position held by
        ``position_weight``)."""
        inst = self.instrument
        lower, upper = inst.lower, inst.upper
        x0 = np.clip(np.asarray(q_start, dtype=np.float64), lower, upper)
        scale = upper - lower

        def run(residual: Callable[[Array], Array], start: Array) -> tuple[Array, int]:
            sol = least_squares(residual, start, bounds=(lower, upper), method="trf", xtol=1e-12, ftol=1e-12,
                                gtol=1e-12, max_nfev=self.max_nfev)
            return np.clip(sol.x, lower, upper), int(sol.nfev)

        def pose_residual(q: Array) -> Array:
            return pose_error(inst.fk_batch(q[None]), target2base)[0] * self.weights

        def position_residual(q: Array) -> Array:
            e = pose_error(inst.fk_batch(q[None]), target2base)[0]
            return np.concatenate([e[:3], self.displacement_weight * (q - x0) / scale])

        def held_residual(q: Array) -> Array:
            e = pose_error(inst.fk_batch(q[None]), target2base)[0]
            return np.concatenate([self.position_weight * e[:3], self.weights[3:] * e[3:]])

        if goal == "pose":
            q, nfev = run(pose_residual, x0)
        else:
            q, nfev = run(position_residual, x0)
            if goal == "position_priority":
                q, more = run(held_residual, q)
                nfev += more
        return finish(inst, self.name, np.stack([x0, q]), target2base, tolerance or self.tolerance, nfev,
                      pose_errors(inst, x0, target2base), goal=goal)
