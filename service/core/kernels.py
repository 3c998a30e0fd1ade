"""The compiled kernels' data layouts and the kinematics in numba; the policy step and the polish build on them
(:mod:`service.core.loop_kernels`, :mod:`service.core.polish_kernel`).

They take numbers and a few arrays and import nothing above :mod:`service.core.kinematics`: the solvers
(:mod:`service.solvers.fused`, :mod:`service.solvers.polish`) and the formulation's descent features
(:func:`service.core.formulation.descent_features`) drive them. The instrument is data: one
:func:`chain_array` per instrument, the number of joints its width (and ``q``'s length); the
formulation is data too: one :func:`service.core.formulation.step_params` array per formulation, one
:func:`service.core.formulation.tolerance_array` per request tolerance, laid out by the index constants
below (the only definition of each layout). One stacked array is also the cheapest way through numba's
dispatcher (docs/results/design_measurements.md).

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
OBS_PAPER, OBS_SCALED, OBS_DESCENT, OBS_NEWTON, OBS_JOINTS = 0, 1, 2, 3, 4
# The joints observation (formulation's module docstring): JOINT_GLOBALS floats shared by every joint, then
# JOINT_FEATURES per joint; its Jacobian columns in units of JOINT_LEVER_MM per full action (the lever's part).
JOINT_GLOBALS, JOINT_FEATURES = 12, 14
JOINT_LEVER_MM = 10.0
# The newton observation's Gauss-Newton step (formulation's module docstring): DLS's weighting, a small damping,
# and the action it asks for clipped to this many full steps.
NEWTON_MM_PER_RAD = 10.0
NEWTON_DAMPING = 1e-3
NEWTON_CLIP = 4.0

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
P_GOAL = 9  # formulation.goal: 0.0 pose, 1.0 position (the orientation rows of the error not measured)
P_RESIDUAL = 10  # newton_residual, 1.0 or 0.0: the Newton action is added to the policy's
P_STALL = 11  # stall_steps: a solve stops when its best is this many steps old (0.0: off)
P_ACTIVE = 12  # newton_active_set, 1.0 or 0.0: a joint at a limit that the error pushes outward: out of the Newton step
P_DAMPING = 13  # the Newton step's damping λ (newton_damping, else NEWTON_DAMPING)
P_STEP = 14  # P_STEP + j: joint j's largest step (mm or rad), formulation.step_sizes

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
S_NEWTON = 11  # S_NEWTON + j: the Newton action at the current configuration (newton observation), up to 8 joints
S_SIZE = 19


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
def matmul(a: Array, b: Array, out: Array) -> None:
    """``out = a @ b`` for small matrices, as numpy's ``@`` computes it: fused multiply-adds in index order."""
    for r in range(a.shape[0]):
        for col in range(b.shape[1]):
            s = 0.0
            for k in range(a.shape[1]):
                s = _fma(a[r, k], b[k, col], s)
            out[r, col] = s


@njit(cache=True, fastmath=False)
def _matmul_constant(a: Array, chain: Array, j: int, out: Array) -> None:
    """``out = a @ C_j`` (4, 4), ``C_j`` joint ``j``'s constant part read from the chain's rows, as :func:`matmul`."""
    for r in range(4):
        for col in range(4):
            s = 0.0
            for k in range(4):
                s = _fma(a[r, k], chain[C_CONSTANT + 4 * k + col, j], s)
            out[r, col] = s


@njit(cache=True, fastmath=False)
def fk_frames(q: Array, chain: Array, out: Array, frames: Array) -> None:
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
        matmul(tmp, part, cur)
    # tip = cur @ Tz(tool)
    tool_length = chain[C_TOOL, 0]
    for r in range(4):
        for col in range(4):
            out[r, col] = cur[r, col]
        out[r, 3] = cur[r, 2] * tool_length + cur[r, 3]


