"""The compiled kernels: the kinematics, the observation, one policy step and the polish, in numba.

They take numbers and arrays only and import nothing above :mod:`service.core.kinematics`: the solvers
(:mod:`service.solvers.fused`, :mod:`service.solvers.polish`) and the formulation's descent features
(:func:`service.core.formulation.descent_features`) drive them. The arithmetic is the plain numpy path's,
in the same order: matrix products accumulate with fused multiply-adds in index order, as numpy's ``@``
does, and both paths take ``atan2``, ``log10``, ``hypot`` and ``pow`` from the C library
(:mod:`service.core.libm`), so the fused loop equals the plain one bit for bit
(``tests/test_policy_solver.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from service.core.kinematics import Array, Instrument

F32 = np.ndarray  # float32 buffers shared with onnxruntime

# layout of the per-solve float64 state vector
S_COUNT, S_BEST_RHO, S_BEST_INDEX, S_POS, S_ROT, S_REACHED, S_BEST_POS, S_BEST_ROT, S_SIGMA = range(9)


def chain_constants(instrument: Instrument) -> dict[str, Array]:
    """The description as flat arrays for the kernels (the same numbers :class:`Instrument` uses)."""
    c = instrument._chain
    return {
        "constant": np.ascontiguousarray(c.constant), "theta": c.theta.copy(), "d": c.d.copy(),
        "two_r": c.two_r.copy(), "theta_off": c.theta_off.copy(),
        "prismatic": c.prismatic.astype(np.float64), "tool_length": np.array([instrument.description.tool_length]),
        "lower": instrument.lower.copy(), "upper": instrument.upper.copy(),
    }


@intrinsic
def _fma_intrinsic(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``a·b + c`` rounded once (LLVM's fma): how numpy's BLAS accumulates a small matrix product."""
    signature = types.float64(types.float64, types.float64, types.float64)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        d = ir.DoubleType()
        return builder.call(builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d])), args)

    return signature, codegen


_fma: Any = _fma_intrinsic


@njit(cache=True, fastmath=False)
def _matmul(a: Array, b: Array, out: Array) -> None:
    """``out = a @ b`` for small matrices, as numpy's ``@`` computes it: fused multiply-adds in index order."""
    for r in range(a.shape[0]):
        for col in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s = _fma(a[r, k], b[k, col], s)
            out[r, col] = s


@njit(cache=True, fastmath=False)
def _tip(q: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array, prismatic: Array,
         tool_length: float, out: Array, frames: Array) -> None:
    """Tip pose into ``out`` (4, 4); the frame before each joint part into ``frames`` (J, 4, 4)."""
    cur = np.eye(4)
    tmp = np.empty((4, 4))
    part = np.zeros((4, 4))
    for j in range(q.shape[0]):
        _matmul(cur, constant[j], tmp)  # the frame before the joint part
        frames[j] = tmp
        is_p = prismatic[j] > 0.5
        q_rot = 0.0 if is_p else q[j]
        phi = theta[j] + q_rot + theta_off[j]
        half = theta[j] + 0.5 * q[j]
        cp, sp = math.cos(phi), math.sin(phi)
        part[0, 0] = cp
        part[0, 1] = -sp
        part[1, 0] = sp
        part[1, 1] = cp
        part[2, 2] = 1.0
        part[0, 3] = two_r[j] * math.cos(half)
        part[1, 3] = two_r[j] * math.sin(half)
        part[2, 3] = d[j] + (q[j] if is_p else 0.0)
        part[3, 3] = 1.0
        _matmul(tmp, part, cur)
    # tip = cur @ Tz(tool)
    for r in range(4):
        for col in range(4):
            out[r, col] = cur[r, col]
        out[r, 3] = cur[r, 2] * tool_length + cur[r, 3]


