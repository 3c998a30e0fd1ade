"""Which solution a solve answers where its goal leaves the instrument freedom (:mod:`service.core.goals`:
``nearest``, ``smooth``, ``any``): a reached answer moved, with the goal held within the request's tolerance and
every joint inside its limits, to the least of the preference's cost (the null-space finish,
:func:`service.core.kernels.goals.prefer`). Every solver that serves a preference finishes with it (the policy, the
Gauss-Newton peer), so that the two are compared on the same answers."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from service.core.goals import GOAL_ROWS, freedom, limit_margin, margin_bounds, preference_terms
from service.core.kernels.goals import PREFER_ITERATIONS
from service.core.kernels.goals import approach as approach_kernel
from service.core.kernels.goals import prefer as prefer_kernel
from service.core.kernels.kinematics import pose_errors as compiled_pose_errors
from service.core.kernels.layout import chain_array
from service.core.kernels.loop import interpolate_path
from service.core.kinematics import Instrument
from service.core.structure import bending_joints
from service.core.types import Array, Prefer
from service.solvers.result import SolveResult, Tolerance, finish

PREFER_DAMPING = 1e-3  # λ of the null-space step's damped inverse (range-scaled joints)
APPROACH_ITERATIONS = 12  # the start's least-motion steps to the goal (from a stream's last answer: 1 or 2)
APPROACH_HOLD = 0.01  # ... until within this share of the tolerance (near exact: the next target starts from there)


class Preferences:
    """A solver's finish by a preference on ``instrument``: its chain for the kernel, which joints bend (the
    smooth cost's weights), and ``bounds``, the largest move per joint between two commanded points (the path goes
    on from the solve's answer in such steps)."""

    def __init__(self, instrument: Instrument, bounds: Array) -> None:
        self.instrument, self.bounds = instrument, np.asarray(bounds, dtype=np.float64)
        self.chain = chain_array(instrument)
        self.bends = bending_joints(instrument)
        self._margin = margin_bounds(instrument.lower, instrument.upper)  # the parts of each solve's terms made once
        self._inverse_range = 1.0 / (instrument.upper - instrument.lower)

    def applies(self, r: SolveResult, prefer: Prefer | None, tolerance: Tolerance) -> bool:
        """Whether the preference chooses among ``r``'s solutions: it names a cost, ``r`` is reached and its goal
        leaves freedom (:func:`~service.core.goals.freedom`; position priority only where its orientation is
        within the tolerance too: the pose met, else it is as close as the instrument allows and nothing is left)."""
        if prefer in (None, "any") or r.status != "reached" or freedom(r.goal, self.instrument.dof) == 0:
            return False
        return r.goal != "position_priority" or r.orientation_error_deg <= tolerance.orientation_deg

    def finish(self, r: SolveResult, target2base: Array, q_start: Array, tolerance: Tolerance,
               prefer: Prefer | None) -> SolveResult:
        """``r`` moved to the preferred configuration (the path gone on to it in bounded steps; ``info`` with
        ``prefer_iterations``, 0 where the answer was already the least: its presence says the preference was
        applied), or ``r`` itself where the preference does not apply (:meth:`applies`).

        ``nearest`` goes from the start, not from the solver's answer, wherever the start's least-motion steps reach
        the goal (:func:`~service.core.kernels.goals.approach`, to within :data:`APPROACH_HOLD` of the tolerance;
        ``info["prefer_from_start"]`` 1): the least motion to first order, and continuous along a stream of
        targets, where the solver's answer lies anywhere within the tolerance and on any branch of the self-motion
        (a 1 kHz stream on held-out 8-joint chains moved a joint up to 185 times the path's own step that way:
        ``experiments/prefer_eval.py``). The null-space finish then lowers the cost from there."""
        if not self.applies(r, prefer, tolerance):
            return r
        assert prefer is not None and prefer != "any"
        if r.goal == "position" and prefer == "nearest":  # the position goal's least-motion finish is nearest
            return replace(r, info={**r.info, "prefer_iterations": 0.0})
        inst = self.instrument
        ref, w = preference_terms(prefer, q_start, inst.lower, inst.upper, self.bends, self._inverse_range)
        soft = limit_margin(q_start, inst.lower, inst.upper, self._margin)
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        rows, stop_rad = GOAL_ROWS[r.goal], math.radians(tolerance.orientation_deg)
        ref = np.ascontiguousarray(ref)

        def lowered(q: Array) -> int:  # q moved in place to the least cost near it; the iterations kept
            return int(prefer_kernel(q, ref, w, soft, target, self.chain, rows, PREFER_DAMPING, PREFER_ITERATIONS,
                                     tolerance.position_mm, stop_rad))

        origin, q, kept = r.path, np.array(r.q, dtype=np.float64), 0
        if prefer == "nearest":  # the start itself brought to the goal by the least motion, where that reaches
            moved = np.array(q_start, dtype=np.float64)
            if approach_kernel(moved, target, self.chain, rows, PREFER_DAMPING, APPROACH_ITERATIONS,
                               tolerance.position_mm, stop_rad, APPROACH_HOLD):
                origin, q, kept = np.asarray(q_start, dtype=np.float64)[None], moved, 1
        n = kept + lowered(q)
        if n == 0:
            return replace(r, info={**r.info, "prefer_iterations": 0.0})
        ends = np.empty((2, q.shape[0]))  # the move from where the path was to the preferred answer
        ends[0], ends[1] = origin[-1], q
        segment = interpolate_path(ends, self.bounds)[1:]
        done = finish(inst, r.solver, np.concatenate((origin, segment)), target2base, tolerance, r.steps,
                      (r.start_position_error_mm, r.start_orientation_error_deg),
                      compiled_pose_errors(q, target, self.chain),
                      r.goal)
        if done.status != "reached":  # held within the tolerance by the kernel's twin: never seen, never kept
            return r
        return replace(done, info={**r.info, "prefer_iterations": float(n),
                                   "prefer_from_start": float(kept)})
