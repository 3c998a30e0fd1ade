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
from numpy.typing import NDArray

from service.core.kernels.kinematics import fk_frames, jacobian, pose_errors_into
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
def _pushed_out(q: Array, chain: Array, direction: Array, j: int) -> bool:
    """Whether joint ``j`` is at a limit that ``direction`` would push further out."""
    return (q[j] <= chain[C_LOWER, j] and direction[j] < 0.0) or (q[j] >= chain[C_UPPER, j] and direction[j] > 0.0)


@njit(cache=True, fastmath=False)
def _held(q: Array, chain: Array, direction: Array, columns: Array) -> bool:
    """Zero the columns of joints at a limit that ``direction`` would push further out; whether there was one."""
    any_held = False
    for j in range(q.shape[0]):
        if _pushed_out(q, chain, direction, j):
            any_held = True
            for r in range(columns.shape[0]):
                columns[r, j] = 0.0
    return any_held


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
    return _least_motion_steps(q, target, chain, 3, damping, max_iterations, stop_mm, 1.0, 1.0, 12)[0]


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


PREFER_ITERATIONS = 40  # the preference's cap: each iteration a Newton step on the goal's manifold and its return
NEWTON_STEP_MAX = 0.1  # the largest move of one Newton step, a share of a joint's range (the line search halves it)
NEWTON_STEP_CONVERGED = 1e-9  # a Newton step below this (a share of the range): the least cost on the goal reached
_CORRECTIONS = 4  # Gauss-Newton steps that bring a trial back within the held tolerance


@njit(cache=True, fastmath=False)
def _goal_ratio(e: Array, rows: int, stop_mm: float, stop_rad: float) -> float:
    """How far the goal's residual is, in tolerances: the position's (``rows`` 3), or the larger of the position's
    and the orientation's (``rows`` 6, a pose)."""
    ratio = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2) / stop_mm
    if rows == 6:
        ratio = max(ratio, math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2) / stop_rad)
    return ratio


@njit(cache=True, fastmath=False)
def _goal_rows(J: Array, e: Array, rows: int, scale: Array, stop_mm: float, stop_rad: float,
               A: Array, r: Array) -> None:
    """The goal's Jacobian in range-scaled joints into ``A`` (rows, J) and its residual into ``r``, the orientation's
    rows weighed by ``stop_mm / stop_rad`` (a tolerance of each the same size)."""
    for i in range(rows):
        w = 1.0 if i < 3 else stop_mm / stop_rad
        r[i] = e[i] * w
        for j in range(scale.shape[0]):
            A[i, j] = J[i, j] * scale[j] * w


@njit(cache=True, fastmath=False)
def _preference_cost(q: Array, q_ref: Array, weights: Array, soft: Array) -> float:
    """``Σ (wⱼ·(qⱼ − refⱼ))²`` and the margin's ``Σ (sⱼ·eⱼ)²``: the cost :func:`prefer` lowers (``soft`` (3, J):
    each joint's soft bounds and weight; ``eⱼ`` how far ``qⱼ`` is past them)."""
    total = 0.0
    for j in range(q.shape[0]):
        total += (weights[j] * (q[j] - q_ref[j])) ** 2
        past = max(soft[0, j] - q[j], 0.0) + max(q[j] - soft[1, j], 0.0)
        total += (soft[2, j] * past) ** 2
    return total


@njit(cache=True, fastmath=False)
def _cost_rows(q: Array, q_ref: Array, weights: Array, soft: Array, scale: Array, A2: Array, r2: Array) -> None:
    """The cost's Gauss-Newton rows at ``q`` in range-scaled joints, one per joint: its preference's term and, past a
    soft bound, the margin's, merged into one quadratic (weight ``√(w² + s²)``, their weighted reference)."""
    for j in range(q.shape[0]):
        w, ref = weights[j], q_ref[j]
        bound = soft[0, j] if q[j] < soft[0, j] else soft[1, j] if q[j] > soft[1, j] else math.nan
        if not math.isnan(bound):
            s2 = soft[2, j] ** 2
            ref = (w * w * ref + s2 * bound) / (w * w + s2)
            w = math.sqrt(w * w + s2)
        A2[j, j] = w * scale[j]
        r2[j] = w * (ref - q[j])


