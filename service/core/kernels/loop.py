"""The policy loop's kernels: the observation, the descent features, the start of a solve and one step.

``start`` measures the start and writes the first observation; ``advance`` takes one policy step from
the action (step → clamp → measure → reach check → best-effort bookkeeping → next observation, written
straight into the buffer onnxruntime reads). Layouts (``chain``, ``params``, ``tols``, ``state``) are
:mod:`service.core.kernels.kinematics`'.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from service.core.kernels import layout
from service.core.kernels.kinematics import fk_frames, jacobian, pose_errors_into
from service.core.types import F32, Array


@njit(cache=True, fastmath=False)
def _observe(q: Array, e: Array, pos_mm: float, rot_deg: float, on_goal: bool, tol_p: float, tol_r: float,
             chain: Array, kind: int, desc: Array, obs: F32) -> None:
    """The observation of ``kind`` (``OBS_*``, layouts in service.core.formulation) into ``obs`` (1, width)
    float32; ``desc`` (8·J + 1,) is :func:`_descent_of`'s: the descent features (``OBS_DESCENT``, ``OBS_NEWTON``,
    ``OBS_JOINTS``), the Newton action (``OBS_NEWTON``, ``OBS_JOINTS``), then the Jacobian's columns
    (``OBS_JOINTS``, :func:`_columns`)."""
    dof = q.shape[0]
    if kind == layout.OBS_JOINTS:
        _observe_joints(q, e, pos_mm, rot_deg, on_goal, tol_p, tol_r, chain, desc, obs)
        return
    if kind == layout.OBS_PAPER:  # q, position error, its norm, rotation vector, on goal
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
        lower = chain[layout.C_LOWER, j]
        obs[0, j] = 2.0 * (q[j] - lower) / (chain[layout.C_UPPER, j] - lower) - 1.0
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
    for i in range(dof + 1):  # descent or newton: the descent's features
        obs[0, dof + 11 + i] = desc[i]
    if kind == layout.OBS_NEWTON:
        for j in range(dof):
            obs[0, 2 * dof + 12 + j] = desc[dof + 1 + j]


@njit(cache=True, fastmath=False)
def _observe_joints(q: Array, e: Array, pos_mm: float, rot_deg: float, on_goal: bool, tol_p: float, tol_r: float,
                    chain: Array, desc: Array, obs: F32) -> None:
    """The ``joints`` observation into ``obs`` (1, JOINT_GLOBALS + J·JOINT_FEATURES): what every joint shares (the
    error's direction and size, the tolerance, the descent's size), then each joint's own (layouts in
    service.core.formulation's module docstring)."""
    dof = q.shape[0]
    floor = 1e-9
    pn = max(pos_mm, floor)
    rn = max(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]), floor)
    for i in range(3):
        obs[0, i] = e[i] / pn
        obs[0, 4 + i] = e[3 + i] / rn
    obs[0, 3] = math.log10(pn) / 3.0
    obs[0, 7] = math.log10(max(rot_deg, floor)) / 3.0
    obs[0, 8] = 1.0 if on_goal else 0.0
    obs[0, 9] = math.log10(tol_p) / 3.0
    obs[0, 10] = math.log10(tol_r) / 3.0
    obs[0, 11] = desc[dof]
    for j in range(dof):
        base = layout.JOINT_GLOBALS + j * layout.JOINT_FEATURES
        lower = chain[layout.C_LOWER, j]
        obs[0, base] = 1.0  # present (a padded joint in a training batch is all zeros)
        obs[0, base + 1] = 2.0 * (q[j] - lower) / (chain[layout.C_UPPER, j] - lower) - 1.0
        obs[0, base + 2] = desc[j]
        obs[0, base + 3] = desc[dof + 1 + j] / layout.NEWTON_CLIP
        prismatic = chain[layout.C_PRISMATIC, j] > 0.5
        rolling = chain[layout.C_TWO_R, j] > 0.0
        obs[0, base + 4] = 1.0 if prismatic else 0.0
        obs[0, base + 5] = 1.0 if rolling else 0.0
        obs[0, base + 6] = 0.0 if prismatic or rolling else 1.0
        for i in range(6):
            obs[0, base + 7 + i] = desc[2 * dof + 1 + 6 * j + i]
        obs[0, base + 13] = j / (dof - 1.0) if dof > 1 else 0.0


