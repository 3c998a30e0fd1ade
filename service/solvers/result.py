"""What every IK solver shares: the status, the tolerance, the result, the interface and :func:`finish`.

Every solver answers ``solve(target2base, q_start) -> SolveResult`` and keeps every configuration
it visits inside the joint limits. Status values:

- ``reached``: position and orientation errors within the solver's tolerance;
- ``unreachable``: the budget ran out or the solver stalled; ``q`` is the best effort within limits;
- ``timed_out``: a request's deadline (a step budget) cut the solve short; ``q`` is the best so far within limits;
- ``failed``: the solver produced no usable configuration (a non-finite value); ``q`` is the start.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from service.core.goals import Goal, goal_met
from service.core.kernels.kinematics import all_finite
from service.core.kinematics import Instrument, pose_error
from service.core.types import Array, Status


@dataclass(frozen=True)
class Tolerance:
    """A reach tolerance: both bounds must hold.

    :param position_mm: largest tip position error, mm.
    :param orientation_deg: largest tip orientation error, degrees.
    """

    position_mm: float = 0.01
    orientation_deg: float = 0.01

    def __post_init__(self) -> None:
        for name in ("position_mm", "orientation_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"Tolerance.{name}: expected a positive finite number, got {value!r}")


@dataclass(frozen=True, slots=True)
class SolveResult:
    """What a solver returns.

    :param status: ``reached``, ``unreachable`` or ``failed`` (see the module docstring).
    :param q: final joint vector ``(J,)``: mm, then rad.
    :param path: every configuration visited, start first, ``(steps + 1, J)`` (a best effort: up to its
        best configuration).
    :param steps: iterations (policy steps or DLS iterations) taken.
    :param position_error_mm: final tip position error, mm.
    :param orientation_error_deg: final tip orientation error, degrees.
    :param solver: the solver's name (``dls``, ``policy``…).
    :param start_position_error_mm: tip position error at the start the solver began from (the
        requested start clamped to the limits, ``path[0]``), mm.
    :param start_orientation_error_deg: tip orientation error there, degrees.
    :param info: solver-specific numbers (the polish's: the policy's own errors, its iterations).
    :param goal: the goal solved (:mod:`service.core.goals`); ``reached`` is judged by it.
    """

    status: Status
    q: Array
    path: Array
    steps: int
    position_error_mm: float
    orientation_error_deg: float
    solver: str
    start_position_error_mm: float
    start_orientation_error_deg: float
    info: dict[str, float] = field(default_factory=dict)
    goal: Goal = "pose"


class Solver(Protocol):
    """What the evaluation harness, the benchmark and the service need of an IK solver."""

    name: str
    instrument: Instrument

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose") -> SolveResult:
        """Solve for the tip pose ``target2base`` ``(4, 4)`` from ``q_start`` ``(J,)`` inside the limits.

        ``tolerance`` (default: the solver's own) decides when to stop and whether the result is ``reached``;
        ``goal`` (:mod:`service.core.goals`, one of the solver's ``goals``) what it must meet.
        """
        ...


def finish(
    instrument: Instrument, name: str, path: Array, target2base: Array, tolerance: Tolerance, steps: int,
    start_errors: tuple[float, float], errors: tuple[float, float] | None = None, goal: Goal = "pose",
) -> SolveResult:
    """The :class:`SolveResult` for a path ``(n, J)`` whose first row is the (clamped) start and last row the
    answer: errors measured, status decided.

    Shared by every solver, so that "reached" means the same thing whichever produced it.
    ``start_errors`` (mm, deg) of the first row are measured by the solver as it begins (each does
    anyway); ``errors`` of the last row, when the caller measured them with the same kinematics, spare
    a repeat. A path with a non-finite value fails: the result is its start, with the start's errors.
    """
    start_pos, start_ori = float(start_errors[0]), float(start_errors[1])
    if not all_finite(path):
        start = path[:1].copy()
        return SolveResult("failed", start[0].copy(), start, steps, start_pos, start_ori, name, start_pos, start_ori,
                           goal=goal)
    q = path[-1]
    pos, ori = errors if errors is not None else pose_errors(instrument, q, target2base)
    met = goal_met(goal, pos, ori, tolerance.position_mm, tolerance.orientation_deg)
    status: Status = "reached" if met else "unreachable"
    return SolveResult(status, q.copy(), path, steps, pos, ori, name, start_pos, start_ori, goal=goal)


def pose_errors(instrument: Instrument, q: Array, target2base: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of ``q`` ``(J,)`` against ``target2base`` ``(4, 4)``,
    one forward kinematics: the numpy definition (the compiled one, :func:`service.core.kernels.kinematics.pose_errors`,
    gives the same numbers)."""
    return error_norms(pose_error(instrument.fk_batch(q[None])[0], target2base))


def error_norms(error: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of one pose error ``(6,)``
    (:func:`service.core.kinematics.pose_error`: mm, then a rotation vector in rad)."""
    e = error
    # products, not ``** 2``: numpy's float64 power is not the correctly rounded square on every CPU
    position = float(np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]))
    return position, float(np.degrees(np.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])))
