"""The policy solve loop, fused: one compiled kernel and one onnxruntime call per step.

The plain loop (:meth:`service.solvers.policy.PolicySolver.solve_reference`) spends most of its time in
numpy's per-call overhead on 4×4 matrices: a forward kinematics, a pose error, an observation and a step
are some sixty small numpy calls per policy step. Here the same arithmetic, in the same order, runs in
:func:`service.core.kernels._advance` (step → clamp → measure → reach check → best-effort bookkeeping →
next observation, written straight into the buffer onnxruntime reads), and the actor runs through a
pre-bound ``IOBinding`` (no allocation per call). The results are the plain loop's bit for bit
(``tests/test_policy_solver.py``, 1,000 targets).
"""

from __future__ import annotations

import numpy as np

from service.core.formulation import Formulation, step_sizes
from service.core.kernels import S_BEST_INDEX, S_BEST_POS, S_BEST_ROT, _advance, _errors_of, _start, chain_constants
from service.core.kinematics import Array, Instrument


class FusedLoop:
    """The policy loop for one instrument and one formulation, with buffers bound to an onnxruntime session."""

    def __init__(self, instrument: Instrument, formulation: Formulation, session: object) -> None:
        self.instrument, self.formulation = instrument, formulation
        k = chain_constants(instrument)
        self._chain = (k["constant"], k["theta"], k["d"], k["two_r"], k["theta_off"], k["prismatic"],
                       float(k["tool_length"][0]))
        self._lower, self._upper = k["lower"], k["upper"]
        self._eps = step_sizes(formulation, instrument)
        f = formulation
        self._params = np.array([f.step_scale_position_mm, f.step_scale_orientation_deg, float(f.adaptive_step),
                                 float(f.gain_action), f.gain_min, float(f.on_goal_num), f.best_effort_norm,
                                 f.cancellation_scale or 0.0])
        self.obs = np.zeros((1, f.observation_size), dtype=np.float32)
        self.action = np.zeros((1, f.action_size(instrument)), dtype=np.float32)
        import onnxruntime as ort

        assert isinstance(session, ort.InferenceSession)
        self._session = session
        self._binding = session.io_binding()
        inp, out = session.get_inputs()[0].name, session.get_outputs()[0].name
        self._binding.bind_cpu_input(inp, self.obs)
        self._binding.bind_output(out, "cpu", 0, np.float32, list(self.action.shape), self.action.ctypes.data)
        self._e = np.zeros(6)
        self._state = np.zeros(9)
        self.path = np.empty((f.max_steps + 1, instrument.dof))

    def errors(self, q: Array, base2target: Array) -> tuple[float, float]:
        """Position error (mm) and orientation error (deg) of ``q`` against the target, compiled."""
        return _errors_of(np.asarray(q, dtype=np.float64), np.ascontiguousarray(base2target, dtype=np.float64),
                          *self._chain)

    def run(self, base2target: Array, q_start: Array, tols: Array) -> tuple[Array, int, tuple[float, float]]:
        """The path (best-effort or reached configuration last), steps taken, its errors (mm, deg).

        :param tols: reach tolerance (mm, deg), observed tolerance (mm, deg), the scales of the relative
            error (mm, deg; :func:`service.core.formulation.error_scales`) at the reach tolerance (the
            best-effort pick), then at the observed one (the ``descent`` observation).
        """
        target = np.ascontiguousarray(base2target, dtype=np.float64)
        q = np.array(q_start, dtype=np.float64)
        self.path[0] = q
        _start(q, target, *self._chain, self._lower, self._upper, self._eps, tols, self.formulation.best_effort_norm,
               self._e, self.obs, self._state)
        steps = 0
        run = self._session.run_with_iobinding
        for steps in range(1, self.formulation.max_steps + 1):
            run(self._binding)
            if _advance(steps, q, self.action, target, *self._chain, self._lower, self._upper, self._eps,
                        self._params, tols, self._e, self.obs, self.path, self._state):
                break
        best = int(self._state[S_BEST_INDEX])
        return self.path[: best + 1].copy(), steps, (float(self._state[S_BEST_POS]), float(self._state[S_BEST_ROT]))