@njit(cache=True, fastmath=False)
def _returned(trial: Array, target: Array, chain: Array, rows: int, scale: Array, stop_mm: float, stop_rad: float,
              hold: float, damping: float, e: Array, tip: Array, frames: Array) -> bool:
    """Bring ``trial``, its pose error already in ``e``, back within ``hold`` tolerances of the goal, in place (a
    few damped Gauss-Newton steps, the least scaled motion each, clamped to the limits); whether it got there."""
    dof = trial.shape[0]
    A = np.empty((rows, dof))
    r = np.empty(rows)
    for _ in range(_CORRECTIONS):
        if _goal_ratio(e, rows, stop_mm, stop_rad) <= hold:
            return True
        J = jacobian(trial, tip, frames, chain)
        _goal_rows(J, e, rows, scale, stop_mm, stop_rad, A, r)
        _measure_trial(trial, _damped_pinv(A, damping) @ r, 1.0, scale, trial, target, chain, e, tip, frames)
    return _goal_ratio(e, rows, stop_mm, stop_rad) <= hold


@njit(cache=True, fastmath=False)
def _fixed_at_limits(q: Array, chain: Array, dx: Array, fixed: NDArray[np.bool_]) -> bool:
    """Mark in ``fixed`` the joints at a limit that ``dx`` would push further out; whether any was newly marked."""
    more = False
    for j in range(q.shape[0]):
        if not fixed[j] and _pushed_out(q, chain, dx, j):
            fixed[j] = True
            more = True
    return more


@njit(cache=True, fastmath=False)
def _newton_step(q: Array, target: Array, chain: Array, rows: int, scale: Array, stop_mm: float, stop_rad: float,
                 A: Array, r: Array, A2: Array, r2: Array, fixed: NDArray[np.bool_], e: Array, tip: Array,
                 frames: Array) -> Array:
    """The Newton step (range-scaled joints) of the preference's cost on the goal's manifold: the least-norm step
    back to the goal (``A⁺r``) plus the reduced Newton step of the Lagrangian in the goal's null space, whose
    Hessian is the cost's (``A2ᵀA2``) and the goal's curvature weighed by its multipliers (``A``'s change along
    each joint, by differences). ``A``, ``r``: the goal's rows at ``q`` (:func:`_goal_rows`); ``A2``, ``r2``: the
    cost's (:func:`_cost_rows`); the joints ``fixed`` do not move. Near a singularity the multipliers are large and
    that curvature is what sets the least cost: without it each step of the cost's Gauss-Newton reaches little, and
    a finish that stops at its cap answers wherever it got to (on a 1 kHz stream, a joint moved 7.4 times the
    path's own step). Overwrites ``tip`` and ``frames``; zeros where the step cannot be made."""
    dof = q.shape[0]
    Af = A.copy()
    for j in range(dof):
        if fixed[j]:
            for i in range(rows):
                Af[i, j] = 0.0
    gf = np.zeros(dof)  # the cost's gradient, ½‖A2·x − r2‖² at x = 0
    H = np.zeros((dof, dof))
    for j in range(dof):
        if not fixed[j]:
            gf[j] = -A2[j, j] * r2[j]
            H[j, j] = A2[j, j] * A2[j, j]
    G = Af @ Af.T
    for i in range(rows):
        G[i, i] += 1e-12
    nu = np.linalg.solve(G, Af @ gf)  # the goal's multipliers: Afᵀ·ν ≈ ∇cost
    base = Af.T @ nu
    qp = q.copy()
    Ap = np.empty((rows, dof))
    rp = np.empty(rows)
    eps = 1e-6
    for j in range(dof):
        if fixed[j]:
            continue
        qp[j] = q[j] + eps * scale[j]
        fk_frames(qp, chain, tip, frames)  # the frames the Jacobian needs (the residual ``rp`` is not used)
        _goal_rows(jacobian(qp, tip, frames, chain), e, rows, scale, stop_mm, stop_rad, Ap, rp)
        qp[j] = q[j]
        for k in range(dof):
            if fixed[k]:
                continue
            moved = 0.0
            for i in range(rows):
                moved += Ap[i, k] * nu[i]
            H[k, j] -= (moved - base[k]) / eps
    H = 0.5 * (H + H.T)
    for j in range(dof):
        if fixed[j]:
            H[j, j] = 1.0
    M = np.zeros((dof, dof))  # Afᵀ beside zero columns: the last dof − rows columns of its Householder Q span
    M[:, :rows] = Af.T        # what Af's rows do not, the goal's null space (a QR: a quarter of an SVD's time)
    Qm, _ = np.linalg.qr(M)
    Z = np.ascontiguousarray(Qm[:, rows:])
    restore = _damped_pinv(Af, 1e-4) @ r
    Hr = Z.T @ H @ Z
    ev = np.linalg.eigvalsh(Hr)
    floor = 1e-4 * max(1.0, ev[-1])
    if ev[0] < floor:
        for i in range(Hr.shape[0]):
            Hr[i, i] += floor - ev[0]
    dx = restore - Z @ np.linalg.solve(Hr, Z.T @ (gf + H @ restore))
    largest = 0.0
    for j in range(dof):
        if fixed[j]:
            dx[j] = 0.0
        largest = max(largest, abs(dx[j]))
    if not math.isfinite(largest):
        return np.zeros(dof)
    if largest > NEWTON_STEP_MAX:
        dx *= NEWTON_STEP_MAX / largest
    return dx


