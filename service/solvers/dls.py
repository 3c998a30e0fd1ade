"""The paper's baseline: damped least squares (section III.B, Eq. 3), numpy."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core.goals import Goal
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

    goals: tuple[Goal, ...] = ("pose", "position")  # the position goal: the angular rows weigh nothing

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose") -> SolveResult:
        """``goal`` ``pose`` (Eq. 3) or ``position`` (the same iteration with the angular rows weighted 0: the
        position alone, in Eq. 3's minimum-norm steps, unscaled joints)."""
        if goal not in self.goals:
            raise ValueError(f"goal: DLS solves {', '.join(self.goals)} goals, not {goal!r}")
        inst, cfg = self.instrument, self.config
        tolerance = tolerance or cfg.tolerance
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
