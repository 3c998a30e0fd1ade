"""The paper's baseline: damped least squares (section III.B, Eq. 3), numpy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core.goals import GOALS, Goal
from service.core.kinematics import Array, Instrument, pose_error
from service.solvers.result import SolveResult, Tolerance, error_norms, finish


@dataclass(frozen=True)
class DLSConfig:
    """Parameters of the damped least-squares baseline (Eq. 3 of the paper).

    :param damping: λ in ``q̇ = Jᵀ(JJᵀ + λ²I)⁻¹e``, in the units of the weighted error (mm).
    :param orientation_weight: mm of position error that weigh as much as 1 rad of orientation error.
    :param max_iterations: iteration cap.
    :param tolerance: stop when both errors are within it.
    :param stall_iterations: stop (best effort, ``unreachable``) after this many iterations in a row
        without lowering the weighted error by at least ``stall_relative``.
    :param stall_relative: relative decrease that counts as progress.
    """

    damping: float = 0.5
    orientation_weight: float = 10.0
    max_iterations: int = 500
    tolerance: Tolerance = field(default_factory=Tolerance)
    stall_iterations: int = 20
    stall_relative: float = 1e-6

    def __post_init__(self) -> None:
        if not (self.damping > 0 and np.isfinite(self.damping)):
            raise ValueError(f"DLSConfig.damping: expected a positive number, got {self.damping!r}")
        if not (self.orientation_weight > 0 and np.isfinite(self.orientation_weight)):
            raise ValueError(
                f"DLSConfig.orientation_weight: expected a positive number, got {self.orientation_weight!r}"
            )
        if self.max_iterations < 1:
            raise ValueError(f"DLSConfig.max_iterations: expected at least 1, got {self.max_iterations!r}")


class DLSSolver:
    """Damped least squares, iterated, with the joints bounded to their range after each step.

    This is the paper's baseline (section III.B, Eq. 3): ``Δq = Jᵀ(JJᵀ + λ²I)⁻¹e`` with ``e`` the
    6-vector pose error (mm, then rad scaled by ``orientation_weight``) and the same weight on the
    angular rows of ``J``; then ``q ← clamp(q + Δq)``. The result is the best configuration seen.
    """

    name = "dls"

    def __init__(self, instrument: Instrument | None = None, config: DLSConfig | None = None) -> None:
        self.instrument = instrument or Instrument.default()
        self.config = config or DLSConfig()

    @property
    def tolerance(self) -> Tolerance:
        return self.config.tolerance

    goals: tuple[Goal, ...] = GOALS  # position: the angular rows weigh nothing; priority: task-priority DLS

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose") -> SolveResult:
        """``goal`` ``pose`` (Eq. 3), ``position`` (the same iteration with the angular rows weighted 0: the
        position alone, in Eq. 3's minimum-norm steps, unscaled joints) or ``position_priority``
        (:meth:`_priority`)."""
        if goal not in self.goals:
            raise ValueError(f"goal: DLS solves {', '.join(self.goals)} goals, not {goal!r}")
        inst, cfg = self.instrument, self.config
        tolerance = tolerance or cfg.tolerance
        if goal == "position_priority":
            return self._priority(target2base, q_start, tolerance)
        w_rot = cfg.orientation_weight if goal == "pose" else 0.0
        weights = np.array([1.0, 1.0, 1.0, w_rot, w_rot, w_rot])
        damping = cfg.damping**2 * np.eye(6)
        tol_pos, tol_rot = tolerance.position_mm, np.radians(tolerance.orientation_deg)
        q = inst.clamp(np.asarray(q_start, dtype=np.float64))
        path = [q]
        best_index, best_cost, since_progress = 0, np.inf, 0
        start_errors = (np.nan, np.nan)
        for iteration in range(cfg.max_iterations + 1):
            tips, jacs = inst.fk_and_jacobian(q[None])
            e = pose_error(tips[0], target2base)
            pos, rot = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
            if iteration == 0:
                start_errors = error_norms(e)
            cost = float(np.linalg.norm(e * weights))
            if cost < best_cost * (1.0 - cfg.stall_relative):
                since_progress = 0
            else:
                since_progress += 1
            if cost < best_cost:
                best_index, best_cost = iteration, cost
            if (pos <= tol_pos and (rot <= tol_rot or goal == "position")) or since_progress >= cfg.stall_iterations:
                break
            if iteration == cfg.max_iterations or not np.isfinite(cost):
                break
            jw = jacs[0] * weights[:, None]
            dq = jw.T @ np.linalg.solve(jw @ jw.T + damping, e * weights)
            q = inst.clamp(q + dq)
            path.append(q)
        best = np.array(path[: best_index + 1])
        return finish(inst, self.name, best, target2base, tolerance, len(path) - 1, start_errors, goal=goal)

    def _priority(self, target2base: Array, q_start: Array, tolerance: Tolerance) -> SolveResult:
        """Task-priority damped least squares (Nakamura; Chiaverini's damped form): each step the position's DLS
        step, plus the orientation's in the null space of the position's Jacobian,
        ``Δq = J_p⁺e_p + N·(J_r N)⁺(e_r − J_r J_p⁺e_p)``, ``N = I − J_p⁺J_p``, both inverses damped (λ in mm, and
        λ over ``orientation_weight`` in rad), then ``q ← clamp(q + Δq)``. The best configuration seen: the
        least orientation error among those with the position within the tolerance, else the least position
        error; it stops once both are within the tolerance or after ``stall_iterations`` without progress."""
        inst, cfg = self.instrument, self.config
        tol_pos, tol_rot = tolerance.position_mm, np.radians(tolerance.orientation_deg)
        lam_p, lam_r = cfg.damping**2 * np.eye(3), (cfg.damping / cfg.orientation_weight) ** 2 * np.eye(3)
        q = inst.clamp(np.asarray(q_start, dtype=np.float64))
        path = [q]
        best_index, best_key, since_progress = 0, (np.inf, np.inf), 0
        start_errors = (np.nan, np.nan)
        for iteration in range(cfg.max_iterations + 1):
            tips, jacs = inst.fk_and_jacobian(q[None])
            e = pose_error(tips[0], target2base)
            pos, rot = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if iteration == 0:
                start_errors = error_norms(e)
            key = (0.0, rot) if pos <= tol_pos else (pos, np.inf)
            progress = key[0] < best_key[0] * (1.0 - cfg.stall_relative) or (
                key[0] == best_key[0] and key[1] < best_key[1] * (1.0 - cfg.stall_relative))
            since_progress = 0 if progress else since_progress + 1
            if key < best_key:
                best_index, best_key = iteration, key
            if (pos <= tol_pos and rot <= tol_rot) or since_progress >= cfg.stall_iterations:
                break
            if iteration == cfg.max_iterations or not np.isfinite(pos + rot):
                break
            jp, jr = jacs[0][:3], jacs[0][3:]
            jp_pinv = jp.T @ np.linalg.inv(jp @ jp.T + lam_p)
            d1 = jp_pinv @ e[:3]
            null = np.eye(inst.dof) - jp_pinv @ jp
            jrn = jr @ null
            d2 = jrn.T @ np.linalg.solve(jrn @ jrn.T + lam_r, e[3:] - jr @ d1)
            q = inst.clamp(q + d1 + null @ d2)
            path.append(q)
        best = np.array(path[: best_index + 1])
        return finish(inst, self.name, best, target2base, tolerance, len(path) - 1, start_errors,
                      goal="position_priority")