@njit(cache=True, fastmath=False)
def _kept_trial(q: Array, dq: Array, cost: float, q_ref: Array, weights: Array, soft: Array, target: Array,
                chain: Array, rows: int, scale: Array, stop_mm: float, stop_rad: float, hold: float, damping: float,
                trial: Array, e: Array, tip: Array, frames: Array) -> float:
    """``q + step·dq``, the step halved up to ten times until the trial returned to within ``hold`` tolerances of
    the goal (:func:`_returned`) costs less than ``cost``: that cost, the trial in ``trial``; else ``-1``."""
    step = 1.0
    for _try in range(10):
        _measure_trial(q, dq, step, scale, trial, target, chain, e, tip, frames)
        if _returned(trial, target, chain, rows, scale, stop_mm, stop_rad, hold, damping, e, tip, frames):
            new_cost = _preference_cost(trial, q_ref, weights, soft)
            if new_cost < cost:
                return new_cost
        step *= 0.5
    return -1.0


@njit(cache=True, fastmath=False)
def prefer(q: Array, q_ref: Array, weights: Array, soft: Array, target: Array, chain: Array, rows: int,
           damping: float, max_iterations: int, stop_mm: float, stop_rad: float) -> int:
    """Move a reached ``q`` (J,) in place to the configuration the preference asks for among those that meet the
    goal: the least ``Σ (wⱼ·(qⱼ − refⱼ))²`` (:func:`_preference_cost`; nearest: ``ref`` the start, ``w`` one over
    each joint's range; smooth: ``ref`` straight, ``w`` one per bend), plus the limit margin's ``Σ (sⱼ·eⱼ)²``
    (``soft`` (3, J): rows of lower and upper soft bounds and weights, ``eⱼ`` how far past them;
    :func:`service.core.goals.limit_margin`), with the goal held (``rows`` 3: the position within ``stop_mm``; 6:
    the pose, the orientation within ``stop_rad`` too), the joints inside their limits.

    Each iteration takes the Newton step of the cost on the goal's manifold (:func:`_newton_step`: the goal's
    curvature included, a joint at a limit that it would push out held), returns the trial to within half the
    tolerance (or as close as ``q`` began, when that is farther) with a few Gauss-Newton steps of the goal, and
    keeps it when the cost is lower, halving the step otherwise. It stops when the Newton step is below
    :data:`NEWTON_STEP_CONVERGED` (the least cost on the goal itself reached: the tolerance's slack is not spent
    on lowering it, so that answers of a stream stay on one manifold), when no step lowers the cost by a part in
    10⁶, or after ``max_iterations``. Returns the iterations kept (0: ``q`` unchanged)."""
    dof = q.shape[0]
    e, tip, frames, trial, scale = _work(q, chain)
    pose_errors_into(q, target, chain, e, tip, frames)
    hold = max(0.5, _goal_ratio(e, rows, stop_mm, stop_rad))
    cost = _preference_cost(q, q_ref, weights, soft)
    A = np.empty((rows, dof))
    r = np.empty(rows)
    A2 = np.zeros((dof, dof))
    r2 = np.empty(dof)
    fixed = np.zeros(dof, dtype=np.bool_)
    done = 0
    for _ in range(max_iterations):
        if cost == 0.0:
            break
        pose_errors_into(q, target, chain, e, tip, frames)
        J = jacobian(q, tip, frames, chain)
        _goal_rows(J, e, rows, scale, stop_mm, stop_rad, A, r)
        _cost_rows(q, q_ref, weights, soft, scale, A2, r2)
        fixed[:] = False
        dq = _newton_step(q, target, chain, rows, scale, stop_mm, stop_rad, A, r, A2, r2, fixed, e, tip, frames)
        if _fixed_at_limits(q, chain, dq, fixed):
            dq = _newton_step(q, target, chain, rows, scale, stop_mm, stop_rad, A, r, A2, r2, fixed, e, tip, frames)
        largest = 0.0
        for j in range(dof):
            largest = max(largest, abs(dq[j]))
        if largest < NEWTON_STEP_CONVERGED:
            break
        new_cost = _kept_trial(q, dq, cost, q_ref, weights, soft, target, chain, rows, scale, stop_mm, stop_rad,
                               hold, damping, trial, e, tip, frames)
        if new_cost < 0.0:
            break
        q[:] = trial
        done += 1
        if cost - new_cost <= 1e-6 * cost:
            break
        cost = new_cost
    return done


