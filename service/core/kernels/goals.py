"""Compiled numerical IK for the goals below a full pose (:mod:`service.core.goals`): the position alone (and,
with it held, the least motion from the start), and the position first with the orientation as close as
the instrument allows there.

Both work in joints scaled by their range (``scale`` = upper − lower), so that "least motion" weighs a
millimetre of insertion against a radian of bend as the joint ranges do. Each iteration is damped,
bounded (a joint at a limit that the step would push further out is held) and line-searched (the step
clamped to the limits and halved until it improves), as :func:`service.core.kernels.polish.polish`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core.kernels.kinematics import jacobian, pose_errors_into
from service.core.kernels.layout import C_LOWER, C_UPPER
from service.core.kinematics import Array


@njit(cache=True, fastmath=False)
def _damped_pinv(A: Array, damping: float) -> Array:
    """``Aᵀ(AAᵀ + λ²I)⁻¹`` of ``A`` (m, n): the damped minimum-norm inverse."""
    m = A.shape[0]
    G = A @ A.T
    for i in range(m):
        G[i, i] += damping * damping
    return np.ascontiguousarray(np.linalg.solve(G, A).T)


@njit(cache=True, fastmath=False)
def _held(q: Array, chain: Array, direction: Array, columns: Array) -> None:
    """Zero the columns of joints at a limit that ``direction`` would push further out."""
    for j in range(q.shape[0]):
        if (q[j] <= chain[C_LOWER, j] and direction[j] < 0.0) or (q[j] >= chain[C_UPPER, j] and direction[j] > 0.0):
            for r in range(columns.shape[0]):
                columns[r, j] = 0.0


@njit(cache=True, fastmath=False)
def _work(q: Array, chain: Array) -> tuple[Array, Array, Array, Array, Array]:
    """Buffers of one solve (the pose error, the tip, the frames, a trial ``q``) and the joints' ranges."""
    dof = q.shape[0]
    scale = np.empty(dof)
    for j in range(dof):
        scale[j] = chain[C_UPPER, j] - chain[C_LOWER, j]
    return np.empty(6), np.empty((4, 4)), np.empty((dof, 4, 4)), q.copy(), scale


@njit(cache=True, fastmath=False)
def _measure_trial(q: Array, dq: Array, step: float, scale: Array, trial: Array, target: Array, chain: Array,
                   e: Array, tip: Array, frames: Array) -> None:
    """``trial = clamp(q + step·dq·scale)`` (``dq`` in range-scaled joints), then its pose error into ``e``."""
    for j in range(q.shape[0]):
        trial[j] = min(max(q[j] + step * dq[j] * scale[j], chain[C_LOWER, j]), chain[C_UPPER, j])
    pose_errors_into(trial, target, chain, e, tip, frames)


@njit(cache=True, fastmath=False)
def position_goal(q: Array, target: Array, chain: Array, damping: float, max_iterations: int,
                  stop_mm: float) -> int:
    """Move ``q`` (J,) in place until the tip position is within ``stop_mm`` of ``target``'s (4, 4), each step
    the least scaled joint motion that the linearized position error asks for; returns the iterations."""
    dof = q.shape[0]
    e, tip, frames, trial, scale = _work(q, chain)
    pose_errors_into(q, target, chain, e, tip, frames)
    pos = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
    done = 0
    for _ in range(max_iterations):
        if pos <= stop_mm:
            break
        J = jacobian(q, tip, frames, chain)
        A = np.empty((3, dof))
        for r in range(3):
            for j in range(dof):
                A[r, j] = J[r, j] * scale[j]
        ep = e[:3].copy()
        dq = _damped_pinv(A, damping) @ ep
        _held(q, chain, dq, A)
        dq = _damped_pinv(A, damping) @ ep
        step = 1.0
        improved = False
        new_pos = pos
        for _try in range(12):
            _measure_trial(q, dq, step, scale, trial, target, chain, e, tip, frames)
            new_pos = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
            if new_pos < pos:
                improved = True
                break
            step *= 0.5
        if not improved:
            pose_errors_into(q, target, chain, e, tip, frames)
            break
        done += 1
        q[:] = trial
        pos = new_pos
    return done


LEAST_MOTION_ITERATIONS = 20  # the least-motion finish's cap: it converges linearly, and its last 0.1 % costs most