@njit(cache=True, fastmath=False)
def _columns(J: Array, params: Array, out: Array) -> None:
    """The Jacobian's columns as the ``joints`` observation shows them, into ``out`` (6·J,): joint ``j``'s tip
    motion per full action ``J[:, j]·ε_j``, the linear part in ``JOINT_LEVER_MM`` (mm), the angular in rad."""
    dof = J.shape[1]
    for j in range(dof):
        eps = params[layout.P_STEP + j]
        for i in range(3):
            out[6 * j + i] = J[i, j] * eps / layout.JOINT_LEVER_MM
            out[6 * j + 3 + i] = J[3 + i, j] * eps


@njit(cache=True, fastmath=False)
def _descent(q: Array, e: Array, J: Array, chain: Array, params: Array, s_p: float, s_r: float, out: Array) -> None:
    """The ``descent`` observation's J + 1 floats into ``out[:J + 1]`` (see :mod:`service.core.formulation`).

    ``ρ^k = x^k + y^k`` with ``x = ‖e_p‖/s_p``, ``y = ‖e_r‖/s_r`` (degrees); with ``e`` linearized as
    ``-J·Δq``, ``-∇(ρ^k) = k·x^(k-1)/s_p·J_pᵀu_p + k·y^(k-1)/s_r·J_ωᵀu_r``; times the step sizes
    (action space), a joint at a limit that it would push out held at 0; its direction, then
    ``log10(‖·‖ / (k·ρ^k)) / 3``, the relative fall of ρ per unit action.
    """
    floor = 1e-9
    norm = params[layout.P_NORM]
    pn = max(math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]), floor)
    rn = max(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]), floor)
    x = pn / s_p
    y = math.degrees(rn) / s_r
    cx = norm * math.pow(x, norm - 1.0) / (s_p * pn)
    cy = norm * math.pow(y, norm - 1.0) * math.degrees(1.0) / (s_r * rn)
    total = 0.0
    dof = q.shape[0]
    for j in range(dof):
        eps = params[layout.P_STEP + j]
        gp = J[0, j] * e[0] + J[1, j] * e[1] + J[2, j] * e[2]
        gr = J[3, j] * e[3] + J[4, j] * e[4] + J[5, j] * e[5]
        g = (cx * gp + cy * gr) * eps
        if (q[j] <= chain[layout.C_LOWER, j] and g < 0.0) or (q[j] >= chain[layout.C_UPPER, j] and g > 0.0):
            g = 0.0
        out[j] = g
        total += g * g
    size = math.sqrt(total)
    for j in range(dof):
        out[j] = out[j] / size if size > 0.0 else 0.0
    f = math.pow(x, norm) + math.pow(y, norm)
    out[dof] = math.log10(max(size / (norm * f), floor)) / 3.0


@njit(cache=True, fastmath=False)
def step_scale_at(pos: float, rot: float, params: Array) -> float:
    """The adaptive step's fraction ``s`` at errors ``pos`` (mm), ``rot`` (deg) (1 without ``adaptive_step``)."""
    if params[layout.P_ADAPTIVE] > 0.5:
        return min(max(pos / params[layout.P_SCALE_MM], rot / params[layout.P_SCALE_DEG]), 1.0)
    return 1.0