@njit(cache=True, fastmath=False)
def _pose_error(tip: Array, target: Array, e: Array) -> None:
    """``e`` (6,) = position error mm, rotation vector rad of ``R_t·R_tipᵀ`` (as service.kinematics)."""
    for i in range(3):
        e[i] = target[i, 3] - tip[i, 3]
    R = np.empty((3, 3))
    _matmul(target[:3, :3], tip[:3, :3].T, R)
    m00, m01, m02 = R[0, 0], R[0, 1], R[0, 2]
    m10, m11, m12 = R[1, 0], R[1, 1], R[1, 2]
    m20, m21, m22 = R[2, 0], R[2, 1], R[2, 2]
    K = np.empty((4, 4))
    K[0, 0], K[0, 1], K[0, 2], K[0, 3] = 1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12
    K[1, 0], K[1, 1], K[1, 2], K[1, 3] = m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20
    K[2, 0], K[2, 1], K[2, 2], K[2, 3] = m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01
    K[3, 0], K[3, 1], K[3, 2], K[3, 3] = m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22
    pick = 0
    for i in range(1, 4):
        if K[i, i] > K[pick, pick]:
            pick = i
    qv = K[pick].copy()
    norm = math.sqrt(qv[0] * qv[0] + qv[1] * qv[1] + qv[2] * qv[2] + qv[3] * qv[3])
    for i in range(4):
        qv[i] = qv[i] / norm
    if qv[3] < 0.0:
        for i in range(4):
            qv[i] = -qv[i]
    sin_half = math.sqrt(qv[0] * qv[0] + qv[1] * qv[1] + qv[2] * qv[2])
    angle = 2.0 * math.atan2(sin_half, qv[3])
    scale = angle / max(sin_half, 1e-300) if sin_half > 1e-12 else 2.0
    for i in range(3):
        e[3 + i] = qv[i] * scale


@njit(cache=True, fastmath=False)
def _observe(q: Array, e: Array, pos_mm: float, rot_deg: float, on_goal: bool, tol_p: float, tol_r: float,
             lower: Array, upper: Array, desc: Array, obs: F32) -> None:
    """The observation (service.formulation) into ``obs``: ``paper`` (1, 13), ``scaled`` (1, 16) or
    ``descent`` (1, 22, its last six from ``desc``, :func:`_descent`), float32."""
    if obs.shape[1] == 13:  # paper: q, position error, its norm, rotation vector, on goal
        for j in range(5):
            obs[0, j] = q[j]
        for i in range(3):
            obs[0, 5 + i] = e[i]
            obs[0, 9 + i] = e[3 + i]
        obs[0, 8] = pos_mm
        obs[0, 12] = 1.0 if on_goal else 0.0
        return
    floor = 1e-9
    for j in range(5):
        obs[0, j] = 2.0 * (q[j] - lower[j]) / (upper[j] - lower[j]) - 1.0
    pn = max(pos_mm, floor)
    rn = max(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]), floor)
    for i in range(3):
        obs[0, 5 + i] = e[i] / pn
        obs[0, 9 + i] = e[3 + i] / rn
    obs[0, 8] = math.log10(pn) / 3.0
    obs[0, 12] = math.log10(max(rot_deg, floor)) / 3.0
    obs[0, 13] = 1.0 if on_goal else 0.0
    obs[0, 14] = math.log10(tol_p) / 3.0
    obs[0, 15] = math.log10(tol_r) / 3.0
    if obs.shape[1] == 22:
        for i in range(6):
            obs[0, 16 + i] = desc[i]


