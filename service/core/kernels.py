"""The compiled kernels: the kinematics, the observation, one policy step and the polish, in numba.

They take numbers and a few arrays and import nothing above :mod:`service.core.kinematics`: the solvers
(:mod:`service.solvers.fused`, :mod:`service.solvers.polish`) and the formulation's descent features
(:func:`service.core.formulation.descent_features`) drive them. The instrument is data: one
:func:`chain_array` per instrument, the number of joints its width (and ``q``'s length); the
formulation is data too: one :func:`service.core.formulation.step_params` array per formulation, one
:func:`service.core.formulation.tolerance_array` per request tolerance, laid out by the index constants
below (the only definition of each layout). One stacked array is also the cheapest way through numba's
dispatcher (about half the per-call cost of the same numbers as separate arguments).

The arithmetic is the plain numpy path's, in the same order: matrix products accumulate with fused
multiply-adds in index order, as numpy's ``@`` does, and both paths take ``atan2``, ``log10``, ``hypot``
and ``pow`` from the C library (:mod:`service.core.libm`), so the fused loop equals the plain one bit for
bit (``tests/test_policy_solver.py``).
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

# Rows of the chain array (chain_array), one column per joint, base to tip. Lengths mm, angles rad.
C_CONSTANT = 0  # rows 0-15: the joint's constant part Rx(α)·Tx(a), entry (r, c) at row C_CONSTANT + 4·r + c
C_THETA = 16  # θ, the fixed part of the joint angle
C_D = 17  # d, the link offset along z
C_TWO_R = 18  # 2·rolling radius (0 for other joints)
C_THETA_OFF = 19  # θ_off of a rolling joint (0 for other joints)
C_PRISMATIC = 20  # 1.0 for the prismatic joint, else 0.0
C_LOWER = 21  # lower joint limit (mm or rad)
C_UPPER = 22  # upper joint limit
C_TOOL = 23  # the tool length along the last z, mm, the same in every column
C_ROWS = 24

# The observation kinds (service.core.formulation's module docstring has their layouts).
OBS_PAPER, OBS_SCALED, OBS_DESCENT = 0, 1, 2

# The step parameters (formulation.step_params): P_STEP + J entries, the formulation's step and observation.
P_SCALE_MM = 0  # step_scale_position_mm
P_SCALE_DEG = 1  # step_scale_orientation_deg
P_ADAPTIVE = 2  # adaptive_step, 1.0 or 0.0
P_GAIN = 3  # gain_action, 1.0 or 0.0
P_GAIN_MIN = 4  # gain_min
P_ON_GOAL_NUM = 5  # on_goal_num
P_NORM = 6  # best_effort_norm k of the relative error
P_CANCELLATION = 7  # cancellation_scale σ₀ (0.0: none)
P_OBSERVATION = 8  # OBS_PAPER, OBS_SCALED or OBS_DESCENT
P_STEP = 9  # P_STEP + j: joint j's largest step (mm or rad), formulation.step_sizes

# The tolerances of one request (formulation.tolerance_array), T_SIZE floats.
T_REACH_MM = 0  # the reach tolerance: when the loop stops and whether the result is reached
T_REACH_DEG = 1
T_SHOWN_MM = 2  # the tolerance shown to the policy (the formulation's own) and its on-goal flag
T_SHOWN_DEG = 3
T_SCALE_MM = 4  # the relative error's scales (formulation.error_scales) at the reach tolerance:
T_SCALE_DEG = 5  # the best-effort pick ranks by them
T_SHOWN_SCALE_MM = 6  # the scales at the shown tolerance: the descent observation and its σ
T_SHOWN_SCALE_DEG = 7
T_SIZE = 8

# The per-solve state vector, S_SIZE floats (written by start and advance).
S_COUNT = 0  # consecutive steps on goal
S_BEST_RHO = 1  # the lowest relative error of the path so far
S_BEST_INDEX = 2  # its step
S_POS = 3  # position error now, mm
S_ROT = 4  # orientation error now, deg
S_REACHED = 5  # 1.0 once reached
S_BEST_POS = 6  # errors of the best step, mm
S_BEST_ROT = 7  # deg
S_SIGMA = 8  # the descent's cancellation σ now (1.0 without a descent observation)
S_START_POS = 9  # errors of the start, mm
S_START_ROT = 10  # deg
S_SIZE = 11


def chain_array(instrument: Instrument) -> Array:
    """The instrument for the kernels: ``(C_ROWS, J)`` float64, rows ``C_*`` (the numbers :class:`Instrument`
    computes with, copied)."""
    c = instrument.chain
    dof = instrument.dof
    out = np.zeros((C_ROWS, dof))
    out[C_CONSTANT:C_CONSTANT + 16] = c.constant.reshape(dof, 16).T
    out[C_THETA], out[C_D], out[C_TWO_R], out[C_THETA_OFF] = c.theta, c.d, c.two_r, c.theta_off
    out[C_PRISMATIC] = c.prismatic.astype(np.float64)
    out[C_LOWER], out[C_UPPER] = instrument.lower, instrument.upper
    out[C_TOOL] = instrument.description.tool_length
    return out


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
def _matmul_constant(a: Array, chain: Array, j: int, out: Array) -> None:
    """``out = a @ C_j`` (4, 4), ``C_j`` joint ``j``'s constant part read from the chain's rows, as :func:`_matmul`."""
    for r in range(4):
        for col in range(4):
            s = 0.0
            for k in range(4):
                s = _fma(a[r, k], chain[C_CONSTANT + 4 * k + col, j], s)
            out[r, col] = s


@njit(cache=True, fastmath=False)
def _tip(q: Array, chain: Array, out: Array, frames: Array) -> None:
    """Tip pose into ``out`` (4, 4); the frame before each joint part into ``frames`` (J, 4, 4)."""
    cur = np.eye(4)
    tmp = np.empty((4, 4))
    part = np.zeros((4, 4))
    for j in range(q.shape[0]):
        _matmul_constant(cur, chain, j, tmp)  # the frame before the joint part
        frames[j] = tmp
        is_p = chain[C_PRISMATIC, j] > 0.5
        theta = chain[C_THETA, j]
        q_rot = 0.0 if is_p else q[j]
        phi = theta + q_rot + chain[C_THETA_OFF, j]
        half = theta + 0.5 * q[j]
        cp, sp = math.cos(phi), math.sin(phi)
        part[0, 0] = cp
        part[0, 1] = -sp
        part[1, 0] = sp
        part[1, 1] = cp
        part[2, 2] = 1.0
        part[0, 3] = chain[C_TWO_R, j] * math.cos(half)
        part[1, 3] = chain[C_TWO_R, j] * math.sin(half)
        part[2, 3] = chain[C_D, j] + (q[j] if is_p else 0.0)
        part[3, 3] = 1.0
        _matmul(tmp, part, cur)
    # tip = cur @ Tz(tool)
    tool_length = chain[C_TOOL, 0]
    for r in range(4):
        for col in range(4):
            out[r, col] = cur[r, col]
        out[r, 3] = cur[r, 2] * tool_length + cur[r, 3]


@njit(cache=True, fastmath=False)
def _pose_error(tip: Array, target: Array, e: Array) -> None:
    """``e`` (6,) = position error mm, rotation vector rad of ``R_t·R_tipᵀ`` (as kinematics.pose_error)."""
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
             chain: Array, kind: int, desc: Array, obs: F32) -> None:
    """The observation of ``kind`` (``OBS_*``, layouts in service.core.formulation) into ``obs`` (1, width)
    float32; ``desc`` (J + 2,) is :func:`_descent`'s, read for ``OBS_DESCENT`` only."""
    dof = q.shape[0]
    if kind == OBS_PAPER:  # q, position error, its norm, rotation vector, on goal
        for j in range(dof):
            obs[0, j] = q[j]
        for i in range(3):
            obs[0, dof + i] = e[i]
            obs[0, dof + 4 + i] = e[3 + i]
        obs[0, dof + 3] = pos_mm
        obs[0, dof + 7] = 1.0 if on_goal else 0.0
        return
    floor = 1e-9
    for j in range(dof):
        lower = chain[C_LOWER, j]
        obs[0, j] = 2.0 * (q[j] - lower) / (chain[C_UPPER, j] - lower) - 1.0
    pn = max(pos_mm, floor)
    rn = max(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]), floor)
    for i in range(3):
        obs[0, dof + i] = e[i] / pn
        obs[0, dof + 4 + i] = e[3 + i] / rn
    obs[0, dof + 3] = math.log10(pn) / 3.0
    obs[0, dof + 7] = math.log10(max(rot_deg, floor)) / 3.0
    obs[0, dof + 8] = 1.0 if on_goal else 0.0
    obs[0, dof + 9] = math.log10(tol_p) / 3.0
    obs[0, dof + 10] = math.log10(tol_r) / 3.0
    if kind == OBS_DESCENT:
        for i in range(dof + 1):
            obs[0, dof + 11 + i] = desc[i]