@njit(cache=True, fastmath=False)
def _newton(q: Array, e: Array, J: Array, chain: Array, params: Array, out: Array) -> None:
    """The ``newton`` observation's J floats into ``out[:J]``: the damped Gauss-Newton step
    ``Δq = (JᵀWJ + λ²I)⁻¹JᵀWe`` (``W``: DLS's weighting, ``NEWTON_MM_PER_RAD``; the rotation rows weigh 0 for a
    position policy; ``λ`` the formulation's, ``P_DAMPING``) as the action that would take it, ``Δq / (ε·s)``
    (``s`` the adaptive step's fraction now), clipped to ``±NEWTON_CLIP``. With ``P_ACTIVE``, a joint at a limit
    that ``JᵀWe`` pushes outward is left out of the solve (its column 0, its action 0): the free joints take the
    step alone instead of planning on a motion the clamp will refuse."""
    dof = J.shape[1]
    w = 0.0 if params[layout.P_GOAL] == 1.0 else layout.NEWTON_MM_PER_RAD * layout.NEWTON_MM_PER_RAD
    damping = params[layout.P_DAMPING]
    A = np.empty((dof, dof))
    b = np.empty(dof)
    free = np.ones(dof)
    for i in range(dof):
        b[i] = J[0, i] * e[0] + J[1, i] * e[1] + J[2, i] * e[2] + w * (J[3, i] * e[3] + J[4, i] * e[4]
                                                                    + J[5, i] * e[5])
        if params[layout.P_ACTIVE] > 0.5 and ((q[i] <= chain[layout.C_LOWER, i] and b[i] < 0.0)
                                       or (q[i] >= chain[layout.C_UPPER, i] and b[i] > 0.0)):
            free[i] = 0.0
    for i in range(dof):
        b[i] = b[i] * free[i]
        for k in range(dof):
            A[i, k] = free[i] * free[k] * (J[0, i] * J[0, k] + J[1, i] * J[1, k] + J[2, i] * J[2, k] + w * (
                J[3, i] * J[3, k] + J[4, i] * J[4, k] + J[5, i] * J[5, k]))
        A[i, i] += damping * damping
    if not _cholesky_solve(A, b):  # a non-finite error or Jacobian: no Newton action
        for j in range(dof):
            out[j] = 0.0
        return
    pos = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    rot = math.degrees(math.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5]))
    s = max(step_scale_at(pos, rot, params), 1e-12)
    for j in range(dof):
        out[j] = min(max(b[j] / (params[layout.P_STEP + j] * s), -layout.NEWTON_CLIP), layout.NEWTON_CLIP)


@njit(cache=True, fastmath=False)
def _cholesky_solve(A: Array, b: Array) -> bool:
    """``b`` ← ``A⁻¹b`` for a symmetric positive definite ``A`` ``(n, n)`` (its lower triangle overwritten by
    the Cholesky factor ``L``, ``A = L·Lᵀ``): a tenth of ``np.linalg.solve``'s time at five joints, whose LU
    call, copies and checks were a quarter of a policy step's kernel time. False where a pivot is not positive
    and finite (a non-finite ``A``) or the solution is not finite (a non-finite ``b``)."""
    n = A.shape[0]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= A[j, k] * A[j, k]
        if not (d > 0.0 and d < math.inf):
            return False
        d = math.sqrt(d)
        A[j, j] = d
        for i in range(j + 1, n):
            v = A[i, j]
            for k in range(j):
                v -= A[i, k] * A[j, k]
            A[i, j] = v / d
    for i in range(n):  # L·y = b
        v = b[i]
        for k in range(i):
            v -= A[i, k] * b[k]
        b[i] = v / A[i, i]
    finite = True
    for i in range(n - 1, -1, -1):  # Lᵀ·x = y
        v = b[i]
        for k in range(i + 1, n):
            v -= A[k, i] * b[k]
        b[i] = v / A[i, i]
        finite = finite and math.isfinite(b[i])
    return finite