@njit(cache=True, fastmath=False)
def approach(q: Array, target: Array, chain: Array, rows: int, damping: float, max_iterations: int, stop_mm: float,
             stop_rad: float, hold: float) -> bool:
    """Move ``q`` (J,) in place to within ``hold`` tolerances of the goal (``rows`` 6: the pose; 3: the position) by
    the least motion's steps (:func:`_least_motion_steps`); whether it got there within ``max_iterations``. From a
    start near the goal this is the least motion to it, to first order, and it moves with the goal: a stream's
    answers follow the target without the jumps of a solver's answer anywhere within the tolerance."""
    return _least_motion_steps(q, target, chain, rows, damping, max_iterations, stop_mm, stop_rad, hold, 8)[1]


@njit(cache=True, fastmath=False)
def _least_motion_steps(q: Array, target: Array, chain: Array, rows: int, damping: float, max_iterations: int,
                        stop_mm: float, stop_rad: float, hold: float, halvings: int) -> tuple[int, bool]:
    """Move ``q`` (J,) in place toward the goal until within ``hold`` tolerances (:func:`_goal_ratio`), each step
    the least range-scaled motion the linearized residual asks for (damped Gauss-Newton, a joint at a limit that
    the step would push further out held, the step halved up to ``halvings`` times until the residual falls);
    returns the iterations kept and whether it got there."""
    dof = q.shape[0]
    e, tip, frames, trial, scale = _work(q, chain)
    pose_errors_into(q, target, chain, e, tip, frames)
    ratio = _goal_ratio(e, rows, stop_mm, stop_rad)
    A = np.empty((rows, dof))
    r = np.empty(rows)
    done = 0
    for _ in range(max_iterations):
        if ratio <= hold:
            break
        J = jacobian(q, tip, frames, chain)
        _goal_rows(J, e, rows, scale, stop_mm, stop_rad, A, r)
        dq = _damped_pinv(A, damping) @ r
        if _held(q, chain, dq, A):  # a joint at a limit the step pushed out: the step again without it
            dq = _damped_pinv(A, damping) @ r
        step = 1.0
        kept = False
        new = ratio
        for _try in range(halvings):
            _measure_trial(q, dq, step, scale, trial, target, chain, e, tip, frames)
            new = _goal_ratio(e, rows, stop_mm, stop_rad)
            if new < ratio:
                kept = True
                break
            step *= 0.5
        if not kept:
            break
        q[:] = trial
        ratio = new
        done += 1
    return done, ratio <= hold