@njit(cache=True, fastmath=False)
def _descent(q: Array, e: Array, J: Array, lower: Array, upper: Array, eps: Array, s_p: float, s_r: float,
             norm: float, out: Array) -> None:
    """The ``descent`` observation's six floats into ``out[:6]``, the cancellation σ into ``out[6]``
    (see :mod:`service.formulation`).

    ``ρ^k = x^k + y^k`` with ``x = ‖e_p‖/s_p``, ``y = ‖e_r‖/s_r`` (degrees); with ``e`` linearized as
    ``-J·Δq``, ``-∇(ρ^k) = k·x^(k-1)/s_p·J_pᵀu_p + k·y^(k-1)/s_r·J_ωᵀu_r``; times the step sizes
    (action space), a joint at a limit that it would push out held at 0; its direction, then
    ``log10(‖·‖ / (k·ρ^k)) / 3``, the relative fall of ρ per unit action; ``σ = ‖g‖ / (‖g_p‖ + ‖g_r‖)``
    of the position and orientation parts before the sum (and before the limits hold a joint).
    """
    floor = 1e-9
    pn = max(math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), floor)
    rn = max(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]), floor)
    x = pn / s_p
    y = math.degrees(rn) / s_r
    cx = norm * math.pow(x, norm - 1.0) / (s_p * pn)
    cy = norm * math.pow(y, norm - 1.0) * math.degrees(1.0) / (s_r * rn)
    total = 0.0
    part_p = 0.0
    part_r = 0.0
    dof = q.shape[0]
    for j in range(dof):
        gp = J[0, j] * e[0] + J[1, j] * e[1] + J[2, j] * e[2]
        gr = J[3, j] * e[3] + J[4, j] * e[4] + J[5, j] * e[5]
        part_p += (cx * gp * eps[j]) * (cx * gp * eps[j])
        part_r += (cy * gr * eps[j]) * (cy * gr * eps[j])
        g = (cx * gp + cy * gr) * eps[j]
        if (q[j] <= lower[j] and g < 0.0) or (q[j] >= upper[j] and g > 0.0):
            g = 0.0
        out[j] = g
        total += g * g
    size = math.sqrt(total)
    for j in range(dof):
        out[j] = out[j] / size if size > 0.0 else 0.0
    f = math.pow(x, norm) + math.pow(y, norm)
    out[dof] = math.log10(max(size / (norm * f), floor)) / 3.0
    parts = math.sqrt(part_p) + math.sqrt(part_r)
    out[dof + 1] = min(size / parts, 1.0) if parts > 0.0 else 1.0


@njit(cache=True, fastmath=False)
def _descent_batch(Q: Array, E: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array,
                   prismatic: Array, tool_length: float, lower: Array, upper: Array, eps: Array, s_p: Array,
                   s_r: Array, norm: float) -> Array:
    """:func:`_descent` of each row ``(N, 5)`` with its pose error ``(N, 6)``: ``(N, 6)``."""
    n, dof = Q.shape
    out = np.empty((n, dof + 2))
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    for r in range(n):
        q = Q[r].copy()
        _tip(q, constant, theta, d, two_r, theta_off, prismatic, tool_length, tip, frames)
        J = _jacobian(q, tip, frames, two_r, prismatic, theta)
        _descent(q, E[r], J, lower, upper, eps, s_p[r], s_r[r], norm, out[r])
    return out


@njit(cache=True, fastmath=False)
def _measure(q: Array, target: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array,
             prismatic: Array, tool_length: float, e: Array, tip: Array, frames: Array) -> tuple[float, float]:
    _tip(q, constant, theta, d, two_r, theta_off, prismatic, tool_length, tip, frames)
    _pose_error(tip, target, e)
    pos = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    rot = math.degrees(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]))
    return pos, rot


@njit(cache=True, fastmath=False)
def _descent_of(q: Array, e: Array, tip: Array, frames: Array, two_r: Array, prismatic: Array, theta: Array,
                lower: Array, upper: Array, eps: Array, tols: Array, norm: float, obs: F32, state: Array) -> Array:
    """:func:`_descent` at ``q`` (the frames of its measure) for a ``descent`` observation, else zeros and
    σ = 1; σ is kept in the state for the next step's scale."""
    dof = q.shape[0]
    desc = np.zeros(dof + 2)
    desc[dof + 1] = 1.0
    if obs.shape[1] == 22:
        _descent(q, e, _jacobian(q, tip, frames, two_r, prismatic, theta), lower, upper, eps, tols[6], tols[7],
                 norm, desc)
    state[S_SIGMA] = desc[dof + 1]
    return desc


@njit(cache=True, fastmath=False)
def _relative(pos: float, rot: float, tols: Array, norm: float) -> float:
    """:func:`service.formulation.relative_error` of one configuration, the same operations."""
    x, y = pos / tols[4], rot / tols[5]
    if norm == 2.0:
        return math.hypot(x, y)
    return math.pow(math.pow(x, norm) + math.pow(y, norm), 1.0 / norm)