@njit(cache=True, fastmath=False)
def descent_batch(Q: Array, E: Array, chains: Array, params: Array, s_p: Array, s_r: Array) -> Array:
    """:func:`_descent` of each row of ``Q`` ``(N, J)`` with its pose error ``E`` ``(N, 6)`` and the error
    scales ``s_p``, ``s_r`` ``(N,)`` (mm, deg): ``(N, J + 1)``; row ``r`` on instrument ``chains[r]``
    (``chains`` ``(N, C_ROWS, J)``, or ``(1, C_ROWS, J)`` for all rows); with a ``newton`` or ``joints``
    observation ``(N, 2·J + 1)``, the Newton action (:func:`_newton`) last."""
    n, dof = Q.shape
    kind = params[layout.P_OBSERVATION]
    newton = kind == layout.OBS_NEWTON or kind == layout.OBS_JOINTS
    out = np.empty((n, 2 * dof + 1 if newton else dof + 1))
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    for r in range(n):
        chain = chains[r if chains.shape[0] > 1 else 0]
        q = Q[r].copy()
        fk_frames(q, chain, tip, frames)
        J = jacobian(q, tip, frames, chain)
        _descent(q, E[r], J, chain, params, s_p[r], s_r[r], out[r])
        if newton:
            _newton(q, E[r], J, chain, params, out[r, dof + 1:])
    return out


@njit(cache=True, fastmath=False)
def joints_observation_batch(Q: Array, E: Array, pos: Array, rot: Array, on_goal: Array, tol_p: Array,
                             tol_r: Array, chains: Array, params: Array, s_p: Array, s_r: Array) -> F32:
    """The ``joints`` observation of each row of ``Q`` ``(N, J)`` (its pose error ``E`` ``(N, 6)``, the error
    norms ``pos``, ``rot`` (mm, deg), the on-goal flags and the tolerances shown, ``(N,)``, the error scales
    ``s_p``, ``s_r``), ``(N, JOINT_GLOBALS + J·JOINT_FEATURES)`` float32: the loop's own :func:`_observe_joints`
    on the features :func:`_descent_of` computes, so training and the service see the same numbers."""
    n, dof = Q.shape
    out = np.empty((n, layout.JOINT_GLOBALS + dof * layout.JOINT_FEATURES), dtype=np.float32)
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    desc = np.zeros(8 * dof + 1)
    row = np.empty((1, out.shape[1]), dtype=np.float32)
    for r in range(n):
        chain = chains[r if chains.shape[0] > 1 else 0]
        q = Q[r].copy()
        e = E[r].copy()
        fk_frames(q, chain, tip, frames)
        J = jacobian(q, tip, frames, chain)
        _descent(q, e, J, chain, params, s_p[r], s_r[r], desc)
        _newton(q, e, J, chain, params, desc[dof + 1:])
        _columns(J, params, desc[2 * dof + 1:])
        _observe_joints(q, e, pos[r], rot[r], on_goal[r], tol_p[r], tol_r[r], chain, desc, row)
        out[r] = row[0]
    return out


@njit(cache=True, fastmath=False)
def _descent_of(q: Array, e: Array, tip: Array, frames: Array, chain: Array, params: Array, tols: Array,
                state: Array) -> Array:
    """:func:`_descent` at ``q`` (the frames of its measure) for a ``descent``, ``newton`` or ``joints`` observation
    (then :func:`_newton` after it, and for ``joints`` the Jacobian's columns, :func:`_columns`), else zeros."""
    dof = q.shape[0]
    desc = np.zeros(8 * dof + 1)
    kind = params[layout.P_OBSERVATION]
    if kind == layout.OBS_DESCENT or kind == layout.OBS_NEWTON or kind == layout.OBS_JOINTS:
        J = jacobian(q, tip, frames, chain)
        _descent(q, e, J, chain, params, tols[layout.T_SHOWN_SCALE_MM], tols[layout.T_SHOWN_SCALE_DEG], desc)
        if kind == layout.OBS_NEWTON or kind == layout.OBS_JOINTS:
            _newton(q, e, J, chain, params, desc[dof + 1:])
            for j in range(dof):  # kept for the step: a residual step adds it to the policy's action
                state[layout.S_NEWTON + j] = desc[dof + 1 + j]
        if kind == layout.OBS_JOINTS:
            _columns(J, params, desc[2 * dof + 1:])
    return desc