@njit(cache=True, fastmath=False)
def position_priority(q: Array, target: Array, chain: Array, damping: float, max_iterations: int,
                      stop_mm: float, stop_rad: float) -> int:
    """Move ``q`` (J,) in place: the position within ``stop_mm`` first, then the orientation as close as the
    instrument allows with the position held (task priority: the orientation step in the null space of the
    position's Jacobian), until it is within ``stop_rad`` or no step lowers it; returns the iterations."""
    return _prioritized(q, target, chain, damping, max_iterations, stop_mm, stop_rad, q, False)


@njit(cache=True, fastmath=False)
def least_motion(q: Array, q_ref: Array, target: Array, chain: Array, damping: float, max_iterations: int,
                 stop_mm: float) -> int:
    """Move ``q`` (J,) in place: the position within ``stop_mm`` first, then as close to ``q_ref`` (joints scaled
    by their range) as the instrument allows with the position held: the position goal's least motion from
    where the request started (the null-space step toward ``q_ref``); returns the iterations."""
    return _prioritized(q, target, chain, damping, max_iterations, stop_mm, 0.0, q_ref.copy(), True)


@njit(cache=True, fastmath=False)
def _secondary(q: Array, e: Array, q_ref: Array, scale: Array, motion: bool) -> float:
    """The secondary task's cost: the orientation error (rad), or the range-scaled distance to ``q_ref``."""
    if not motion:
        return math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
    total = 0.0
    for j in range(q.shape[0]):
        total += ((q[j] - q_ref[j]) / scale[j]) ** 2
    return math.sqrt(total)


@njit(cache=True, fastmath=False)
def _prioritized(q: Array, target: Array, chain: Array, damping: float, max_iterations: int, stop_mm: float,
                 stop_secondary: float, q_ref: Array, motion: bool) -> int:
    """Task priority: the position within ``stop_mm`` first, then the secondary task (:func:`_secondary`) in the
    null space of the position's Jacobian, once the position is within half the tolerance (until then, the
    position alone). A step is kept when it lowers the position's excess over half the tolerance, or keeps it
    at zero and lowers the secondary cost; it stops when that cost is within
    ``stop_secondary``, no step lowers it, or after ``max_iterations``."""
    dof = q.shape[0]
    e, tip, frames, trial, scale = _work(q, chain)
    hold = 0.5 * stop_mm
    pose_errors_into(q, target, chain, e, tip, frames)
    excess = max(math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) - hold, 0.0)
    cost = _secondary(q, e, q_ref, scale, motion)
    done = 0
    for _ in range(max_iterations):
        if excess == 0.0 and cost <= stop_secondary:
            break
        J = jacobian(q, tip, frames, chain)
        Ap = np.empty((3, dof))
        if motion:  # the secondary residual is the scaled distance to q_ref, its Jacobian the identity
            A2 = np.eye(dof)
            r2 = (q_ref - q) / scale
        else:
            A2 = np.empty((3, dof))
            r2 = e[3:].copy()
        for r in range(3):
            for j in range(dof):
                Ap[r, j] = J[r, j] * scale[j]
                if not motion:
                    A2[r, j] = J[3 + r, j] * scale[j]
        ep = e[:3].copy()
        for _pass in range(2):  # the second pass holds the joints the first would push past a limit
            Pp = _damped_pinv(Ap, damping)
            dq = Pp @ ep
            if excess == 0.0:  # the position held: the secondary task in its null space (else the position alone)
                N = np.eye(dof) - Pp @ Ap
                dq = dq + N @ (_damped_pinv(A2 @ N, damping) @ (r2 - A2 @ dq))
            if _pass == 0:
                _held(q, chain, dq, Ap)
                _held(q, chain, dq, A2)
        step = 1.0
        improved = False
        new_excess, new_cost = excess, cost
        for _try in range(12):
            _measure_trial(q, dq, step, scale, trial, target, chain, e, tip, frames)
            new_excess = max(math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) - hold, 0.0)
            new_cost = _secondary(trial, e, q_ref, scale, motion)
            if new_excess < excess or (new_excess == 0.0 and excess == 0.0 and new_cost < cost * (1.0 - 1e-12)):
                improved = True
                break
            step *= 0.5
        if not improved:
            pose_errors_into(q, target, chain, e, tip, frames)
            break
        done += 1
        q[:] = trial
        excess, cost = new_excess, new_cost
    return done
