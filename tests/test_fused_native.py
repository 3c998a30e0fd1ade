"""The actor through onnxruntime's C API (``service.solvers.ort_native``) and the loop that drives it from one
kernel call: the binding's outputs and the binding-driven loop's results, bit for bit; its failures reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from service.core.formulation import tolerance_array
from service.core.kinematics import Instrument
from service.solvers.onnx_policy import shipped_model_path, shipped_models
from service.solvers.ort_native import NativeError, NativeSession, native_library
from service.solvers.policy import PolicySolver
from tests.protocol import mixed_targets

INST = Instrument.default()
TABLE_I_MODELS = [p for p in shipped_models() if p.stem in ("policy", "policy_position")]


def test_the_installed_onnxruntime_ships_its_c_library_of_the_same_version():
    library = native_library()
    assert library is not None and library.version == ort.__version__ and library.env != 0
    assert library.path.parent == Path(ort.__file__).parent / "capi"  # the wheel's own, not another install's


@pytest.mark.parametrize("model", TABLE_I_MODELS, ids=lambda p: p.stem)
def test_a_c_api_run_writes_the_bindings_action_bit_for_bit(model):
    library = native_library()
    assert library is not None
    data = model.read_bytes()
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    inp, out = session.get_inputs()[0], session.get_outputs()[0]
    obs = np.zeros((1, inp.shape[1]), dtype=np.float32)
    action = np.zeros((1, out.shape[1]), dtype=np.float32)
    native = NativeSession(library, data, inp.name, out.name, obs, action)
    rng = np.random.default_rng(3)
    try:
        for _ in range(500):
            obs[:] = rng.normal(scale=2.0, size=obs.shape).astype(np.float32)
            native.run()
            assert np.array_equal(action, session.run(None, {inp.name: obs})[0])
    finally:
        native.close()


@pytest.mark.parametrize("model", TABLE_I_MODELS, ids=lambda p: p.stem)
def test_the_natively_driven_loop_is_the_binding_driven_loop_bit_for_bit(model):
    native = PolicySolver.load(model, INST, goal_models=())
    binding = PolicySolver.load(model, INST, goal_models=())
    binding.fused.native.close()
    binding.fused.native = None
    assert native.fused.native is not None
    tols = tolerance_array(native.formulation, 0.01, 0.01)
    targets, starts = mixed_targets(INST, 400, 8)
    statuses = set()
    for i in range(400):
        a = native.fused.run(targets[i], starts[i], tols)
        b = binding.fused.run(targets[i], starts[i], tols)
        assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
        goal = native.own_goals[0]
        ra, rb = native.solve(targets[i], starts[i], goal=goal), binding.solve(targets[i], starts[i], goal=goal)
        assert np.array_equal(ra.path, rb.path) and (ra.status, ra.steps) == (rb.status, rb.steps)
        statuses.add(ra.status)
    assert statuses >= {"reached"} and len(statuses) >= 2  # best efforts too


def test_a_failing_run_is_an_error_that_quotes_onnxruntime_and_the_loop_stops_on_it():
    library = native_library()
    assert library is not None
    solver = PolicySolver.load(None, INST, goal_models=())
    loop = solver.fused
    data = shipped_model_path().read_bytes()
    loop.native.close()
    loop.native = NativeSession(library, data, "no_such_input", "action", loop.obs, loop.action)
    targets, starts = mixed_targets(INST, 2, 1)
    with pytest.raises(NativeError, match="no_such_input"):
        loop.run(targets[0], starts[0], tolerance_array(solver.formulation, 0.01, 0.01))


def test_a_session_refuses_buffers_it_cannot_hand_to_onnxruntime_in_place():
    library = native_library()
    assert library is not None
    data = shipped_model_path().read_bytes()
    action = np.zeros((1, 6), dtype=np.float32)
    with pytest.raises(ValueError, match="obs: expected a C-contiguous 2-D float32 array, got float64"):
        NativeSession(library, data, "observation", "action", np.zeros((1, 22)), action)
    with pytest.raises(ValueError, match="action"):
        NativeSession(library, data, "observation", "action", np.zeros((1, 22), np.float32), action[:, ::2])
    with pytest.raises(NativeError, match="onnxruntime"):
        NativeSession(library, b"not a model", "observation", "action", np.zeros((1, 22), np.float32), action)
