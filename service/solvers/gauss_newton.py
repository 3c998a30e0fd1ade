"""The compiled numerical peer: bounded damped Gauss-Newton from the request's start, in numba.

What an IK engineer would pick against a learned solver: the analytic Jacobian, damped normal equations
``Δq = (JᵀWJ + λ²I)⁻¹JᵀWe`` with DLS's weighting (``weight_mm_per_rad`` on the rotation rows), a joint at
an active limit held, each step clamped to the limits and halved until the weighted error falls; stop
once both errors are within the request's tolerance, or when no step lowers the error (a best effort,
the bounded optimum of DLS's measure). It is the polish's kernel (:mod:`service.core.kernels.polish`) run
from the start instead of from the policy's answer.

Its path is the start and the answer only: a Gauss-Newton step can be long, and the service commands a
policy's path whose steps are bounded. It is a peer for ``endo-ik eval`` and ``endo-ik bench``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from service.core.formulation import Formulation, command_steps
from service.core.goals import GOALS, Goal
from service.core.kernels.goals import LEAST_MOTION_ITERATIONS, least_motion, position_goal, position_priority
from service.core.kernels.kinematics import pose_errors
from service.core.kernels.layout import chain_array
from service.core.kernels.polish import polish
from service.core.kinematics import Array, Instrument
from service.core.types import Prefer
from service.solvers.preference import Preferences
from service.solvers.restarts import restart_starts
from service.solvers.result import SolveResult, Tolerance, finish


@dataclass(frozen=True)
class GaussNewtonConfig:
    """:param weight_mm_per_rad: mm of position error that weigh as much as 1 rad of orientation error (DLS's).
    :param damping: λ of the damped step (mm). :param max_iterations: iteration cap.
    :param tolerance: the default reach tolerance (a request's own replaces it).
    :param pose_restarts: a pose it does not reach from the request's start is tried again from this many other
        starts (:func:`~service.solvers.restarts.restart_starts`, as the policy's restarts; 0: single start,
        the default peer)."""

    weight_mm_per_rad: float = 10.0
    damping: float = 1e-3
    max_iterations: int = 100
    tolerance: Tolerance = field(default_factory=Tolerance)
    pose_restarts: int = 0

    def __post_init__(self) -> None:
        for name in ("weight_mm_per_rad", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"GaussNewtonConfig.{name}: expected a positive finite number, got {value!r}")
        if self.max_iterations < 1:
            raise ValueError(f"GaussNewtonConfig.max_iterations: expected at least 1, got {self.max_iterations!r}")


class GaussNewtonSolver:
    """Bounded damped Gauss-Newton, compiled (numba), from the request's start."""

    name = "gn"

    def __init__(self, instrument: Instrument | None = None, config: GaussNewtonConfig | None = None) -> None:
        self.instrument = instrument or Instrument.default()
        self.config = config or GaussNewtonConfig()
        self.chain = chain_array(self.instrument)
        # its path is the start and the answer: a preference's move goes on in steps of the shipped formulation's
        self.preferences = Preferences(self.instrument, command_steps(Formulation(), self.instrument))

    @property
    def tolerance(self) -> Tolerance:
        return self.config.tolerance

    goals: tuple[Goal, ...] = GOALS
    restarts = 4  # a goal below a pose, stuck against the limits: from the middle of the range, then seeded draws

    def _starts(self, start: Array, goal: Goal) -> Iterator[Array]:
        """The request's start, then restarts, as TRAC-IK does: for the goals below a pose always (the position can
        be stuck against the limits where a pose's six constraints are not), for a pose the ``pose_restarts`` the
        config asks for (none by default)."""
        yield start
        inst = self.instrument
        if goal == "pose":  # restarts only where asked for, from the policy's restart starts
            yield from restart_starts(inst, self.config.pose_restarts)
            return
        yield 0.5 * (inst.lower + inst.upper)
        rng = np.random.default_rng(0)
        for _ in range(self.restarts - 1):
            yield inst.random_q(rng)

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose", prefer: Prefer | None = None) -> SolveResult:
        """Solve for ``target2base`` ``(4, 4)`` from ``q_start`` ``(J,)``; ``steps`` counts iterations.

        ``goal`` (:mod:`service.core.goals`): ``pose`` (DLS's weighting), ``position`` (the least joint motion,
        joints scaled by their range, that puts the position within the tolerance) or ``position_priority``
        (that, then the orientation as close as it gets with the position held). ``prefer``: a reached answer
        finished as the policy's are (:class:`~service.solvers.preference.Preferences`).
        """
        r = self._solved(target2base, q_start, tolerance, goal)
        if prefer is None or prefer == "any":
            return r
        return self.preferences.finish(r, target2base, r.path[0], tolerance or self.config.tolerance, prefer)

    def _solved(self, target2base: Array, q_start: Array, tolerance: Tolerance | None, goal: Goal) -> SolveResult:
        """:meth:`solve` before the preference."""
        c, tol = self.config, tolerance or self.config.tolerance
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        start = self.instrument.clamp(np.asarray(q_start, dtype=np.float64))
        start_errors = pose_errors(start, target, self.chain)
        stop_rad = math.radians(tol.orientation_deg)
        iterations = 0
        best_q, best_errors = start, start_errors
        for attempt, q0 in enumerate(self._starts(start, goal)):
            q = q0.copy()
            if goal == "position":  # the position reached, then as little motion from the start as it allows
                iterations += position_goal(q, target, self.chain, c.damping, c.max_iterations, tol.position_mm)
                iterations += least_motion(q, start, target, self.chain, c.damping, LEAST_MOTION_ITERATIONS,
                                           tol.position_mm)
            elif goal == "position_priority":  # the position first, then the orientation with it held
                iterations += position_goal(q, target, self.chain, c.damping, c.max_iterations,
                                            0.5 * tol.position_mm)
                iterations += position_priority(q, target, self.chain, c.damping, c.max_iterations,
                                                tol.position_mm, stop_rad)
            else:
                iterations += polish(q, target, self.chain, c.weight_mm_per_rad, 2.0, c.damping, c.max_iterations,
                                     tol.position_mm, stop_rad)
            errors = pose_errors(q, target, self.chain)
            if goal == "pose":  # reached, else the lowest of DLS's measure
                if attempt == 0 or _pose_cost(errors, c.weight_mm_per_rad) < _pose_cost(best_errors,
                                                                                       c.weight_mm_per_rad):
                    best_q, best_errors = q, errors
                if best_errors[0] <= tol.position_mm and best_errors[1] <= tol.orientation_deg:
                    break
                continue
            if attempt == 0 or errors[0] < best_errors[0]:
                best_q, best_errors = q, errors
            if best_errors[0] <= tol.position_mm:
                break
        q, errors = best_q, best_errors
        return finish(self.instrument, self.name, np.stack([start, q]), target2base, tol, int(iterations),
                      start_errors, errors, goal)


def _pose_cost(errors: tuple[float, float], weight_mm_per_rad: float) -> float:
    """DLS's measure of a pose's errors (mm, deg): ``hypot(e_p, w·e_r)``, ``e_r`` in rad."""
    return math.hypot(errors[0], weight_mm_per_rad * math.radians(errors[1]))