@njit(cache=True, fastmath=False)
def _start(q: Array, target: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array,
           prismatic: Array, tool_length: float, lower: Array, upper: Array, eps: Array, tols: Array, norm: float,
           e: Array, obs: F32, state: Array) -> None:
    """Measure the start, write the first observation, reset the state."""
    tip = np.empty((4, 4))
    frames = np.empty((q.shape[0], 4, 4))
    pos, rot = _measure(q, target, constant, theta, d, two_r, theta_off, prismatic, tool_length, e, tip, frames)
    desc = _descent_of(q, e, tip, frames, two_r, prismatic, theta, lower, upper, eps, tols, norm, obs, state)
    # the observation's on-goal flag is against the tolerance the policy is shown (service.solver)
    _observe(q, e, pos, rot, pos <= tols[2] and rot <= tols[3], tols[2], tols[3], lower, upper, desc, obs)
    state[S_COUNT] = 0.0
    state[S_BEST_RHO] = _relative(pos, rot, tols, norm)
    state[S_BEST_INDEX] = 0.0
    state[S_POS], state[S_ROT] = pos, rot
    state[S_REACHED] = 0.0
    state[S_BEST_POS], state[S_BEST_ROT] = pos, rot


@njit(cache=True, fastmath=False)
def _advance(k: int, q: Array, action: F32, target: Array, constant: Array, theta: Array, d: Array,
             two_r: Array, theta_off: Array, prismatic: Array, tool_length: float, lower: Array, upper: Array,
             eps: Array, params: Array, tols: Array, e: Array, obs: F32, path: Array, state: Array) -> bool:
    """One policy step ``k`` from the action; returns True when reached (on goal ``on_goal_num`` times).

    params: step_scale_position_mm, step_scale_orientation_deg, adaptive (0/1), gain (0/1), gain_min,
    on_goal_num, best_effort_norm, cancellation_scale (0: none). tols: reach tolerance mm, deg;
    observed tolerance mm, deg; the relative error's scales mm, deg, at the reach tolerance (the
    best-effort pick), then at the observed one (the ``descent`` observation and its σ).
    """
    dof = q.shape[0]
    scale = 1.0
    if params[2] > 0.5:
        ratio = max(state[S_POS] / params[0], state[S_ROT] / params[1])
        scale = min(ratio, 1.0)
    if params[7] > 0.0:  # cancellation_scale: the step shrinks where the two errors pull apart
        scale = scale * min(state[S_SIGMA] / params[7], 1.0)
    a = np.empty(action.shape[1])
    for i in range(action.shape[1]):
        v = float(action[0, i])
        if not math.isfinite(v):
            v = 0.0
        a[i] = min(max(v, -1.0), 1.0)
    if params[3] > 0.5:
        scale = scale * params[4] ** (0.5 * (1.0 - a[dof]))
    for j in range(dof):
        qj = q[j] + a[j] * eps[j] * scale
        q[j] = min(max(qj, lower[j]), upper[j])
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    pos, rot = _measure(q, target, constant, theta, d, two_r, theta_off, prismatic, tool_length, e, tip, frames)
    state[S_POS], state[S_ROT] = pos, rot
    for j in range(dof):
        path[k, j] = q[j]
    on_goal = pos <= tols[0] and rot <= tols[1]
    state[S_COUNT] = state[S_COUNT] + 1.0 if on_goal else 0.0
    rho = _relative(pos, rot, tols, params[6])
    if rho < state[S_BEST_RHO] or state[S_COUNT] >= params[5]:
        state[S_BEST_RHO] = rho
        state[S_BEST_INDEX] = k
        state[S_BEST_POS], state[S_BEST_ROT] = pos, rot
    if state[S_COUNT] >= params[5]:
        state[S_REACHED] = 1.0
        return True
    desc = _descent_of(q, e, tip, frames, two_r, prismatic, theta, lower, upper, eps, tols, params[6], obs, state)
    _observe(q, e, pos, rot, pos <= tols[2] and rot <= tols[3], tols[2], tols[3], lower, upper, desc, obs)
    return False