@njit(cache=True, fastmath=False)
def _descent(q: Array, e: Array, J: Array, chain: Array, params: Array, s_p: float, s_r: float, out: Array) -> None:
    """The ``descent`` observation's J + 1 floats into ``out[:J + 1]``, the cancellation σ into ``out[J + 1]``
    (see :mod:`service.core.formulation`).

    ``ρ^k = x^k + y^k`` with ``x = ‖e_p‖/s_p``, ``y = ‖e_r‖/s_r`` (degrees); with ``e`` linearized as
    ``-J·Δq``, ``-∇(ρ^k) = k·x^(k-1)/s_p·J_pᵀu_p + k·y^(k-1)/s_r·J_ωᵀu_r``; times the step sizes
    (action space), a joint at a limit that it would push out held at 0; its direction, then
    ``log10(‖·‖ / (k·ρ^k)) / 3``, the relative fall of ρ per unit action; ``σ = ‖g‖ / (‖g_p‖ + ‖g_r‖)``
    of the position and orientation parts before the sum (and before the limits hold a joint).
    """
    floor = 1e-9
    norm = params[P_NORM]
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
        eps = params[P_STEP + j]
        gp = J[0, j] * e[0] + J[1, j] * e[1] + J[2, j] * e[2]
        gr = J[3, j] * e[3] + J[4, j] * e[4] + J[5, j] * e[5]
        part_p += (cx * gp * eps) * (cx * gp * eps)
        part_r += (cy * gr * eps) * (cy * gr * eps)
        g = (cx * gp + cy * gr) * eps
        if (q[j] <= chain[C_LOWER, j] and g < 0.0) or (q[j] >= chain[C_UPPER, j] and g > 0.0):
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
def descent_batch(Q: Array, E: Array, chain: Array, params: Array, s_p: Array, s_r: Array) -> Array:
    """:func:`_descent` of each row of ``Q`` ``(N, J)`` with its pose error ``E`` ``(N, 6)`` and the error
    scales ``s_p``, ``s_r`` ``(N,)`` (mm, deg): ``(N, J + 2)``."""
    n, dof = Q.shape
    out = np.empty((n, dof + 2))
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    for r in range(n):
        q = Q[r].copy()
        _tip(q, chain, tip, frames)
        J = _jacobian(q, tip, frames, chain)
        _descent(q, E[r], J, chain, params, s_p[r], s_r[r], out[r])
    return out


