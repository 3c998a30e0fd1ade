"""The polish kernel: bounded damped Gauss-Newton on the instrument's kinematics (:mod:`service.solvers.polish`)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core.kernels.kinematics import jacobian, pose_errors_into
from service.core.kernels.layout import C_LOWER, C_UPPER
from service.core.kinematics import Array


@njit(cache=True, fastmath=False)
def polish(q: Array, target: Array, chain: Array, weight: float, norm: float, damping: float, max_iterations: int,
           stop_mm: float, stop_rad: float) -> int:
    """Bounded damped Gauss-Newton on ``x^k + y^k`` from ``q`` (J,) (in place) toward ``target`` (4, 4);
    returns the iterations taken (at most ``max_iterations``).

    ``x = ‖e_p‖`` (mm), ``y = weight·‖e_r‖`` (``weight`` mm per rad), ``k = norm``; ``damping`` λ (mm);
    it stops once ``‖e_p‖ <= stop_mm`` and ``‖e_r‖ <= stop_rad``. Each iteration is a Gauss-Newton
    step ``Δq = (JᵀWJ + λ²I)⁻¹JᵀWe`` with row weights that make ``eᵀWe = x^k + y^k`` at the current
    error (iteratively reweighted least squares; plain weighted least squares at ``k = 2``). A joint at
    a limit that the step would push further out is held there (an active bound), the step is clamped
    to the limits and halved up to eleven times until it lowers the cost (a best effort against the
    limits can need that many); when none does, it ends. So the cost never rises, and a best effort
    against the limits converges to the bounded optimum as a reach does to ~1e-9 mm. Where the normal equations
    are singular to machine precision it ends with the configuration it has (it never raises).
    """
    dof = q.shape[0]
    e = np.empty(6)
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    trial = q.copy()
    pose_errors_into(q, target, chain, e, tip, frames)
    cost = _k_cost(e, weight, norm)
    done = 0
    for _ in range(max_iterations):
        pos = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        rot = math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
        if pos <= stop_mm and rot <= stop_rad:
            break
        J = jacobian(q, tip, frames, chain)
        A = np.zeros((dof, dof))
        b = np.zeros(dof)
        w_pos, w_rot = 1.0, weight
        if norm != 2.0:  # x^k = x^(k-2)·x²: the factor goes into the rows' weights
            w_pos = math.pow(pos + 1e-300, 0.5 * (norm - 2.0))
            w_rot = weight * math.pow(weight * rot + 1e-300, 0.5 * (norm - 2.0))
        for r in range(6):
            w = w_pos if r < 3 else w_rot
            for i in range(dof):
                b[i] += J[r, i] * w * e[r] * w
                for k in range(dof):
                    A[i, k] += J[r, i] * w * J[r, k] * w
        for i in range(dof):
            A[i, i] += damping * damping
        for i in range(dof):  # active bounds: this joint stays where it is
            if (q[i] <= chain[C_LOWER, i] and b[i] < 0.0) or (q[i] >= chain[C_UPPER, i] and b[i] > 0.0):
                for k in range(dof):
                    A[i, k] = 0.0
                    A[k, i] = 0.0
                A[i, i] = 1.0
                b[i] = 0.0
        try:
            dq = np.linalg.solve(A, b)
        except Exception:  # singular to machine precision: a chain of more than six joints whose weights have
            break  # grown with a vanishing error component (k < 2); no step can be computed, the answer stands
        scale = 1.0
        improved = False
        new_cost = cost
        for _try in range(12):
            for j in range(dof):
                trial[j] = min(max(q[j] + scale * dq[j], chain[C_LOWER, j]), chain[C_UPPER, j])
            pose_errors_into(trial, target, chain, e, tip, frames)
            new_cost = _k_cost(e, weight, norm)
            if new_cost < cost:
                improved = True
                break
            scale *= 0.5
        if not improved:
            break
        done += 1
        q[:] = trial
        cost = new_cost
    return done


@njit(cache=True, fastmath=False)
def _k_cost(e: Array, weight: float, norm: float) -> float:
    """``x^k + y^k``, ``x = ‖e_p‖``, ``y = weight·‖e_r‖``: what :func:`polish` lowers."""
    x2 = e[0] ** 2 + e[1] ** 2 + e[2] ** 2
    y2 = weight * weight * (e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
    if norm == 2.0:
        return x2 + y2
    return math.pow(x2, 0.5 * norm) + math.pow(y2, 0.5 * norm)