@njit(cache=True, fastmath=False)
def _measure(q: Array, target: Array, chain: Array, params: Array, e: Array, tip: Array,
             frames: Array) -> tuple[float, float]:
    """:func:`pose_errors_into` as the policy of the formulation's goal sees it
    (:func:`service.core.policy_step.measure`): for a
    position policy the orientation rows of ``e`` are 0 and its norm 0."""
    pos, rot = pose_errors_into(q, target, chain, e, tip, frames)
    if params[layout.P_GOAL] == 1.0:
        e[3] = e[4] = e[5] = 0.0
        rot = 0.0
    return pos, rot


@njit(cache=True, fastmath=False)
def _relative(pos: float, rot: float, tols: Array, norm: float) -> float:
    """:func:`service.core.policy_step.relative_error` of one configuration, the same operations."""
    x, y = pos / tols[layout.T_SCALE_MM], rot / tols[layout.T_SCALE_DEG]
    if norm == 2.0:
        return math.hypot(x, y)
    return math.pow(math.pow(x, norm) + math.pow(y, norm), 1.0 / norm)


@njit(cache=True, fastmath=False)
def _next_observation(q: Array, e: Array, pos: float, rot: float, tip: Array, frames: Array, chain: Array,
                      params: Array, tols: Array, obs: F32, state: Array) -> None:
    """The observation at ``q`` (just measured) into ``obs`` (the Newton action, if any, into the state)."""
    desc = _descent_of(q, e, tip, frames, chain, params, tols, state)
    # the on-goal flag is against the tolerance the policy is shown (service.solvers.policy)
    shown_p, shown_r = tols[layout.T_SHOWN_MM], tols[layout.T_SHOWN_DEG]
    _observe(q, e, pos, rot, pos <= shown_p and rot <= shown_r, shown_p, shown_r, chain,
             int(params[layout.P_OBSERVATION]), desc, obs)


@njit(cache=True, fastmath=False)
def start(q: Array, target: Array, chain: Array, params: Array, tols: Array, e: Array, obs: F32,
          state: Array) -> None:
    """Measure the start ``q`` (J,) against ``target`` (4, 4), write the first observation into ``obs``,
    reset ``state`` (S_SIZE,); ``e`` (6,) is the pose error buffer :func:`advance` goes on with."""
    tip = np.empty((4, 4))
    frames = np.empty((q.shape[0], 4, 4))
    pos, rot = _measure(q, target, chain, params, e, tip, frames)
    _next_observation(q, e, pos, rot, tip, frames, chain, params, tols, obs, state)
    state[layout.S_COUNT] = 0.0
    state[layout.S_BEST_RHO] = _relative(pos, rot, tols, params[layout.P_NORM])
    state[layout.S_BEST_INDEX] = 0.0
    state[layout.S_POS], state[layout.S_ROT] = pos, rot
    state[layout.S_REACHED] = 0.0
    state[layout.S_BEST_POS], state[layout.S_BEST_ROT] = pos, rot
    state[layout.S_START_POS], state[layout.S_START_ROT] = pos, rot