@njit(cache=True, fastmath=False)
def _measure(q: Array, target: Array, chain: Array, e: Array, tip: Array, frames: Array) -> tuple[float, float]:
    """Pose error of ``q`` into ``e`` (6,), tip and frames as :func:`_tip`; returns its norms (mm, deg)."""
    _tip(q, chain, tip, frames)
    _pose_error(tip, target, e)
    pos = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    rot = math.degrees(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]))
    return pos, rot


@njit(cache=True, fastmath=False)
def errors_of(q: Array, target: Array, chain: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of ``q`` (J,) against ``target`` (4, 4), compiled
    (the numpy definition: :func:`service.solvers.result.pose_errors`, the same numbers)."""
    return _measure(q, target, chain, np.empty(6), np.empty((4, 4)), np.empty((q.shape[0], 4, 4)))


@njit(cache=True, fastmath=False)
def _descent_of(q: Array, e: Array, tip: Array, frames: Array, chain: Array, params: Array, tols: Array,
                state: Array) -> Array:
    """:func:`_descent` at ``q`` (the frames of its measure) for a ``descent`` observation, else zeros and
    σ = 1; σ is kept in the state for the next step's scale."""
    dof = q.shape[0]
    desc = np.zeros(dof + 2)
    desc[dof + 1] = 1.0
    if params[P_OBSERVATION] == OBS_DESCENT:
        _descent(q, e, _jacobian(q, tip, frames, chain), chain, params, tols[T_SHOWN_SCALE_MM],
                 tols[T_SHOWN_SCALE_DEG], desc)
    state[S_SIGMA] = desc[dof + 1]
    return desc


@njit(cache=True, fastmath=False)
def _relative(pos: float, rot: float, tols: Array, norm: float) -> float:
    """:func:`service.core.formulation.relative_error` of one configuration, the same operations."""
    x, y = pos / tols[T_SCALE_MM], rot / tols[T_SCALE_DEG]
    if norm == 2.0:
        return math.hypot(x, y)
    return math.pow(math.pow(x, norm) + math.pow(y, norm), 1.0 / norm)


@njit(cache=True, fastmath=False)
def _next_observation(q: Array, e: Array, pos: float, rot: float, tip: Array, frames: Array, chain: Array,
                      params: Array, tols: Array, obs: F32, state: Array) -> None:
    """The observation at ``q`` (just measured) into ``obs``, σ into the state."""
    desc = _descent_of(q, e, tip, frames, chain, params, tols, state)
    # the on-goal flag is against the tolerance the policy is shown (service.solvers.policy)
    shown_p, shown_r = tols[T_SHOWN_MM], tols[T_SHOWN_DEG]
    _observe(q, e, pos, rot, pos <= shown_p and rot <= shown_r, shown_p, shown_r, chain,
             int(params[P_OBSERVATION]), desc, obs)


@njit(cache=True, fastmath=False)
def start(q: Array, target: Array, chain: Array, params: Array, tols: Array, e: Array, obs: F32,
          state: Array) -> None:
    """Measure the start ``q`` (J,) against ``target`` (4, 4), write the first observation into ``obs``,
    reset ``state`` (S_SIZE,); ``e`` (6,) is the pose error buffer :func:`advance` goes on with."""
    tip = np.empty((4, 4))
    frames = np.empty((q.shape[0], 4, 4))
    pos, rot = _measure(q, target, chain, e, tip, frames)
    _next_observation(q, e, pos, rot, tip, frames, chain, params, tols, obs, state)
    state[S_COUNT] = 0.0
    state[S_BEST_RHO] = _relative(pos, rot, tols, params[P_NORM])
    state[S_BEST_INDEX] = 0.0
    state[S_POS], state[S_ROT] = pos, rot
    state[S_REACHED] = 0.0
    state[S_BEST_POS], state[S_BEST_ROT] = pos, rot
    state[S_START_POS], state[S_START_ROT] = pos, rot


@njit(cache=True, fastmath=False)
def advance(k: int, q: Array, action: F32, target: Array, chain: Array, params: Array, tols: Array, e: Array,
            obs: F32, path: Array, state: Array) -> bool:
    """Policy step ``k`` (from 1) from ``action`` (1, J or J + 1) float32: ``q`` (J,) moved in place and
    stored in ``path[k]``, measured, the state updated and, unless reached, the next observation
    written; returns True when reached (on goal ``on_goal_num`` times in a row)."""
    dof = q.shape[0]
    scale = 1.0
    if params[P_ADAPTIVE] > 0.5:
        ratio = max(state[S_POS] / params[P_SCALE_MM], state[S_ROT] / params[P_SCALE_DEG])
        scale = min(ratio, 1.0)
    if params[P_CANCELLATION] > 0.0:  # the step shrinks where the two errors pull apart
        scale = scale * min(state[S_SIGMA] / params[P_CANCELLATION], 1.0)
    a = np.empty(action.shape[1])
    for i in range(action.shape[1]):
        v = float(action[0, i])
        if not math.isfinite(v):
            v = 0.0
        a[i] = min(max(v, -1.0), 1.0)
    if params[P_GAIN] > 0.5:
        scale = scale * params[P_GAIN_MIN] ** (0.5 * (1.0 - a[dof]))
    for j in range(dof):
        qj = q[j] + a[j] * params[P_STEP + j] * scale
        q[j] = min(max(qj, chain[C_LOWER, j]), chain[C_UPPER, j])
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    pos, rot = _measure(q, target, chain, e, tip, frames)
    state[S_POS], state[S_ROT] = pos, rot
    for j in range(dof):
        path[k, j] = q[j]
    on_goal = pos <= tols[T_REACH_MM] and rot <= tols[T_REACH_DEG]
    state[S_COUNT] = state[S_COUNT] + 1.0 if on_goal else 0.0
    rho = _relative(pos, rot, tols, params[P_NORM])
    reached = state[S_COUNT] >= params[P_ON_GOAL_NUM]
    if rho < state[S_BEST_RHO] or reached:
        state[S_BEST_RHO] = rho
        state[S_BEST_INDEX] = k
        state[S_BEST_POS], state[S_BEST_ROT] = pos, rot
    if reached:
        state[S_REACHED] = 1.0
        return True
    _next_observation(q, e, pos, rot, tip, frames, chain, params, tols, obs, state)
    return False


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
    against the limits converges to the bounded optimum as a reach does to ~1e-9 mm.
    """
    dof = q.shape[0]
    e = np.empty(6)
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    trial = q.copy()
    _measure(q, target, chain, e, tip, frames)
    cost = _k_cost(e, weight, norm)
    done = 0
    for _ in range(max_iterations):
        pos = math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2)
        rot = math.sqrt(e[3] ** 2 + e[4] ** 2 + e[5] ** 2)
        if pos <= stop_mm and rot <= stop_rad:
            break
        J = _jacobian(q, tip, frames, chain)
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
        dq = np.linalg.solve(A, b)
        scale = 1.0
        improved = False
        new_cost = cost
        for _try in range(12):
            for j in range(dof):
                trial[j] = min(max(q[j] + scale * dq[j], chain[C_LOWER, j]), chain[C_UPPER, j])
            _measure(trial, target, chain, e, tip, frames)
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


@njit(cache=True, fastmath=False)
def _jacobian(q: Array, tip: Array, frames: Array, chain: Array) -> Array:
    """Geometric Jacobian (6, J) from the frames of :func:`_tip` (as Instrument.fk_and_jacobian)."""
    dof = q.shape[0]
    J = np.zeros((6, dof))
    for j in range(dof):
        z = frames[j, :3, 2]
        o = frames[j, :3, 3]
        if chain[C_PRISMATIC, j] > 0.5:
            for i in range(3):
                J[i, j] = z[i]
            continue
        lever = np.empty(3)
        two_r = chain[C_TWO_R, j]
        if two_r > 0.0:
            half = chain[C_THETA, j] + 0.5 * q[j]
            tx, ty = two_r * math.cos(half), two_r * math.sin(half)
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
