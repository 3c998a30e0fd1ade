"""The learned policy, iterated: the solver the service runs (the compiled loop, :mod:`service.solvers.fused`), its
plain reference (:mod:`service.solvers.plain_loop`), restarts and the goals' finishes."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np

from service.core.formulation import Formulation, command_steps, error_scales, path_bounds, tolerance_array
from service.core.goals import Goal, joint_motion
from service.core.kernels.goals import LEAST_MOTION_ITERATIONS, least_motion, position_priority
from service.core.kernels.kinematics import pose_errors
from service.core.kernels.layout import chain_array
from service.core.kernels.loop import commanded, interpolate_path
from service.core.kinematics import Array, Instrument
from service.core.policy_step import norm_k
from service.core.types import Prefer
from service.solvers.fused import FusedLoop
from service.solvers.plain_loop import run_plain
from service.solvers.polish import BEST_EFFORTS, PolishConfig, Polisher
from service.solvers.preference import Preferences
from service.solvers.restarts import restart_starts
from service.solvers.result import SolveResult, Tolerance, finish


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
        self.instrument = instrument or Instrument.default()
        self.model_id = model_id
        self.tolerance = Tolerance(formulation.goal_size_mm, formulation.goal_rot_deg)
        self.fused, self.polisher = fused, polish
        # "policy+polish" where reached answers are polished too; a finish of best efforts alone keeps "policy"
        self.name = "policy+polish" if polish is not None and polish.config.max_iterations > 0 else "policy"
        self.own_goals: tuple[Goal, ...] = tuple(goals)  # type: ignore[arg-type]
        self.goal_models: dict[Goal, PolicySolver] = {}  # the goals it lacks, served by another model
        self.chain = chain_array(self.instrument)
        self.finish_config = PolishConfig(max_iterations=100)  # the goal finishes' damping and cap
        self._tolerance_arrays: dict[tuple[float, float], Array] = {}
        self._command_bounds = command_steps(formulation, self.instrument)  # what one command may move a joint
        self._bounds = path_bounds(formulation, self.instrument)  # a policy step needs the points between
        self._restart_starts = restart_starts(self.instrument, formulation.restarts)
        self.preferences = Preferences(self.instrument, self._command_bounds)
        self._step_cost_us: float | None = None  # step_cost_us(), measured once

    @classmethod
    def load(cls, path: str | Path | None = None, instrument: Instrument | None = None, fused: bool = True,
             polish: PolishConfig | None = BEST_EFFORTS, goal_models: Sequence[str | Path] | None = None,
             restarts: int | None = None, check_family: bool = True) -> PolicySolver:
        """The ONNX policy at ``path`` (default: the shipped model) for ``instrument`` (default: Table I).

        :param fused: run the compiled loop (:mod:`service.solvers.fused`, the service's path); else the plain one.
        :param polish: the polish after the loop: by default of best efforts alone (:data:`BEST_EFFORTS`: to
            the bounded optimum of the policy's measure; a reached answer is the policy's); a config that
            polishes reached answers too (``max_iterations`` > 0) names the solver ``policy+polish``; ``None``:
            the policy's answers as they are.
        :param goal_models: models for the goals the first lacks (:meth:`with_goal_models`); default the shipped
            ones whose family covers ``instrument`` (:func:`~service.solvers.onnx_policy.goal_models_for`).
        :param restarts: a best effort's restarts in place of the model's (``formulation.restarts``), for studies.
        :param check_family: refuse an instrument outside the model's family; off only where the instrument is then
            measured before it is served (:mod:`service.solvers.acceptance`) or for studies.
        """
        from service.solvers.onnx_policy import OnnxPolicy, goal_models_for

        instrument = instrument or Instrument.default()
        model = OnnxPolicy.load(path, instrument, check_family)
        form = model.formulation if restarts is None else replace(model.formulation, restarts=restarts)
        loop = FusedLoop(instrument, form, model.session, model.data) if fused else None
        polisher = Polisher(instrument, polish) if polish is not None else None
        solver = cls(model, form, instrument, model.info.model_id, loop, polisher, model.info.goals)
        others = goal_models_for(instrument) if goal_models is None else [Path(p) for p in goal_models]
        loaded = []
        for other in others:
            try:
                loaded.append(cls.load(other, instrument, fused, goal_models=()))
            except FileNotFoundError as err:  # say which model it was: the goal model, not the pose model
                raise FileNotFoundError(f"goal {err}") from None
        return solver.with_goal_models(loaded)

    def step_cost_us(self, goal: Goal = "pose") -> float:
        """What one policy step of ``goal``'s loop costs here, µs (its model's): measured once (the first call, at
        warm-up) on a target beyond reach from the middle of the limits, where the loop runs its whole budget (the
        median of five runs' time per step). A deadline becomes ``deadline_us / step_cost_us`` steps; the number is
        recorded with each request that has one, so replay cuts the same solve at the same step on any machine."""
        if goal not in self.own_goals and goal in self.goal_models:
            return self.goal_models[goal].step_cost_us(goal)
        if self._step_cost_us is None:
            inst = self.instrument
            middle = (inst.lower + inst.upper) / 2
            target = inst.fk(middle).copy()
            target[:3, 3] += 1e3  # a metre away: beyond reach of any instrument the models serve
            per_step = []
            for _ in range(6):
                t0 = time.perf_counter_ns()
                r = self._loop(target, middle, self.tolerance, self.own_goals[0], self.formulation.max_steps)
                per_step.append((time.perf_counter_ns() - t0) / 1e3 / max(r.steps, 1))
            self._step_cost_us = float(np.median(per_step[1:]))
        return self._step_cost_us

    @property
    def goals(self) -> tuple[Goal, ...]:
        """The goals it solves: its model's, then those of the models it serves them with (:meth:`with_goal_models`)."""
        return (*self.own_goals, *(g for g in self.goal_models if g not in self.own_goals))

    def with_goal_models(self, others: list[PolicySolver]) -> PolicySolver:
        """Serve, beside this model's goals, each goal of ``others`` that it lacks with the first that has it
        (a position model beside the pose model: :data:`service.core.formulation.SERVED_GOALS`)."""
        for other in others:
            for goal in other.own_goals:
                if goal not in self.own_goals and goal not in self.goal_models:
                    self.goal_models[goal] = other
        return self

    def model_for(self, goal: Goal) -> str:
        """The id of the model that solves ``goal``."""
        return self.model_id if goal in self.own_goals else self.goal_models[goal].model_id

    def solve(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
              goal: Goal = "pose", max_steps: int | None = None, prefer: Prefer | None = None) -> SolveResult:
        """Solve ``goal`` (:mod:`service.core.goals`) for ``target2base`` ``(4, 4)`` from ``q_start`` ``(J,)``.

        A pose: the loop, then the polish (of a best effort by default). A position: the position model's loop
        (it does not see the orientation), then its least-motion finish. Position priority: that loop, then the
        orientation finish (the orientation as close as the instrument allows with the position held). A finish goes
        on from the policy's answer in steps no larger than the policy's; ``info`` keeps the policy's own errors.

        ``max_steps`` (a request's deadline as a step budget: :meth:`step_cost_us`) bounds the policy steps of the
        loop and its restarts together; an answer not reached when they run out is ``timed_out``, the best
        configuration so far, and is neither restarted nor finished.

        ``prefer`` (:mod:`service.core.goals`; ``None`` or ``any``: none) finishes a reached answer whose goal leaves
        freedom at the preferred configuration (:class:`~service.solvers.preference.Preferences`); a position goal's
        least-motion finish is ``nearest`` already.

        :raises ValueError: for a goal neither its model nor one beside it solves (the decoder refuses those first).
        """
        if goal not in self.own_goals:
            if goal not in self.goal_models:
                raise ValueError(f"goal {goal!r}: model {self.model_id} solves {', '.join(self.goals)} only")
            return self.goal_models[goal].solve(target2base, q_start, tolerance, goal, max_steps, prefer)
        tolerance = tolerance or self.tolerance
        result = self._solved(target2base, q_start, tolerance, goal, max_steps)
        if prefer is None or prefer == "any":
            return result
        return self.preferences.finish(result, target2base, result.path[0], tolerance, prefer)

    def _solved(self, target2base: Array, q_start: Array, tolerance: Tolerance, goal: Goal, max_steps: int | None
                ) -> SolveResult:
        """:meth:`solve` before the preference: the loop, its restarts, and the goal's finish or the polish."""
        budget = None if max_steps is None else max(1, int(max_steps))  # the steps of all attempts together
        cap = self.formulation.max_steps if budget is None else min(self.formulation.max_steps, budget)
        result = self._loop(target2base, q_start, tolerance, goal, cap)
        if result.status == "unreachable" and goal == "pose" and self.formulation.restarts:
            result = self._restarted(result, target2base, tolerance, budget)
        if budget is not None and result.status == "unreachable" and result.steps >= budget:
            return replace(result, status="timed_out")  # cut by the deadline: no finish (it would cost more time)
        if result.status == "failed":
            return result
        if goal != "pose":
            return self._finished(result, target2base, tolerance, goal)
        if self.polisher is None:
            return result
        cap = self.polisher.config.max_iterations if result.status == "reached" else \
            self.polisher.config.best_effort_iterations
        if cap <= 0:
            return result
        return self._polished(result, target2base, tolerance, cap)

    def _loop(self, target2base: Array, q_start: Array, tolerance: Tolerance, goal: Goal, max_steps: int
              ) -> SolveResult:
        """One run of the loop from ``q_start``, at most ``max_steps`` policy steps: the fused one, or the plain one
        without it."""
        if self.fused is None:
            return self.solve_batch(np.asarray(target2base)[None], np.asarray(q_start)[None], tolerance, goal,
                                    max_steps)[0]
        path, steps, errors, start_errors = self.fused.run(target2base, q_start, self._tolerances(tolerance),
                                                           max_steps)
        if self.formulation.goal != "pose":  # the loop's errors lack the orientation it does not measure
            errors, start_errors = self._errors(path[-1], target2base), self._errors(path[0], target2base)
        return finish(self.instrument, "policy", path, target2base, tolerance, steps, start_errors, errors, goal)

    def _restarted(self, first: SolveResult, target2base: Array, tolerance: Tolerance, budget: int | None
                   ) -> SolveResult:
        """A best effort's restarts (``formulation.restarts``, :func:`~service.solvers.restarts.restart_starts`): the
        first attempt that
        reaches, else the best of all by the measure best efforts are ranked by; its path the bounded move from the
        request's start to that attempt's start, then the attempt's; ``steps`` all the attempts' together."""
        f = self.formulation
        s_p, s_r = error_scales(f, tolerance.position_mm, tolerance.orientation_deg)

        def rank(r: SolveResult) -> float:
            return float(norm_k(np.array(r.position_error_mm / float(s_p)),
                                np.array(r.orientation_error_deg / float(s_r)), f.best_effort_norm))

        best, steps = first, first.steps
        for q0 in self._restart_starts:
            if budget is not None and steps >= budget:  # the deadline's steps are spent
                break
            left = self.formulation.max_steps if budget is None else min(self.formulation.max_steps, budget - steps)
            attempt = self._loop(target2base, q0, tolerance, "pose", left)
            steps += attempt.steps
            if attempt.status == "failed":
                continue
            if attempt.status == "reached" or rank(attempt) < rank(best):
                best = attempt
            if best.status == "reached":
                break
        if best is first:
            return replace(first, steps=steps)
        move = interpolate_path(np.stack([first.path[0], best.path[0]]), self._command_bounds)
        path = np.vstack([move, best.path[1:]])
        return replace(best, path=path, steps=steps, start_position_error_mm=first.start_position_error_mm,
                       start_orientation_error_deg=first.start_orientation_error_deg)

    def _finished(self, r: SolveResult, target2base: Array, tolerance: Tolerance, goal: Goal) -> SolveResult:
        """The position model's answer finished for ``goal``: the least motion from the start (position), the
        orientation at the position (position priority), with the position held within the tolerance."""
        q = np.array(r.q, dtype=np.float64)
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        f = self.finish_config
        if goal == "position":
            n = least_motion(q, np.ascontiguousarray(r.path[0]), target, self.chain, f.damping, LEAST_MOTION_ITERATIONS,
                             tolerance.position_mm)
        else:
            n = position_priority(q, target, self.chain, f.damping, f.max_iterations, tolerance.position_mm,
                                  math.radians(f.stop_deg))
        motion = float(joint_motion(r.q, r.path[0], self.instrument.lower, self.instrument.upper))
        return self._extended(r, q, target2base, tolerance,
                              {"finish_iterations": float(n), "policy_joint_motion": motion}, goal)

    def _extended(self, r: SolveResult, q: Array, target2base: Array, tolerance: Tolerance, info: dict[str, float],
                  goal: Goal = "pose") -> SolveResult:
        """``r``'s path gone on to ``q`` in steps no larger than the policy's; ``info`` with the policy's errors."""
        segment = interpolate_path(np.stack([r.q, q]), self._command_bounds)[1:]
        done = finish(self.instrument, self.name, np.vstack([r.path, segment]), target2base, tolerance, r.steps,
                      (r.start_position_error_mm, r.start_orientation_error_deg), self._errors(q, target2base), goal)
        return replace(done, info={"policy_position_error_mm": r.position_error_mm,
                                   "policy_orientation_error_deg": r.orientation_error_deg, **info})

    def _polished(self, r: SolveResult, target2base: Array, tolerance: Tolerance, cap: int) -> SolveResult:
        """``r`` polished; the path goes on from the policy's answer in steps no larger than the policy's."""
        assert self.polisher is not None
        measure = None
        if r.status != "reached":  # a best effort: toward the optimum of the measure the policy ranks by
            s_p, s_r = error_scales(self.formulation, self.formulation.goal_size_mm, self.formulation.goal_rot_deg)
            measure = (float(s_p) / float(s_r) * float(np.degrees(1.0)), self.formulation.best_effort_norm)
        q, iterations = self.polisher(target2base, r.q, cap, measure)
        return self._extended(r, q, target2base, tolerance, {"polish_iterations": float(iterations)})

    def solve_reference(self, target2base: Array, q_start: Array, tolerance: Tolerance | None = None,
                        goal: Goal = "pose") -> SolveResult:
        """The plain loop (numpy and onnxruntime per stage): the definition the fused loop keeps."""
        return self.solve_batch(np.asarray(target2base)[None], np.asarray(q_start)[None], tolerance, goal)[0]

    def solve_batch(
        self, targets2base: Array, q_starts: Array, tolerance: Tolerance | None = None, goal: Goal = "pose",
        max_steps: int | None = None,
    ) -> list[SolveResult]:
        """Solve ``N`` targets ``(N, 4, 4)`` from ``q_starts`` ``(N, J)`` in lockstep: the plain loop
        (:func:`~service.solvers.plain_loop.run_plain`), one policy call per step, each row as the single loop
        (at most ``max_steps`` steps, default the model's)."""
        inst, tolerance = self.instrument, tolerance or self.tolerance
        tols = tolerance_array(self.formulation, tolerance.position_mm, tolerance.orientation_deg)
        run = run_plain(self.policy, self.formulation, inst, targets2base, q_starts, tols, max_steps)
        paths, steps, best_index, start_errors = run.paths, run.steps, run.best_index, run.start_errors
        n = len(targets2base)
        ends: list[tuple[float, float] | None] = [None] * n
        if self.formulation.goal != "pose":  # the loop's errors lack the orientation it does not measure
            start_errors = [self._errors(paths[0, i], targets2base[i]) for i in range(n)]
            ends = [self._errors(paths[best_index[i], i], targets2base[i]) for i in range(n)]
        return [finish(inst, "policy", self._commanded(paths[: best_index[i] + 1, i]), targets2base[i], tolerance,
                       int(steps[i]), start_errors[i], ends[i], goal=goal) for i in range(n)]

    def _tolerances(self, tolerance: Tolerance) -> Array:
        """The loop's tolerance array for ``tolerance`` (:func:`~service.core.formulation.tolerance_array`), made
        once per tolerance: requests mostly carry the same few (the kernels only read it)."""
        key = (tolerance.position_mm, tolerance.orientation_deg)
        tols = self._tolerance_arrays.get(key)
        if tols is None:
            if len(self._tolerance_arrays) >= 64:  # a client that varies it on every request: bounded all the same
                self._tolerance_arrays.clear()
            tols = self._tolerance_arrays[key] = tolerance_array(self.formulation, *key)
        return tols

    def _errors(self, q: Array, target2base: Array) -> tuple[float, float]:
        """Position (mm) and orientation (deg) error of ``q``, compiled
        (:func:`~service.core.kernels.kinematics.pose_errors`)."""
        return pose_errors(np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(target2base,
                                                                                          dtype=np.float64), self.chain)

    def _commanded(self, path: Array) -> Array:
        """The plain loop's path as commanded, as the fused loop's kernel makes it
        (:func:`~service.core.kernels.loop.commanded`: with the points between where a policy step may move a joint
        farther than the command bound)."""
        return commanded(np.ascontiguousarray(path, dtype=np.float64), len(path) - 1, self._bounds)