@njit(cache=True, fastmath=False)
def advance(k: int, q: Array, action: F32, target: Array, chain: Array, params: Array, tols: Array, e: Array,
            obs: F32, path: Array, state: Array) -> bool:
    """Policy step ``k`` (from 1) from ``action`` (1, J or J + 1) float32: ``q`` (J,) moved in place and
    stored in ``path[k]``, measured, the state updated and, unless reached, the next observation
    written; returns True when it stops: reached (on goal ``on_goal_num`` times in a row, ``S_REACHED``), or
    stalled (its best ``stall_steps`` steps old, ``P_STALL``)."""
    dof = q.shape[0]
    scale = step_scale_at(state[layout.S_POS], state[layout.S_ROT], params)
    a = np.empty(action.shape[1])
    for i in range(action.shape[1]):
        v = float(action[0, i])
        if not math.isfinite(v):
            v = 0.0
        a[i] = min(max(v, -1.0), 1.0)
    if params[layout.P_GAIN] > 0.5:
        scale = scale * params[layout.P_GAIN_MIN] ** (0.5 * (1.0 - a[dof]))
    if params[layout.P_RESIDUAL] > 0.5:  # the policy's action is a correction to the Newton action
        for j in range(dof):
            a[j] = min(max(a[j] + state[layout.S_NEWTON + j], -1.0), 1.0)
    for j in range(dof):
        qj = q[j] + a[j] * params[layout.P_STEP + j] * scale
        q[j] = min(max(qj, chain[layout.C_LOWER, j]), chain[layout.C_UPPER, j])
    tip = np.empty((4, 4))
    frames = np.empty((dof, 4, 4))
    pos, rot = _measure(q, target, chain, params, e, tip, frames)
    state[layout.S_POS], state[layout.S_ROT] = pos, rot
    for j in range(dof):
        path[k, j] = q[j]
    on_goal = pos <= tols[layout.T_REACH_MM] and rot <= tols[layout.T_REACH_DEG]
    state[layout.S_COUNT] = state[layout.S_COUNT] + 1.0 if on_goal else 0.0
    rho = _relative(pos, rot, tols, params[layout.P_NORM])
    reached = state[layout.S_COUNT] >= params[layout.P_ON_GOAL_NUM]
    if rho < state[layout.S_BEST_RHO] or reached:
        state[layout.S_BEST_RHO] = rho
        state[layout.S_BEST_INDEX] = k
        state[layout.S_BEST_POS], state[layout.S_BEST_ROT] = pos, rot
    if reached:
        state[layout.S_REACHED] = 1.0
        return True
    stall = params[layout.P_STALL]
    if stall > 0.0 and k - state[layout.S_BEST_INDEX] >= stall:  # stalled: the best effort stands
        return True
    _next_observation(q, e, pos, rot, tip, frames, chain, params, tols, obs, state)
    return False


@njit(cache=True, fastmath=False)
def interpolate_path(path: Array, bounds: Array) -> Array:
    """``path`` ``(n, J)`` with points put between two rows that move a joint by more than its bound ``(J,)``
    (mm or rad): each such segment split evenly into as many moves as its largest joint needs; the rows of
    ``path`` are kept exactly. Inside the limits when the rows are (the limits are a box)."""
    n, dof = path.shape
    counts = np.ones(n, dtype=np.int64)
    total = 1
    for k in range(1, n):
        need = 1.0
        for j in range(dof):
            need = max(need, math.ceil(abs(path[k, j] - path[k - 1, j]) / bounds[j] - 1e-12))
        counts[k] = int(need)
        total += counts[k]
    out = np.empty((total, dof))
    out[0] = path[0]
    r = 1
    for k in range(1, n):
        m = counts[k]
        for i in range(1, m):
            t = i / m
            for j in range(dof):
                out[r, j] = path[k - 1, j] + t * (path[k, j] - path[k - 1, j])
            r += 1
        out[r] = path[k]
        r += 1
    return out


@njit(cache=True, fastmath=False)
def commanded(path: Array, best: int, bounds: Array) -> Array:
    """The rows ``path[:best + 1]`` as commanded: with the points between where ``bounds`` ``(J,)`` is given
    (:func:`interpolate_path`; :func:`service.core.formulation.path_bounds`), a copy where it is empty."""
    if bounds.shape[0] == 0:
        return path[: best + 1].copy()
    return interpolate_path(path[: best + 1], bounds)
