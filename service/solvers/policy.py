"""The learned policy, iterated: the solver the service runs (fused) and its plain reference loop."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from service.core.formulation import (
    Formulation,
    error_scales,
    measure,
    observe,
    relative_error,
    step,
    step_sizes,
    tolerance_array,
    update_on_goal,
)
from service.core.kernels import T_REACH_DEG, T_REACH_MM, T_SHOWN_DEG, T_SHOWN_MM
from service.core.kinematics import Array, Instrument
from service.solvers.fused import FusedLoop
from service.solvers.polish import PolishConfig, Polisher
from service.solvers.result import SolveResult, Tolerance, error_norms, finish


class PolicySolver:
    """The learned policy, iterated: observation → action → step → clamp → reach check.

    The loop is the training environment's, from the same functions (:mod:`service.core.formulation`):
    reached when on goal for ``on_goal_num`` consecutive steps, else after ``max_steps`` the best
    configuration of the path (lowest tolerance-relative error) is the best effort.

    :param policy: ``obs (N, D) float32 -> action (N, J or J + 1)``, deterministic.
    :param formulation: the observation and step the policy was trained with.
    :param model_id: names the model in results.
    :param goals: the goals the model solves (its metadata ``endo_ik.goals``; a model without it: ``pose``).

    The policy is always shown the tolerance it finished training at (it converges fastest there; a
    looser one in its observation was measured to slow it down); a request's own tolerance decides
    when the loop stops and whether the result is ``reached``.
    """

    name = "policy"

    def __init__(
        self, policy: Callable[[np.ndarray], Array], formulation: Formulation,
        instrument: Instrument | None = None, model_id: str = "policy",
        fused: FusedLoop | None = None, polish: Polisher | None = None, goals: tuple[str, ...] = ("pose",),
    ) -> None:
        self.policy, self.formulation = policy, formulation
        self.goals = goals  # what the model solves (service.core.goals); a request for another is refused
        self.instrument = instrument or Instrument.default()
        self.model_id = model_id
        self.tolerance = Tolerance(formulation.goal_size_mm, formulation.goal_rot_deg)
        self.fused, self.polisher = fused, polish
        self.name = "policy+polish" if polish is not None else "policy"

    @classmethod
    def load(cls, path: str | Path | None = None, instrument: Instrument | None = None, fused: bool = True,
             polish: PolishConfig | None = None) -> PolicySolver:
        """The ONNX policy at ``path`` (default: the shipped model) for ``instrument`` (default: Table I).

        :param fused: run the compiled loop (:mod:`service.solvers.fused`, the service's path); else the plain one.
        :param polish: polish reached configurations (opt-in; results then say ``policy+polish``).
        """
        from service.solvers.onnx_policy import OnnxPolicy

        instrument = instrument or Instrument.default()
        model = OnnxPolicy.load(path, instrument)
        loop = FusedLoop(instrument, model.formulation, model.session) if fused else None
        polisher = Polisher(instrument, polish) if polish is not None else None
        return cls(model, model.formulation, instrument, model.info.model_id, loop, polisher, model.info.goals)

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        tolerance = tolerance or self.tolerance
        if self.fused is None:
            result = self.solve_reference(target2base, q_start, tolerance)
        else:
            q0 = self.instrument.clamp(np.asarray(q_start, dtype=np.float64))
            tols = tolerance_array(self.formulation, tolerance.position_mm, tolerance.orientation_deg)
            path, steps, errors, start_errors = self.fused.run(target2base, q0, tols)
            result = finish(self.instrument, "policy", path, target2base, tolerance, steps, start_errors, errors)
        if self.polisher is None or result.status == "failed":
            return result
        cap = self.polisher.config.max_iterations if result.status == "reached" else \
            self.polisher.config.best_effort_iterations
        if cap <= 0:
            return result
        return self._polished(result, target2base, tolerance, cap)

    def _polished(self, r: SolveResult, target2base: Array, tolerance: Tolerance, cap: int) -> SolveResult:
        """``r`` polished; the path goes on from the policy's answer in steps no larger than the policy's."""
        assert self.polisher is not None
        measure = None
        if r.status != "reached":  # a best effort: toward the optimum of the measure the policy ranks by
            s_p, s_r = error_scales(self.formulation, self.formulation.goal_size_mm, self.formulation.goal_rot_deg)
            measure = (float(s_p) / float(s_r) * float(np.degrees(1.0)), self.formulation.best_effort_norm)
        q, iterations = self.polisher(target2base, r.q, cap, measure)
        moves = int(np.ceil(np.max(np.abs(q - r.q) / step_sizes(self.formulation, self.instrument))))
        segment = self.instrument.clamp(r.q + np.linspace(0.0, 1.0, max(moves, 1) + 1)[1:, None] * (q - r.q))
        segment[-1] = q
        polished = finish(self.instrument, self.name, np.vstack([r.path, segment]), target2base, tolerance, r.steps,
                          (r.start_position_error_mm, r.start_orientation_error_deg))
        info = {"policy_position_error_mm": r.position_error_mm,
                "policy_orientation_error_deg": r.orientation_error_deg, "polish_iterations": float(iterations)}
        return replace(polished, info=info)

    def solve_reference(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None) -> SolveResult:
        """The plain loop (numpy and onnxruntime per stage): the definition the fused loop keeps."""
        return self.solve_batch(np.asarray(target2base)[None], np.asarray(q_start)[None], tolerance)[0]

    def solve_batch(
        self, targets2base: Array, q_starts: Array, tolerance: Tolerance | None = None
    ) -> list[SolveResult]:
        """Solve ``N`` targets ``(N, 4, 4)`` from ``q_starts`` ``(N, J)`` in lockstep: one policy call per step.

        Each row follows the single loop exactly; a row that has reached stops moving and is not counted on.
        """
        form, inst = self.formulation, self.instrument
        tolerance = tolerance or self.tolerance
        tols = tolerance_array(self.formulation, tolerance.position_mm, tolerance.orientation_deg)
        tol_p, tol_r = float(tols[T_REACH_MM]), float(tols[T_REACH_DEG])
        seen_p, seen_r = float(tols[T_SHOWN_MM]), float(tols[T_SHOWN_DEG])
        n = len(targets2base)
        q = inst.clamp(np.asarray(q_starts, dtype=np.float64))
        m = measure(inst, q, targets2base)
        start_errors = [error_norms(m.error[i]) for i in range(n)]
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
            m = measure(inst, q, targets2base)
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
        return [finish(inst, "policy", paths[: best_index[i] + 1, i], targets2base[i], tolerance, int(steps[i]),
                       start_errors[i]) for i in range(n)]
