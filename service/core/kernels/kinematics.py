"""The kinematics in numba: forward kinematics, the Jacobian, the pose error and its norms, number for number the
numpy definitions of :mod:`service.core.kinematics`; the policy step and the polish build on them
(:mod:`service.core.kernels.loop`, :mod:`service.core.kernels.polish`).

They take numbers and a few arrays laid out by :mod:`service.core.kernels.layout` (the instrument is one
:func:`~service.core.kernels.layout.chain_array`, the number of joints its width and ``q``'s length) and import
nothing above :mod:`service.core.kinematics`: the solvers (:mod:`service.solvers.fused`,
:mod:`service.solvers.polish`) and the formulation's descent features
(:func:`service.core.policy_step.descent_features`) drive them.

The arithmetic is the plain numpy path's, in the same order: matrix products accumulate with fused
multiply-adds in index order, as numpy's ``@`` does, and both paths take ``atan2``, ``log10``, ``hypot``
and ``pow`` from the C library (:mod:`service.core.libm`), so the fused loop equals the plain one bit for
bit (``tests/test_policy_solver.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

from service.core.kernels.layout import (
    C_CONSTANT,
    C_D,
    C_LOWER,
    C_PRISMATIC,
    C_THETA,
    C_THETA_OFF,
    C_TOOL,
    C_TWO_R,
    C_UPPER,
)
from service.core.types import Array


@intrinsic
def _fma_intrinsic(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """``a·b + c`` rounded once (LLVM's fma): how numpy's BLAS accumulates a small matrix product."""
    signature = types.float64(types.float64, types.float64, types.float64)

    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        d = ir.DoubleType()
        return builder.call(builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d])), args)

    return signature, codegen


_fma: Any = _fma_intrinsic
_DEGREES = 180.0 / math.pi  # as service.core.goals.DEGREES (the kernels import nothing above the kinematics)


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
def pose_errors_into(q: Array, target: Array, chain: Array, e: Array, tip: Array, frames: Array) -> tuple[float, float]:
    """Pose error of ``q`` into ``e`` (6,), tip and frames as :func:`fk_frames`; returns its norms (mm, deg)."""
    fk_frames(q, chain, tip, frames)
    pose_error(tip, target, e)
    pos = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    rot = math.degrees(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]))
    return pos, rot


@njit(cache=True, fastmath=False)
def pose_errors(q: Array, target: Array, chain: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of ``q`` (J,) against ``target`` (4, 4), compiled
    (the numpy definition: :func:`service.solvers.result.pose_errors`, the same numbers)."""
    return pose_errors_into(q, target, chain, np.empty(6), np.empty((4, 4)), np.empty((q.shape[0], 4, 4)))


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


@njit(cache=True, fastmath=False)
def orientation_parts_deg(q: Array, target: Array, chain: Array) -> tuple[float, float]:
    """``(pointing, roll)``, degrees, of ``target`` ``(4, 4)`` relative to the tip of ``q`` ``(J,)``, compiled: the
    numbers of :func:`service.core.goals.orientation_parts_deg` (its formulas, its product and the C library's
    ``atan2`` and ``hypot``) in a tenth of its time (the handler's, once per answer)."""
    tip = tip_pose(q, chain)
    R = np.empty((3, 3))
    matmul(tip[:3, :3].T.copy(), target[:3, :3].copy(), R)
    pointing = math.atan2(math.hypot(R[0, 2], R[1, 2]), R[2, 2]) * _DEGREES
    roll = abs(math.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1])) * _DEGREES
    return pointing, roll


@njit(cache=True, fastmath=False)
def rows_within_limits(rows: Array, chain: Array) -> bool:
    """Whether every value of ``rows`` ``(n, J)`` is finite and inside its joint's limits (``n`` ≥ 1), compiled:
    :meth:`service.core.kinematics.Instrument.within_limits` of every row (the last line of defence's check)."""
    if rows.shape[0] == 0 or rows.shape[1] != chain.shape[1]:
        return False
    for r in range(rows.shape[0]):
        for j in range(rows.shape[1]):
            v = rows[r, j]
            if not (v >= chain[C_LOWER, j] and v <= chain[C_UPPER, j]):  # False for NaN
                return False
    return True


@njit(cache=True, fastmath=False)
def all_finite(rows: Array) -> bool:
    """Whether every value of ``rows`` ``(n, J)`` is finite: ``np.isfinite(rows).all()`` in a tenth of its time (the
    result's check of every solver's path, once per answer)."""
    for r in range(rows.shape[0]):
        for j in range(rows.shape[1]):
            if not math.isfinite(rows[r, j]):
                return False
    return True


@njit(cache=True, fastmath=False)
def pose_of(px: float, py: float, pz: float, qx: float, qy: float, qz: float, qw: float, norm: float) -> Array:
    """``(4, 4)`` the pose of a position (mm) and a quaternion ``[qx, qy, qz, qw]`` of norm ``norm`` (normalized
    here), compiled: the formulas of :func:`service.core.rotations.rotation_rows` on the quaternion divided by its norm,
    number for number (no fused multiply-add), a tenth of the time of building the array from Python's lists."""
    x, y, z, w = qx / norm, qy / norm, qz / norm, qw / norm
    T = np.empty((4, 4))
    T[0, 0], T[0, 1], T[0, 2], T[0, 3] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w), px
    T[1, 0], T[1, 1], T[1, 2], T[1, 3] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w), py
    T[2, 0], T[2, 1], T[2, 2], T[2, 3] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y), pz
    T[3, 0], T[3, 1], T[3, 2], T[3, 3] = 0.0, 0.0, 0.0, 1.0
    return T


def pose_error_at(chain: Array, target: Array) -> Callable[[Array], Array]:
    """``q`` ``(J,)`` → its pose error ``(6,)`` against ``target`` ``(4, 4)`` (mm, then a rotation vector in rad), a
    new array per call: :func:`pose_errors_into` for scipy's residuals (the numbers of
    :func:`service.core.kinematics.pose_error`, a tenth of numpy's cost per configuration)."""
    goal = np.ascontiguousarray(target, dtype=np.float64)
    tip, frames = np.empty((4, 4)), np.empty((chain.shape[1], 4, 4))

    def error(q: Array) -> Array:
        e = np.empty(6)
        pose_errors_into(np.array(q, dtype=np.float64), goal, chain, e, tip, frames)
        return e

    return error
