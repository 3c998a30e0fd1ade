"""The observation and the action step in numpy, batched over a leading dimension ``N``: the one definition the
training environments (:mod:`training.env`) and the plain policy loop (:class:`service.solvers.policy.PolicySolver`
with ``fused=False``) run. The compiled loop (:mod:`service.core.kernels.loop`) computes the same numbers, bit for
bit (``tests/test_policy_solver.py``). What the observation holds and how the step moves, per observation kind:
:mod:`service.core.formulation`'s docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core import libm
from service.core.formulation import Formulation, Kinematics, error_scales, step_params, step_sizes
from service.core.instrument_batch import kernel_chains
from service.core.kernels.loop import descent_batch, joints_observation_batch
from service.core.kinematics import pose_error
from service.core.types import Array, PolicyGoal

_LOG_FLOOR = 1e-9  # below any error the float64 kinematics resolves, keeps log10 finite


def descent_features(instrument: Kinematics, formulation: Formulation, q: Array, error: Array, s_p: Array,
                     s_r: Array) -> Array:
    """The ``descent`` observation's last ``J + 1`` floats, ``(N, J + 1)`` (then, for a ``newton`` or ``joints``
    observation, its ``J`` Newton floats: ``(N, 2·J + 1)``), for ``q``
    ``(N, J)`` and its pose error ``(N, 6)``, with the error scales ``s_p``, ``s_r`` ``(N,)`` (mm, deg;
    :func:`error_scales`)."""
    return descent_batch(np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(error, dtype=np.float64),
                         kernel_chains(instrument), step_params(formulation, instrument),
                         np.ascontiguousarray(s_p, dtype=np.float64), np.ascontiguousarray(s_r, dtype=np.float64))


@dataclass(frozen=True)
class Measurement:
    """The pose error of a batch of configurations, what both the observation and the step need.

    :param error: ``(N, 6)``: position error mm (3), then rotation vector rad (3), base frame.
    :param position_mm: ``(N,)`` position error norm, mm.
    :param orientation_deg: ``(N,)`` orientation error angle, degrees.
    """

    error: Array
    position_mm: Array
    orientation_deg: Array

    def on_goal(self, goal_size_mm: Array | float, goal_rot_deg: Array | float) -> np.ndarray:
        """Within both tolerances now, ``(N,)`` bool."""
        return (self.position_mm <= goal_size_mm) & (self.orientation_deg <= goal_rot_deg)


def measure(instrument: Kinematics, q: Array, target2base: Array, goal: PolicyGoal = "pose") -> Measurement:
    """Pose errors of ``q`` ``(N, J)`` against ``target2base`` ``(N, 4, 4)`` (or one ``(4, 4)`` for all), as
    the policy of ``goal`` sees them: for ``position`` the orientation rows are 0 (not measured)."""
    error = pose_error(instrument.fk_batch(q), target2base)
    if goal == "position":
        error[:, 3:] = 0.0
    return Measurement(error, np.linalg.norm(error[:, :3], axis=1), np.degrees(np.linalg.norm(error[:, 3:], axis=1)))


def observe(
    formulation: Formulation, instrument: Kinematics, q: Array, m: Measurement,
    goal_size_mm: Array | float | None = None, goal_rot_deg: Array | float | None = None,
) -> Array:
    """The policy's observation ``(N, observation_width)`` as float32 (see the module docstring).

    ``goal_size_mm``/``goal_rot_deg`` override the formulation's tolerance (the curriculum's current
    level during training, per environment); the service uses the formulation's own.
    """
    tol_p = np.broadcast_to(formulation.goal_size_mm if goal_size_mm is None else goal_size_mm, q.shape[:1])
    tol_r = np.broadcast_to(formulation.goal_rot_deg if goal_rot_deg is None else goal_rot_deg, q.shape[:1])
    on_goal = m.on_goal(tol_p, tol_r).astype(np.float64)
    if formulation.observation == "paper":
        obs = np.concatenate([q, m.error[:, :3], m.position_mm[:, None], m.error[:, 3:], on_goal[:, None]], axis=1)
        return obs.astype(np.float32)
    if formulation.observation == "joints":  # the loop's own kernel, row by row
        s_p, s_r = error_scales(formulation, tol_p, tol_r)
        n = q.shape[0]
        return joints_observation_batch(
            np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(m.error, dtype=np.float64),
            np.ascontiguousarray(m.position_mm, dtype=np.float64),
            np.ascontiguousarray(m.orientation_deg, dtype=np.float64), np.ascontiguousarray(on_goal > 0.5),
            np.ascontiguousarray(tol_p, dtype=np.float64), np.ascontiguousarray(tol_r, dtype=np.float64),
            kernel_chains(instrument), step_params(formulation, instrument),
            np.ascontiguousarray(np.broadcast_to(s_p, (n,)), dtype=np.float64),
            np.ascontiguousarray(np.broadcast_to(s_r, (n,)), dtype=np.float64))
    parts = [_error_observation(instrument, q, m, on_goal, tol_p, tol_r)]  # descent or newton
    s_p, s_r = error_scales(formulation, tol_p, tol_r)
    features = descent_features(instrument, formulation, q, m.error, np.broadcast_to(s_p, tol_p.shape),
                                np.broadcast_to(s_r, tol_r.shape))
    parts.append(features[:, : instrument.dof + 1])
    if formulation.observation == "newton":
        parts.append(features[:, instrument.dof + 1:])
    return np.concatenate(parts, axis=1).astype(np.float32)


def _error_observation(instrument: Kinematics, q: Array, m: Measurement, on_goal: Array, tol_p: Array,
                        tol_r: Array) -> Array:
    """The first ``J + 11`` floats of the ``descent`` and ``newton`` observations (q in its range, the errors'
    directions and sizes, on goal, the tolerance shown), float64."""
    q_unit = 2.0 * (q - instrument.lower) / (instrument.upper - instrument.lower) - 1.0
    pos_norm = np.maximum(m.position_mm, _LOG_FLOOR)
    rot_norm_rad = np.maximum(np.linalg.norm(m.error[:, 3:], axis=1), _LOG_FLOOR)
    obs = np.concatenate([
        q_unit,
        m.error[:, :3] / pos_norm[:, None],
        (libm.log10(pos_norm) / 3.0)[:, None],
        m.error[:, 3:] / rot_norm_rad[:, None],
        (libm.log10(np.maximum(m.orientation_deg, _LOG_FLOOR)) / 3.0)[:, None],
        on_goal[:, None],
        (libm.log10(tol_p) / 3.0)[:, None],
        (libm.log10(tol_r) / 3.0)[:, None],
    ], axis=1)
    return obs


def step_scale(formulation: Formulation, m: Measurement) -> Array:
    """Fraction ``s`` ``(N,)`` in ``[0, 1]`` of the full step taken at this error (1 without adaptive_step)."""
    if not formulation.adaptive_step:
        return np.ones_like(m.position_mm)
    ratio = np.maximum(m.position_mm / formulation.step_scale_position_mm,
                       m.orientation_deg / formulation.step_scale_orientation_deg)
    return np.minimum(ratio, 1.0)


def step(formulation: Formulation, instrument: Kinematics, q: Array, action: Array, m: Measurement) -> Array:
    """The next configuration ``(N, J)``: ``clamp(q + clip(a, -1, 1)·ε·s)``; never outside the limits.

    A non-finite action component moves nothing (it is treated as 0), so no command can become NaN.
    """
    a = np.clip(np.nan_to_num(np.asarray(action, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0), -1.0, 1.0)
    scale = step_scale(formulation, m)
    if formulation.gain_action:
        scale = scale * libm.power(formulation.gain_min, 0.5 * (1.0 - a[:, -1]))
    if formulation.newton_residual:  # the policy's action corrects the Newton action (the kernel's, as observed)
        s_p, s_r = error_scales(formulation, formulation.goal_size_mm, formulation.goal_rot_deg)
        n = q.shape[0]
        newton = descent_features(instrument, formulation, q, m.error, np.full(n, float(s_p)),
                                  np.full(n, float(s_r)))[:, instrument.dof + 1:]
        a = a.copy()
        a[:, : instrument.dof] = np.clip(a[:, : instrument.dof] + newton, -1.0, 1.0)
    delta = a[:, : instrument.dof] * step_sizes(formulation, instrument) * scale[:, None]
    return instrument.clamp(q + delta)


def update_on_goal(count: np.ndarray, on_goal: np.ndarray) -> np.ndarray:
    """Consecutive steps on goal ``(N,)``: one more where on goal now, else back to 0 (the reach check)."""
    return np.where(on_goal, count + 1, 0)


def relative_error(
    formulation: Formulation, m: Measurement, goal_size_mm: Array | float, goal_rot_deg: Array | float,
) -> Array:
    """``‖(e_p / s_p, e_r / s_r)‖_k`` ``(N,)`` with the scales of :func:`error_scales` and ``k`` the
    formulation's ``best_effort_norm`` (``k = 2``: ``hypot``); about 1 on the edge of the tolerance.

    The solver's best-effort pick and the training reward both rank configurations by it.
    """
    s_p, s_r = error_scales(formulation, goal_size_mm, goal_rot_deg)
    return norm_k(m.position_mm / s_p, m.orientation_deg / s_r, formulation.best_effort_norm)


def norm_k(x: Array, y: Array, k: float) -> Array:
    """``(|x|^k + |y|^k)^(1/k)`` for ``x, y >= 0``; ``hypot`` at ``k = 2`` (the fused loop's own formula)."""
    if k == 2.0:
        return libm.hypot(x, y)
    return libm.power(libm.power(x, k) + libm.power(y, k), 1.0 / k)
