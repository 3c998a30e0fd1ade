"""The best achievable error for a training target (privileged information for the reward only).

For a target past the joint limits, the policy is rewarded for approaching the lowest
tolerance-relative error ``ρ* = min_q hypot(e_p/goal_size, e_r/goal_rot)`` over q inside the
limits, found here by bounded nonlinear least squares. The policy never observes ``ρ*``: it only
shapes the reward, so that a best effort close to the constrained optimum is worth as much as a
reach (without it, the log-error reward gives almost nothing for the last 10 % of a best effort).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from service.kinematics import Array, Instrument, pose_error


def best_relative_error(
    instrument: Instrument, base2target: Array, starts: Array, goal_size_mm: float, goal_rot_deg: float,
) -> float:
    """Lowest ``hypot(e_p/goal_size, e_r/goal_rot)`` (e_r in degrees) over q inside the limits.

    :param starts: ``(k, 5)`` start configurations inside the limits; the best local optimum wins.
    """
    scale = np.array([1 / goal_size_mm] * 3 + [np.degrees(1.0) / goal_rot_deg] * 3)

    def residual(q: Array) -> Array:
        return pose_error(instrument.fk_batch(q[None]), base2target)[0] * scale

    best = np.inf
    lower, upper = instrument.lower, instrument.upper
    for q0 in starts:
        x0 = np.clip(q0, lower + 1e-9, upper - 1e-9)
        sol = least_squares(residual, x0, bounds=(lower, upper), method="trf", x_scale="jac", max_nfev=200)
        best = min(best, float(np.linalg.norm(sol.fun)))
    return best
