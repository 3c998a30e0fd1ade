"""IK solvers: the result they share, the interface they implement, and the paper's DLS baseline.

Every solver answers ``solve(base2target, q_start) -> SolveResult`` and keeps every configuration
it visits inside the joint limits. Status values:

- ``reached``: position and orientation errors within the solver's tolerance;
- ``unreachable``: the budget ran out or the solver stalled; ``q`` is the best effort within limits;
- ``failed``: the solver produced no usable configuration (a non-finite value); ``q`` is the start.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from service.formulation import (
    Formulation,
    error_scales,
    measure,
    observe,
    relative_error,
    step,
    step_sizes,
    update_on_goal,
)
from service.fused import FusedLoop, PolishConfig, Polisher
from service.kinematics import Array, Instrument, pose_error

Status = Literal["reached", "unreachable", "failed"]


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

    def holds(self, position_error_mm: float, orientation_error_deg: float) -> bool:
        return position_error_mm <= self.position_mm and orientation_error_deg <= self.orientation_deg


@dataclass(frozen=True)
class SolveResult:
    """What a solver returns.

    :param status: ``reached``, ``unreachable`` or ``failed`` (see the module docstring).
    :param q: final joint vector ``(5,)``: mm, then rad.
    :param path: every configuration visited, start first, ``(steps + 1, 5)``.
    :param steps: iterations (policy steps or DLS iterations) taken.
    :param position_error_mm: final tip position error, mm.
    :param orientation_error_deg: final tip orientation error, degrees.
    :param solver: the solver's name (``dls``, ``policy``…).
    """

    status: Status
    q: Array
    path: Array
    steps: int
    position_error_mm: float
    orientation_error_deg: float
    solver: str
    info: dict[str, float] = field(default_factory=dict)


class Solver(Protocol):
    """What the evaluation harness, the benchmark and the service need of an IK solver."""

    name: str
    instrument: Instrument

    def solve(self, base2target: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        """Solve for the tip pose ``base2target`` ``(4, 4)`` from ``q_start`` ``(5,)`` inside the limits.

        ``tolerance`` (default: the solver's own) decides when to stop and whether the result is ``reached``.
        """
        ...


def finish(
    instrument: Instrument, name: str, path: Array, base2target: Array, tolerance: Tolerance, steps: int,
    errors: tuple[float, float] | None = None,
) -> SolveResult:
    """The :class:`SolveResult` for a path whose last row is the answer: errors measured, status decided.

    Shared by every solver, so that "reached" means the same thing whichever produced it. ``errors``
    (mm, deg) of the last row, when the caller measured them with the same kinematics, spare a repeat.
    """
    if not np.all(np.isfinite(path)):
        start = path[:1].copy()
        pos, ori = _errors(instrument, start[0], base2target)
        return SolveResult("failed", start[0].copy(), start, steps, pos, ori, name)
    q = path[-1]
    pos, ori = errors if errors is not None else _errors(instrument, q, base2target)
    status: Status = "reached" if tolerance.holds(pos, ori) else "unreachable"
    return SolveResult(status, q.copy(), path, steps, pos, ori, name)


def _errors(instrument: Instrument, q: Array, base2target: Array) -> tuple[float, float]:
    """Position error (mm) and orientation error (deg) of ``q`` (5,), one forward kinematics."""
    e = pose_error(instrument.fk_batch(q[None])[0], base2target)
    # products, not ``** 2``: numpy's float64 power is not the correctly rounded square on every CPU
    position = float(np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]))
    return position, float(np.degrees(np.sqrt(e[3] * e[3] + e[4] * e[4] + e[5] * e[5])))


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

    def solve(self, base2target: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        inst, cfg = self.instrument, self.config
        tolerance = tolerance or cfg.tolerance
        weights = np.array([1.0, 1.0, 1.0, cfg.orientation_weight, cfg.orientation_weight, cfg.orientation_weight])
        damping = cfg.damping**2 * np.eye(6)
        tol_pos, tol_rot = tolerance.position_mm, np.radians(tolerance.orientation_deg)
        q = inst.clamp(np.asarray(q_start, dtype=np.float64))
        path = [q]
        best_index, best_cost, since_progress = 0, np.inf, 0
        for iteration in range(cfg.max_iterations + 1):
            tips, jacs = inst.fk_and_jacobian(q[None])
            e = pose_error(tips[0], base2target)
            pos, rot = np.linalg.norm(e[:3]), np.linalg.norm(e[3:])
            cost = float(np.linalg.norm(e * weights))
            if cost < best_cost * (1.0 - cfg.stall_relative):
                since_progress = 0
            else:
                since_progress += 1
            if cost < best_cost:
                best_index, best_cost = iteration, cost
            if (pos <= tol_pos and rot <= tol_rot) or since_progress >= cfg.stall_iterations:
                break
            if iteration == cfg.max_iterations or not np.isfinite(cost):
                break
            jw = jacs[0] * weights[:, None]
            dq = jw.T @ np.linalg.solve(jw @ jw.T + damping, e * weights)
            q = inst.clamp(q + dq)
            path.append(q)
        best = np.array(path[: best_index + 1])
        return finish(inst, self.name, best, base2target, tolerance, steps=len(path) - 1)


class PolicySolver:
    """The learned policy, iterated: observation → action → step → clamp → reach check.

    The loop is the training environment's, from the same functions (:mod:`service.formulation`):
    reached when on goal for ``on_goal_num`` consecutive steps, else after ``max_steps`` the best
    configuration of the path (lowest tolerance-relative error) is the best effort.

    :param policy: ``obs (1, D) float32 -> action (1, 5)``, deterministic.
    :param formulation: the observation and step the policy was trained with.
    :param model_id: names the model in results.

    The policy is always shown the tolerance it finished training at (it converges fastest there; a
    looser one in its observation was measured to slow it down); a request's own tolerance decides
    when the loop stops and whether the result is ``reached``.
    """

    name = "policy"

    def __init__(
        self, policy: Callable[[np.ndarray], Array], formulation: Formulation,
        instrument: Instrument | None = None, model_id: str = "policy",
        fused: FusedLoop | None = None, polish: Polisher | None = None,
    ) -> None:
        self.policy, self.formulation = policy, formulation
        self.instrument = instrument or Instrument.default()
        self.model_id = model_id
        self.tolerance = Tolerance(formulation.goal_size_mm, formulation.goal_rot_deg)
        self.fused, self.polisher = fused, polish
        self.name = "policy+polish" if polish is not None else "policy"

    @classmethod
    def load(cls, path: str | Path | None = None, instrument: Instrument | None = None, fused: bool = True,
             polish: PolishConfig | None = None) -> PolicySolver:
        """The ONNX policy at ``path`` (default: the shipped model) for ``instrument`` (default: Table I).

        :param fused: run the compiled loop (:mod:`service.fused`, the service's path); else the plain one.
        :param polish: polish reached configurations (opt-in; results then say ``policy+polish``).
        """
        from service.policy_model import OnnxPolicy

        instrument = instrument or Instrument.default()
        model = OnnxPolicy.load(path, instrument)
        loop = FusedLoop(instrument, model.formulation, model.session) if fused else None
        polisher = Polisher(instrument, polish) if polish is not None else None
        return cls(model, model.formulation, instrument, model.info.model_id, loop, polisher)

    def errors(self, q: Array, base2target: Array) -> tuple[float, float]:
        """Position (mm) and orientation (deg) error of ``q`` (5,): the compiled kernels when fused."""
        if self.fused is not None:
            return self.fused.errors(q, base2target)
        return _errors(self.instrument, np.asarray(q, dtype=np.float64), base2target)

    def _tolerances(self, tolerance: Tolerance) -> tuple[float, ...]:
        """The reach tolerance (mm, deg), the one the policy is shown (its own), then the relative error's
        scales (mm, deg) at each: the best effort is ranked at the first, the policy observes the second."""
        form = self.formulation
        s_p, s_r = error_scales(form, tolerance.position_mm, tolerance.orientation_deg)
        o_p, o_r = error_scales(form, form.goal_size_mm, form.goal_rot_deg)
        return (tolerance.position_mm, tolerance.orientation_deg, form.goal_size_mm, form.goal_rot_deg,
                float(s_p), float(s_r), float(o_p), float(o_r))

    def solve(self, base2target: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        tolerance = tolerance or self.tolerance
        if self.fused is None:
            result = self.solve_reference(base2target, q_start, tolerance)
        else:
            q0 = self.instrument.clamp(np.asarray(q_start, dtype=np.float64))
            path, steps, errors = self.fused.run(base2target, q0, np.array(self._tolerances(tolerance)))
            result = finish(self.instrument, "policy", path, base2target, tolerance, steps=steps, errors=errors)
        if self.polisher is None or result.status == "failed":
            return result
        cap = self.polisher.config.max_iterations if result.status == "reached" else \
            self.polisher.config.best_effort_iterations
        if cap <= 0:
            return result
        return self._polished(result, base2target, tolerance, cap)

    def _polished(self, r: SolveResult, base2target: Array, tolerance: Tolerance, cap: int) -> SolveResult:
        """``r`` polished; the path goes on from the policy's answer in steps no larger than the policy's."""
        assert self.polisher is not None
        measure = None
        if r.status != "reached":  # a best effort: toward the optimum of the measure the policy ranks by
            s_p, s_r = error_scales(self.formulation, self.formulation.goal_size_mm, self.formulation.goal_rot_deg)
            measure = (float(s_p) / float(s_r) * float(np.degrees(1.0)), self.formulation.best_effort_norm)
        q, iterations = self.polisher(base2target, r.q, cap, measure)
        moves = int(np.ceil(np.max(np.abs(q - r.q) / step_sizes(self.formulation, self.instrument))))
        segment = self.instrument.clamp(r.q + np.linspace(0.0, 1.0, max(moves, 1) + 1)[1:, None] * (q - r.q))
        segment[-1] = q
        polished = finish(self.instrument, self.name, np.vstack([r.path, segment]), base2target, tolerance, r.steps)
        info = {"policy_position_error_mm": r.position_error_mm,
                "policy_orientation_error_deg": r.orientation_error_deg, "polish_iterations": float(iterations)}
        return SolveResult(polished.status, polished.q, polished.path, r.steps, polished.position_error_mm,
                           polished.orientation_error_deg, self.name, info)

    def solve_reference(self, base2target: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        """The plain loop (numpy and onnxruntime per stage): the definition the fused loop keeps."""
        return self.solve_batch(np.asarray(base2target)[None], np.asarray(q_start)[None], tolerance)[0]

    def solve_batch(
        self, base2targets: Array, q_starts: Array, tolerance: Tolerance | None = None
    ) -> list[SolveResult]:
        """Solve ``N`` targets ``(N, 4, 4)`` from ``q_starts`` ``(N, 5)`` in lockstep: one policy call per step.

        Each row follows the single loop exactly; a row that has reached stops moving and is not counted on.
        """
        form, inst = self.formulation, self.instrument
        tolerance = tolerance or self.tolerance
        tol_p, tol_r, seen_p, seen_r = self._tolerances(tolerance)[:4]
        n = len(base2targets)
        q = inst.clamp(np.asarray(q_starts, dtype=np.float64))
        m = measure(inst, q, base2targets)
        paths = np.empty((form.max_steps + 1, n, inst.dof))
        paths[0] = q
        count = np.zeros(n, dtype=np.int64)
        best_rho = relative_error(form, m, tol_p, tol_r)
        best_index = np.zeros(n, dtype=np.int64)
        steps = np.zeros(n, dtype=np.int64)
        active = np.ones(n, dtype=bool)
        for k in range(1, form.max_steps + 1):
            action = self.policy(observe(form, inst, q, m, seen_p, seen_r))
            q = np.where(active[:, None], step(form, inst, q, action, m), q)
            m = measure(inst, q, base2targets)
            paths[k] = q
            count = np.where(active, update_on_goal(count, m.on_goal(tol_p, tol_r)), count)
            rho = relative_error(form, m, tol_p, tol_r)
            better = active & (rho < best_rho)
            best_rho, best_index = np.where(better, rho, best_rho), np.where(better, k, best_index)
            reached = active & (count >= form.on_goal_num)
            best_index = np.where(reached, k, best_index)
            steps = np.where(active, k, steps)
            active &= ~reached
            if not active.any():
                break
        return [finish(inst, "policy", paths[: best_index[i] + 1, i], base2targets[i], tolerance, steps=int(steps[i]))
                for i in range(n)]
