"""The plain policy loop: numpy and onnxruntime's binding per stage, a batch of solves in lockstep, one policy call
per step. The definition the compiled loop (:mod:`service.solvers.fused`) keeps bit for bit
(``tests/test_policy_solver.py``), from the functions the training environment runs (:mod:`service.core.policy_step`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.core.formulation import Formulation
from service.core.kernels.layout import T_REACH_DEG, T_REACH_MM, T_SHOWN_DEG, T_SHOWN_MM
from service.core.kinematics import Instrument
from service.core.policy_step import measure, observe, relative_error, step, update_on_goal
from service.core.types import Array, Errors
from service.solvers.result import error_norms


@dataclass(frozen=True)
class PlainRun:
    """What the loop leaves of ``N`` solves.

    :param paths: ``(max_steps + 1, N, J)``: each row's configurations, the clamped start first (rows past a
        solve's end are not meaningful).
    :param steps: ``(N,)`` policy steps each took.
    :param best_index: ``(N,)`` the step of each solve's answer: the reaching one, or the best effort's.
    :param start_errors: each start's position (mm) and orientation (deg) error, as the policy measures them.
    """

    paths: Array
    steps: np.ndarray
    best_index: np.ndarray
    start_errors: list[Errors]


def run_plain(policy: Callable[[np.ndarray], Array], form: Formulation, inst: Instrument, targets2base: Array,
              q_starts: Array, tols: Array, max_steps: int | None = None) -> PlainRun:
    """Solve ``N`` targets ``(N, 4, 4)`` from ``q_starts`` ``(N, J)`` with the tolerances ``tols``
    (:func:`service.core.formulation.tolerance_array`). Each row follows the single loop exactly: reached when on
    goal for ``on_goal_num`` consecutive steps, else the best configuration of its path (lowest tolerance-relative
    error) once it has not improved for ``stall_steps`` steps or after ``max_steps``; a row that has stopped stops
    moving and is not counted on. ``max_steps``: fewer steps than the formulation's (a deadline's budget)."""
    tol_p, tol_r = float(tols[T_REACH_MM]), float(tols[T_REACH_DEG])
    seen_p, seen_r = float(tols[T_SHOWN_MM]), float(tols[T_SHOWN_DEG])
    n = len(targets2base)
    q = inst.clamp(np.asarray(q_starts, dtype=np.float64))
    m = measure(inst, q, targets2base, form.goal)
    start_errors = [error_norms(m.error[i]) for i in range(n)]
    paths = np.empty((form.max_steps + 1, n, inst.dof))
    paths[0] = q
    count = np.zeros(n, dtype=np.int64)
    best_rho = relative_error(form, m, tol_p, tol_r)
    best_index = np.zeros(n, dtype=np.int64)
    steps = np.zeros(n, dtype=np.int64)
    active = np.ones(n, dtype=bool)
    last = form.max_steps if max_steps is None else min(max_steps, form.max_steps)
    for k in range(1, last + 1):
        action = policy(observe(form, inst, q, m, seen_p, seen_r))
        q = np.where(active[:, None], step(form, inst, q, action, m), q)
        m = measure(inst, q, targets2base, form.goal)
        paths[k] = q
        count = np.where(active, update_on_goal(count, m.on_goal(tol_p, tol_r)), count)
        rho = relative_error(form, m, tol_p, tol_r)
        better = active & (rho < best_rho)
        best_rho, best_index = np.where(better, rho, best_rho), np.where(better, k, best_index)
        reached = active & (count >= form.on_goal_num)
        best_index = np.where(reached, k, best_index)
        steps = np.where(active, k, steps)
        active &= ~reached
        if form.stall_steps:  # a best effort that has not improved for stall_steps steps stands
            active &= k - best_index < form.stall_steps
        if not active.any():
            break
    return PlainRun(paths, steps, best_index, start_errors)
