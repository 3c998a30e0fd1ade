"""The best achievable error for a training target (privileged information for the reward only).

For a target past the joint limits, the policy is rewarded for approaching the lowest
tolerance-relative error ``ρ* = min_q relative_error(q)`` over q inside the limits
(:func:`service.core.policy_step.relative_error`, the measure the solver ranks its best effort by), found
here by bounded nonlinear least squares. The policy never observes ``ρ*``: it only shapes the reward,
so that a best effort close to the constrained optimum is worth as much as a reach (without it, the
log-error reward gives almost nothing for the last 10 % of a best effort).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from service.core.formulation import Formulation, error_scales
from service.core.kernels import kinematics as kin
from service.core.kernels.layout import chain_array
from service.core.kinematics import Array, Instrument

_TINY = 1e-12  # keeps the residual's scale factor finite at a zero error


def best_effort_optimum(
    instrument: Instrument, target2base: Array, starts: Array, formulation: Formulation,
    goal_size_mm: float, goal_rot_deg: float,
) -> tuple[Array, float]:
    """The configuration inside the limits with the lowest :func:`~service.core.policy_step.relative_error`
    (the best of the local optima reached from ``starts``) and that error.

    The residual is the scaled 6-vector error with each half multiplied by its norm to the power
    ``(k − 2)/2``, so that its squared norm is ``x^k + y^k`` (``k`` = ``best_effort_norm``).

    :param starts: ``(k, 5)`` start configurations inside the limits.
    """
    s_p, s_r = error_scales(formulation, goal_size_mm, goal_rot_deg)
    orientation = 0.0 if formulation.goal == "position" else np.degrees(1.0) / float(s_r)  # not measured: 0
    scale = np.array([1 / float(s_p)] * 3 + [orientation] * 3)
    half_power = (formulation.best_effort_norm - 2.0) / 2.0

    # the compiled pose error (least_squares differentiates it numerically, some 30 calls per start)
    error = kin.pose_error_at(chain_array(instrument), target2base)

    def residual(q: Array) -> Array:
        u = error(q) * scale
        if half_power == 0.0:
            return u
        x, y = np.linalg.norm(u[:3]) + _TINY, np.linalg.norm(u[3:]) + _TINY
        return np.concatenate([u[:3] * x**half_power, u[3:] * y**half_power])

    best_q, best = np.asarray(starts[0], dtype=np.float64), np.inf
    lower, upper = instrument.lower, instrument.upper
    for q0 in starts:
        x0 = np.clip(q0, lower + 1e-9, upper - 1e-9)
        sol = least_squares(residual, x0, bounds=(lower, upper), method="trf", x_scale="jac", max_nfev=200)
        value = float(np.sum(sol.fun**2)) ** (1.0 / formulation.best_effort_norm)
        if value < best:
            best_q, best = sol.x, value
    return best_q, best


def best_relative_error(
    instrument: Instrument, target2base: Array, starts: Array, formulation: Formulation,
    goal_size_mm: float, goal_rot_deg: float,
) -> float:
    """Lowest :func:`~service.core.policy_step.relative_error` over q inside the limits
    (see :func:`best_effort_optimum`)."""
    return best_effort_optimum(instrument, target2base, starts, formulation, goal_size_mm, goal_rot_deg)[1]