@njit(cache=True, fastmath=False)
def _polish(q: Array, target: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array,
            prismatic: Array, tool_length: float, lower: Array, upper: Array, weight: float, norm: float,
            damping: float, max_iterations: int, stop_mm: float, stop_rad: float) -> int:
    """Bounded damped Gauss-Newton on ``x^k + y^k`` from ``q`` (in place); returns iterations.

    ``x = ‖e_p‖`` (mm), ``y = weight·‖e_r‖`` (``weight`` mm per rad), ``k = norm``. Each iteration is a
    Gauss-Newton step ``Δq = (JᵀWJ + λ²I)⁻¹JᵀWe`` with row weights that make ``eᵀWe = x^k + y^k`` at the
    current error (iteratively reweighted least squares; plain weighted least squares at ``k = 2``).
    A joint at a limit that the step would push further out is held there (an active bound), the
    step is clamped to the limits and halved up to eleven times until it lowers the cost (a best effort
    against the limits can need that many); when none does, it ends. So the cost never rises, and a
    best effort against the limits converges to the bounded optimum as a reach does to ~1e-9 mm.
    """
    dof = q.shape[0]
    e = np.empty(6)
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    trial = q.copy()
    _measure(q, target, constant, theta, d, two_r, theta_off, prismatic, tool_length, e, tip, frames)
    cost = _k_cost(e, weight, norm)
    done = 0
    for _ in range(max_iterations):
        pos = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        rot = math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
        if pos <= stop_mm and rot <= stop_rad:
            break
        J = _jacobian(q, tip, frames, two_r, prismatic, theta)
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
            if (q[i] <= lower[i] and b[i] < 0.0) or (q[i] >= upper[i] and b[i] > 0.0):
                for k in range(dof):
                    A[i, k] = 0.0
                    A[k, i] = 0.0
                A[i, i] = 1.0
                b[i] = 0.0
        dq = np.linalg.solve(A, b)
        scale = 1.0
        improved = False
        new_cost = cost
        for _try in range(12):
            for j in range(dof):
                trial[j] = min(max(q[j] + scale * dq[j], lower[j]), upper[j])
            _measure(trial, target, constant, theta, d, two_r, theta_off, prismatic, tool_length, e, tip, frames)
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
    """``x^k + y^k``, ``x = ‖e_p‖``, ``y = weight·‖e_r‖``: what :func:`_polish` lowers."""
    x2 = e[0] ** 2 + e[1] ** 2 + e[2] ** 2
    y2 = weight * weight * (e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
    if norm == 2.0:
        return x2 + y2
    return math.pow(x2, 0.5 * norm) + math.pow(y2, 0.5 * norm)


@njit(cache=True, fastmath=False)
def _jacobian(q: Array, tip: Array, frames: Array, two_r: Array, prismatic: Array, theta: Array) -> Array:
    """Geometric Jacobian (6, J) from the frames of :func:`_tip` (as Instrument.fk_and_jacobian)."""
    dof = q.shape[0]
    J = np.zeros((6, dof))
    for j in range(dof):
        z = frames[j, :3, 2]
        o = frames[j, :3, 3]
        if prismatic[j] > 0.5:
            for i in range(3):
                J[i, j] = z[i]
            continue
        lever = np.empty(3)
        if two_r[j] > 0.0:
            half = theta[j] + 0.5 * q[j]
            tx, ty = two_r[j] * math.cos(half), two_r[j] * math.sin(half)
            for i in range(3):
                centre = o[i] + frames[j, i, 0] * tx + frames[j, i, 1] * ty
                lever[i] = 0.5 * ((tip[i, 3] - o[i]) + (tip[i, 3] - centre))
        else:
            for i in range(3):
                lever[i] = tip[i, 3] - o[i]
        J[0, j] = z[1] * lever[2] - z[2] * lever[1]
        J[1, j] = z[2] * lever[0] - z[0] * lever[2]
        J[2, j] = z[0] * lever[1] - z[1] * lever[0]
        for i in range(3):
            J[3 + i, j] = z[i]
    return J


@njit(cache=True, fastmath=False)
def _errors_of(q: Array, target: Array, constant: Array, theta: Array, d: Array, two_r: Array, theta_off: Array,
               prismatic: Array, tool_length: float) -> tuple[float, float]:
    e = np.empty(6)
    return _measure(q, target, constant, theta, d, two_r, theta_off, prismatic, tool_length, e, np.empty((4, 4)),
                    np.empty((q.shape[0], 4, 4)))


