"""The policy solve loop, fused: one compiled kernel and one onnxruntime call per step.

The plain loop (:meth:`service.solvers.policy.PolicySolver.solve_reference`) spends most of its time in
numpy's per-call overhead on 4×4 matrices: a forward kinematics, a pose error, an observation and a step
are some sixty small numpy calls per policy step. Here the same arithmetic, in the same order, runs in
:func:`service.core.kernels.advance` (step → clamp → measure → reach check → best-effort bookkeeping →
next observation, written straight into the buffer onnxruntime reads), and the actor runs through a
pre-bound ``IOBinding`` (no allocation per call). The results are the plain loop's bit for bit
(``tests/test_policy_solver.py``, 1,000 targets).
"""

from __future__ import annotations

import numpy as np

from service.core.formulation import Formulation, step_params
from service.core.kernels import (
    S_BEST_INDEX,
    S_BEST_POS,
    S_BEST_ROT,
    S_SIZE,
    S_START_POS,
    S_START_ROT,
    chain_array,
)
from service.core.kinematics import Array, Instrument
from service.core.loop_kernels import advance, start

Errors = tuple[float, float]  # position error mm, orientation error deg


class FusedLoop:
    """The policy loop for one instrument and one formulation, with buffers bound to an onnxruntime session.

    Not for concurrent use: the buffers are shared by every :meth:`run`.

    :ivar chain: the instrument for the kernels (:func:`service.core.kernels.chain_array`).
    :ivar params: the formulation's step and observation (:func:`service.core.formulation.step_params`).
    """

    def __init__(self, instrument: Instrument, formulation: Formulation, session: object) -> None:
        self.instrument, self.formulation = instrument, formulation
        self.chain = chain_array(instrument)
        self.params = step_params(formulation, instrument)
        self.obs = np.zeros((1, formulation.observation_width(instrument)), dtype=np.float32)
        self.action = np.zeros((1, formulation.action_size(instrument)), dtype=np.float32)
        import onnxruntime as ort

        assert isinstance(session, ort.InferenceSession)
        self._session = session
        self._binding = session.io_binding()
        inp, out = session.get_inputs()[0].name, session.get_outputs()[0].name
        self._binding.bind_cpu_input(inp, self.obs)
        self._binding.bind_output(out, "cpu", 0, np.float32, list(self.action.shape), self.action.ctypes.data)
        self._e = np.zeros(6)
        self._state = np.zeros(S_SIZE)
        self.path = np.empty((formulation.max_steps + 1, instrument.dof))

    def run(self, target2base: Array, q_start: Array, tols: Array) -> tuple[Array, int, Errors, Errors]:
        """Solve from ``q_start`` ``(J,)`` (inside the limits) toward ``target2base`` ``(4, 4)`` with the
        tolerances ``tols`` (:func:`service.core.formulation.tolerance_array`).

        :returns: the path ``(n, J)`` (start first, the best-effort or reached configuration last), the
            steps taken, the last row's errors and the start's (mm, deg).
        """
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        q = np.array(q_start, dtype=np.float64)
        chain, params, e, obs, path, state = self.chain, self.params, self._e, self.obs, self.path, self._state
        path[0] = q
        start(q, target, chain, params, tols, e, obs, state)
        steps = 0
        run, binding, action = self._session.run_with_iobinding, self._binding, self.action
        for steps in range(1, self.formulation.max_steps + 1):
            run(binding)
            if advance(steps, q, action, target, chain, params, tols, e, obs, path, state):
                break
        best = int(state[S_BEST_INDEX])
        return (path[: best + 1].copy(), steps, (float(state[S_BEST_POS]), float(state[S_BEST_ROT])),
                (float(state[S_START_POS]), float(state[S_START_ROT])))
