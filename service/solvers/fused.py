"""The policy solve loop, fused: one compiled kernel and one onnxruntime call per step, all in one kernel call.

The plain loop (:meth:`service.solvers.policy.PolicySolver.solve_reference`) spends most of its time in
numpy's per-call overhead on 4×4 matrices: a forward kinematics, a pose error, an observation and a step
are some sixty small numpy calls per policy step. Here the same arithmetic, in the same order, runs in
:func:`service.core.kernels.loop.advance` (step → clamp → measure → reach check → best-effort bookkeeping →
next observation, written straight into the buffer onnxruntime reads). The actor runs through
onnxruntime's C API from the same kernel (:mod:`service.solvers.ort_native`: :func:`_drive` takes every step
without returning to Python); where the installed onnxruntime has no C library, through the Python binding's
pre-bound ``IOBinding`` with the Python loop around it. Both give the plain loop's results bit for bit
(``tests/test_policy_solver.py``, 1,000 targets; ``tests/test_fused_native.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from service.core.formulation import Formulation, path_bounds, step_params
from service.core.kernels.layout import (
    C_LOWER,
    C_UPPER,
    S_BEST_INDEX,
    S_BEST_POS,
    S_BEST_ROT,
    S_SIZE,
    S_START_POS,
    S_START_ROT,
    chain_array,
)
from service.core.kernels.loop import advance, commanded, start
from service.core.kinematics import Instrument
from service.core.types import Array, Errors
from service.solvers.ort_native import NativeSession, native_library, ort_run


class FusedLoop:
    """The policy loop for one instrument and one formulation, with buffers bound to an onnxruntime session.

    Not for concurrent use: the buffers are shared by every :meth:`run`.

    :param model: the model's bytes, for the C API's session (``None``, or ``native=False``: the binding's).
    :ivar native: the C API's session the loop drives, or ``None`` (the binding's ``IOBinding``, step by step).
    :ivar chain: the instrument for the kernels (:func:`service.core.kernels.layout.chain_array`).
    :ivar params: the formulation's step and observation (:func:`service.core.formulation.step_params`).
    """

    def __init__(self, instrument: Instrument, formulation: Formulation, session: object, model: bytes | None = None,
                 native: bool = True) -> None:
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
        self._bounds = path_bounds(formulation, instrument)
        library = native_library() if native else None
        self.native = None
        if library is not None and model is not None:
            self.native = NativeSession(library, model, inp, out, self.obs, self.action)

    def run(self, target2base: Array, q_start: Array, tols: Array, max_steps: int | None = None
            ) -> tuple[Array, int, Errors, Errors]:
        """Solve from ``q_start`` ``(J,)`` (clamped to the limits first) toward ``target2base`` ``(4, 4)`` with
        the tolerances ``tols`` (:func:`service.core.formulation.tolerance_array`), in at most ``max_steps`` policy
        steps (default the formulation's).

        :returns: the path ``(n, J)`` as commanded (the clamped start first, the best-effort or reached
            configuration last, with the points between where a policy step may move a joint farther than the
            command bounds: :func:`~service.core.formulation.path_bounds`), the steps taken, the last policy
            step's errors and the start's (mm, deg).
        """
        target = np.ascontiguousarray(target2base, dtype=np.float64)
        q = np.array(q_start, dtype=np.float64)
        if q.shape != (self.instrument.dof,):  # the kernels index by the instrument's joints: refused, not read past
            raise ValueError(f"q_start: expected {self.instrument.dof} joint values, got shape {q.shape}")
        chain, params, e, obs, path, state = self.chain, self.params, self._e, self.obs, self.path, self._state
        last = self.formulation.max_steps if max_steps is None else min(max_steps, self.formulation.max_steps)
        if self.native is not None:
            out, steps, status = _drive(self.native.handles, last, q, self.action, target,
                                        chain, params, tols, e, obs, path, state, self._bounds)
            self.native.library.check(status)
        else:
            clamp_start(q, chain, path)
            start(q, target, chain, params, tols, e, obs, state)
            steps = 0
            run, binding, action = self._session.run_with_iobinding, self._binding, self.action
            for steps in range(1, last + 1):
                run(binding)
                if advance(steps, q, action, target, chain, params, tols, e, obs, path, state):
                    break
            out = commanded(path, int(state[S_BEST_INDEX]), self._bounds)
        return (out, steps, (float(state[S_BEST_POS]), float(state[S_BEST_ROT])),
                (float(state[S_START_POS]), float(state[S_START_ROT])))


@njit(cache=True, fastmath=False)
def clamp_start(q: Array, chain: Array, path: Array) -> None:
    """``q`` ``(J,)`` clamped to the limits in place (:meth:`~service.core.kinematics.Instrument.clamp`'s
    result: a NaN stays NaN) and stored as ``path[0]``."""
    for j in range(q.shape[0]):
        q[j] = min(max(q[j], chain[C_LOWER, j]), chain[C_UPPER, j])
        path[0, j] = q[j]


@njit(cache=True, fastmath=False)
def _drive(handles: np.ndarray, max_steps: int, q: Array, action: np.ndarray, target: Array, chain: Array,
           params: Array, tols: Array, e: Array, obs: np.ndarray, path: Array, state: Array,
           bounds: Array) -> tuple[Array, int, int]:
    """The whole solve: the start clamped (:func:`clamp_start`) and measured
    (:func:`~service.core.kernels.loop.start`), then the actor (:func:`ort_run`, ``obs`` → ``action``) and
    :func:`~service.core.kernels.loop.advance` until it stops or ``max_steps``, then the path as commanded
    (:func:`~service.core.kernels.loop.commanded`); that path, the steps taken and onnxruntime's status (0, or
    the failed run's ``OrtStatus*``, which ends the loop: the path is then the start alone)."""
    clamp_start(q, chain, path)
    start(q, target, chain, params, tols, e, obs, state)
    steps = 0
    for steps in range(1, max_steps + 1):
        status = ort_run(handles, obs, action)
        if status != 0:
            return path[:1].copy(), steps, status
        if advance(steps, q, action, target, chain, params, tols, e, obs, path, state):
            break
    return commanded(path, int(state[S_BEST_INDEX]), bounds), steps, 0