@njit(cache=True, fastmath=False)
def pose_error(tip: Array, target: Array, e: Array) -> None:
    """``e`` (6,) = position error mm, rotation vector rad of ``R_t·R_tipᵀ`` (as kinematics.pose_error)."""
    for i in range(3):
        e[i] = target[i, 3] - tip[i, 3]
    R = np.empty((3, 3))
    matmul(target[:3, :3], tip[:3, :3].T, R)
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
def jacobian(q: Array, tip: Array, frames: Array, chain: Array) -> Array:
    """Geometric Jacobian (6, J) from the frames of :func:`fk_frames` (as Instrument.fk_and_jacobian)."""
    dof = q.shape[0]
    J = np.zeros((6, dof))
    for j in range(dof):
        z = frames[j, :3, 2]
        o = frames[j, :3, 3]
        if chain[C_PRISMATIC, j] > 0.5:
            for i in range(3):
                J[i, j] = z[i]
            continue
        two_r = chain[C_TWO_R, j]
        if two_r > 0.0:  # the lever, three scalars (no allocation in the loop's hot path)
            half = chain[C_THETA, j] + 0.5 * q[j]
            tx, ty = two_r * math.cos(half), two_r * math.sin(half)
            l0 = 0.5 * ((tip[0, 3] - o[0]) + (tip[0, 3] - (o[0] + frames[j, 0, 0] * tx + frames[j, 0, 1] * ty)))
            l1 = 0.5 * ((tip[1, 3] - o[1]) + (tip[1, 3] - (o[1] + frames[j, 1, 0] * tx + frames[j, 1, 1] * ty)))
            l2 = 0.5 * ((tip[2, 3] - o[2]) + (tip[2, 3] - (o[2] + frames[j, 2, 0] * tx + frames[j, 2, 1] * ty)))
        else:
            l0, l1, l2 = tip[0, 3] - o[0], tip[1, 3] - o[1], tip[2, 3] - o[2]
        J[0, j] = z[1] * l2 - z[2] * l1
        J[1, j] = z[2] * l0 - z[0] * l2
        J[2, j] = z[0] * l1 - z[1] * l0
        for i in range(3):
            J[3 + i, j] = z[i]
    return J


@njit(cache=True, fastmath=False)
def measure_pose(q: Array, target: Array, chain: Array, e: Array, tip: Array, frames: Array) -> tuple[float, float]:
    """Pose error of ``q`` into ``e`` (6,), tip and frames as :func:`fk_frames`; returns its norms (mm, deg)."""
    fk_frames(q, chain, tip, frames)
    pose_error(tip, target, e)
    pos = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    rot = math.degrees(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]))
    return pos, rot


@njit(cache=True, fastmath=False)
def errors_of(q: Array, target: Array, chain: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of ``q`` (J,) against ``target`` (4, 4), compiled
    (the numpy definition: :func:`service.solvers.result.pose_errors`, the same numbers)."""
    return measure_pose(q, target, chain, np.empty(6), np.empty((4, 4)), np.empty((q.shape[0], 4, 4)))


@njit(cache=True, fastmath=False)
def tip_pose(q: Array, chain: Array) -> Array:
    """Tip pose ``(4, 4)`` of ``q`` ``(J,)``, compiled (:meth:`service.core.kinematics.Instrument.fk`'s numbers,
    without numpy's per-call cost: a tenth of its time on one configuration)."""
    tip = np.empty((4, 4))
    fk_frames(q.copy(), chain, tip, np.empty((q.shape[0], 4, 4)))
    return tip


@njit(cache=True, fastmath=False)
def fk_rows(Q: Array, chains: Array) -> Array:
    """Tip poses ``(N, 4, 4)`` of ``Q`` ``(N, J)``, row ``r`` on instrument ``chains[r]`` (``chains``
    ``(N, C_ROWS, J)``, or ``(1, C_ROWS, J)`` for all rows): :func:`fk_frames` per row."""
    n, dof = Q.shape
    tips = np.empty((n, 4, 4))
    frames = np.empty((dof, 4, 4))
    for r in range(n):
        fk_frames(Q[r].copy(), chains[r if chains.shape[0] > 1 else 0], tips[r], frames)
    return tips
