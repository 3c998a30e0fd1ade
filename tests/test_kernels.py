"""The compiled kernels take the instrument as data: 4- and 6-joint chains against the numpy kinematics,
and the fused policy loop against the plain one, bit for bit, whatever the number of joints."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import numpy as np
import pytest

from service.core.description import parse_description
from service.core.formulation import error_scales, step_params, step_sizes, tolerance_array
from service.core.kernels import kinematics as kernels
from service.core.kernels.kinematics import jacobian, pose_errors_into
from service.core.kernels.layout import (
    C_LOWER,
    C_PRISMATIC,
    C_ROWS,
    C_TOOL,
    C_UPPER,
    OBS_DESCENT,
    P_OBSERVATION,
    P_STEP,
    T_REACH_MM,
    T_SCALE_DEG,
    T_SHOWN_MM,
    T_SIZE,
    chain_array,
)
from service.core.kinematics import Instrument
from service.core.policy_step import descent_features, measure
from service.solvers.fused import FusedLoop
from service.solvers.policy import PolicySolver
from service.solvers.polish import PolishConfig, Polisher
from service.solvers.result import Tolerance, pose_errors
from tests.protocol import earlier_formulation


def _shipped() -> dict[str, Any]:
    raw: dict[str, Any] = json.loads(resources.files("service").joinpath("data/instrument.json").read_text())
    return raw


def _four_joints() -> Instrument:
    """The shipped chain without its distal roll: insertion, three rolling joints, the tool."""
    raw = _shipped()
    raw["joints"] = raw["joints"][:4]
    return Instrument(parse_description(raw))


def _six_joints() -> Instrument:
    """The shipped chain with a fourth rolling joint before the distal roll."""
    raw = _shipped()
    extra = dict(raw["joints"][2], name="yaw_2", a=5.0, theta_off=0.3)
    raw["joints"] = [*raw["joints"][:4], extra, *raw["joints"][4:]]
    return Instrument(parse_description(raw))


@pytest.fixture(scope="module", params=[4, 5, 6], ids=lambda n: f"{n}_joints")
def chain_instrument(request) -> Instrument:
    return {4: _four_joints, 5: Instrument.default, 6: _six_joints}[request.param]()


def test_the_chain_array_holds_the_description(chain_instrument):
    inst = chain_instrument
    chain = chain_array(inst)
    assert chain.shape == (C_ROWS, inst.dof) and chain.dtype == np.float64 and chain.flags.c_contiguous
    np.testing.assert_array_equal(chain[C_LOWER], inst.lower)
    np.testing.assert_array_equal(chain[C_UPPER], inst.upper)
    np.testing.assert_array_equal(chain[C_PRISMATIC], [t == "prismatic" for t in inst.joint_types])
    assert np.all(chain[C_TOOL] == inst.description.tool_length)


def test_the_kernels_kinematics_are_the_numpy_ones_for_any_number_of_joints(chain_instrument, rng):
    """Tip pose and errors bit for bit (the same products in the same order), the Jacobian to rounding."""
    inst = chain_instrument
    chain = chain_array(inst)
    q = inst.random_q(rng, 300)
    targets = inst.fk_batch(inst.random_q(rng, 300) * 1.1)
    tips, jacobians = inst.fk_and_jacobian(q)
    m = measure(inst, q, targets)
    tip, frames, e = np.empty((4, 4)), np.empty((inst.dof, 4, 4)), np.empty(6)
    for i in range(len(q)):
        pos, rot = pose_errors_into(q[i], targets[i], chain, e, tip, frames)
        assert np.array_equal(tip, tips[i]) and np.array_equal(e, m.error[i])
        assert kernels.pose_errors(q[i], targets[i], chain) == (pos, rot) == pose_errors(inst, q[i], targets[i])
        np.testing.assert_allclose(jacobian(q[i], tip, frames, chain), jacobians[i], rtol=1e-12, atol=1e-12)


def test_the_handlers_compiled_checks_are_the_numpy_ones(chain_instrument, rng):
    """The pointing and roll of an answer, and the last line of defence's limits check, bit for bit."""
    from service.core.goals import orientation_parts_deg

    inst = chain_instrument
    chain = chain_array(inst)
    q = inst.random_q(rng, 300)
    targets = inst.fk_batch(inst.random_q(rng, 300))
    targets[:10] = inst.fk_batch(q[:10])  # on the answer: both parts 0
    for i in range(len(q)):
        assert kernels.orientation_parts_deg(q[i], targets[i], chain) == orientation_parts_deg(inst.fk(q[i]),
                                                                                                targets[i])
    path = inst.random_q(rng, 6)
    assert kernels.rows_within_limits(path, chain) and kernels.rows_within_limits(inst.lower[None].copy(), chain)
    for value in (np.nan, np.inf, -np.inf, inst.upper[2] + 1e-9):
        bad = path.copy()
        bad[3, 2] = value
        assert not kernels.rows_within_limits(bad, chain) and not np.all(inst.within_limits(bad))
    assert not kernels.rows_within_limits(np.empty((0, inst.dof)), chain)
    assert not kernels.rows_within_limits(np.zeros((2, inst.dof + 1)), chain)


def test_the_compiled_pose_and_finiteness_are_the_python_ones(rng):
    """The decoder's pose of a position and quaternion, number for number the rotation's formulas on Python floats
    (no fused multiply-add), and the result's finiteness check, numpy's."""
    from service.core.rotations import rotation_rows

    for _ in range(3000):
        quat = rng.normal(size=4)
        quat = (quat / np.linalg.norm(quat) * (1 + 1e-7 * rng.normal())).tolist()
        position = (100 * rng.normal(size=3)).tolist()
        norm = float(np.sqrt(sum(v * v for v in quat)))
        rows = rotation_rows(*(v / norm for v in quat))
        expected = np.array([[*rows[0], position[0]], [*rows[1], position[1]], [*rows[2], position[2]],
                             [0.0, 0.0, 0.0, 1.0]])
        assert kernels.pose_of(*position, *quat, norm).tobytes() == expected.tobytes()
    path = rng.normal(size=(7, 5))
    assert kernels.all_finite(path) and kernels.all_finite(np.empty((0, 5)))
    for value in (np.nan, np.inf, -np.inf):
        bad = path.copy()
        bad[4, 3] = value
        assert not kernels.all_finite(bad) and not np.isfinite(bad).all()


def test_the_descent_features_follow_the_numpy_jacobian_for_any_number_of_joints(chain_instrument, rng):
    """``descent_features`` ``(N, J + 1)`` against the formula written out over ``Instrument.jacobian``."""
    inst = chain_instrument
    form = earlier_formulation(observation="descent", best_effort_norm=1.5, best_effort_mm_per_deg=0.5)
    q = inst.random_q(rng, 200)
    q[:20] = inst.lower  # joints held at a limit
    m = measure(inst, q, inst.fk_batch(inst.random_q(rng, 200) * 1.1))
    s_p, s_r = error_scales(form, 0.05, 0.1)
    got = descent_features(inst, form, q, m.error, np.full(200, s_p), np.full(200, s_r))
    assert got.shape == (200, inst.dof + 1)
    k, eps, jac = form.best_effort_norm, step_sizes(form, inst), inst.jacobian(q)
    pn, rn = np.linalg.norm(m.error[:, :3], axis=1), np.linalg.norm(m.error[:, 3:], axis=1)
    x, y = pn / s_p, np.degrees(rn) / s_r
    cx, cy = k * x ** (k - 1) / (s_p * pn), k * y ** (k - 1) * np.degrees(1.0) / (s_r * rn)
    gp = np.einsum("nij,ni->nj", jac[:, :3], m.error[:, :3]) * cx[:, None] * eps
    gr = np.einsum("nij,ni->nj", jac[:, 3:], m.error[:, 3:]) * cy[:, None] * eps
    g = gp + gr
    g[((q <= inst.lower) & (g < 0)) | ((q >= inst.upper) & (g > 0))] = 0.0
    size = np.linalg.norm(g, axis=1)
    np.testing.assert_allclose(got[:, : inst.dof], g / size[:, None], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got[:, inst.dof], np.log10(size / (k * (x**k + y**k))) / 3.0, rtol=1e-9)


def test_the_polish_reaches_reachable_targets_for_any_number_of_joints(chain_instrument, rng):
    inst = chain_instrument
    polisher = Polisher(inst, PolishConfig(max_iterations=30))
    reached = 0
    for _ in range(40):
        q_goal = inst.random_q(rng)
        q0 = inst.clamp(q_goal + rng.normal(0.0, 0.05, inst.dof))
        q, iterations = polisher(inst.fk(q_goal), q0)
        assert q.shape == (inst.dof,) and np.all(inst.within_limits(q)) and iterations <= 30
        pos, rot = pose_errors(inst, q, inst.fk(q_goal))
        assert pos <= pose_errors(inst, q0, inst.fk(q_goal))[0] + 1e-12
        reached += pos < 1e-6 and rot < 1e-6
    assert reached >= 36  # a start near a joint limit can end on it, short of the target


def test_the_step_and_tolerance_arrays_are_laid_out_by_their_indices(chain_instrument):
    inst = chain_instrument
    form = earlier_formulation(observation="descent", best_effort_mm_per_deg=0.5)
    params = step_params(form, inst)
    assert params.shape == (P_STEP + inst.dof,) and params[P_OBSERVATION] == OBS_DESCENT
    np.testing.assert_array_equal(params[P_STEP:], step_sizes(form, inst))
    tols = tolerance_array(form, 0.2, 0.4)
    assert tols.shape == (T_SIZE,)
    assert (tols[T_REACH_MM], tols[T_SHOWN_MM], tols[T_SCALE_DEG]) == (0.2, form.goal_size_mm, 0.4)


def _linear_policy_session(obs_width: int, weights: np.ndarray) -> Any:
    """An onnxruntime session of ``tanh(obs @ weights)``: obs ``(1, obs_width)`` float32 to ``(1, A)``."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["z"]), helper.make_node("Tanh", ["z"], ["action"])], "linear",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, obs_width])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, weights.shape[1]])],
        [numpy_helper.from_array(weights.astype(np.float32), "W")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    onnx.checker.check_model(model)
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), sess_options=options, providers=["CPUExecutionProvider"])


FORMULATIONS = {
    "paper": earlier_formulation(observation="paper", max_steps=60, goal_size_mm=0.5, goal_rot_deg=1.0),
    "descent_gain": earlier_formulation(max_steps=60, gain_action=True, goal_size_mm=0.5, goal_rot_deg=1.0),
    "descent": earlier_formulation(max_steps=150, goal_size_mm=0.5, goal_rot_deg=1.0, best_effort_norm=1.5,
                                   best_effort_mm_per_deg=0.5),
}


@pytest.mark.parametrize("kind", FORMULATIONS)
def test_the_fused_loop_equals_the_plain_loop_for_any_number_of_joints(chain_instrument, kind, rng):
    """A policy that is a random linear map (the descent one: mostly its own descent direction, which
    reaches targets) through both loops: the same status, steps, path and errors, bit for bit."""
    inst, form = chain_instrument, FORMULATIONS[kind]
    width, actions = form.observation_width(inst), form.action_size(inst)
    descent = form.observation == "descent"
    weights = rng.normal(0.0, 0.05 if descent else 0.3, (width, actions))
    if descent:  # obs[J + 11 + j] is the descent direction of joint j
        weights[inst.dof + 11: 2 * inst.dof + 11, : inst.dof] += 3.0 * np.eye(inst.dof)
    session = _linear_policy_session(width, weights)
    input_name = session.get_inputs()[0].name

    def policy(obs: np.ndarray) -> np.ndarray:
        assert obs.shape[1] == width
        return np.asarray(session.run(None, {input_name: obs})[0], dtype=np.float64)

    solver = PolicySolver(policy, form, inst, fused=FusedLoop(inst, form, session))
    statuses = []
    for _ in range(25):
        T, q0 = inst.fk(inst.random_q(rng)), inst.random_q(rng) * 1.2  # starts outside the limits too
        a, b = solver.solve(T, q0), solver.solve_reference(T, q0)
        assert (a.status, a.steps) == (b.status, b.steps)
        assert a.path.shape[1] == inst.dof and np.array_equal(a.path, b.path)
        assert np.array_equal(a.path[0], inst.clamp(q0))
        assert (a.position_error_mm, a.orientation_error_deg) == (b.position_error_mm, b.orientation_error_deg)
        assert (a.start_position_error_mm, a.start_orientation_error_deg) == \
            (b.start_position_error_mm, b.start_orientation_error_deg) == pose_errors(inst, a.path[0], T)
        loose = solver.solve(T, q0, Tolerance(2.0, 4.0))
        assert loose.steps <= a.steps  # the same path until a reach: the looser one reaches no later
        statuses.append(a.status)
    if descent and not form.gain_action:  # a random gain component may slow it to a crawl
        assert "reached" in statuses


def test_the_observation_width_at_five_joints_is_the_papers_and_the_shipped_models():
    inst = Instrument.default()
    for kind, width in (("paper", 13), ("descent", 22), ("newton", 27)):
        form = earlier_formulation(observation=kind, newton_residual=kind == "newton")
        assert form.observation_width(inst) == width
        assert step_params(form, inst)[P_OBSERVATION] == {"paper": 0, "descent": 1, "newton": 2}[kind]


def test_every_solver_reports_the_errors_of_the_clamped_start_it_began_from(instrument, rng):
    """``start_position_error_mm``/``start_orientation_error_deg``: the numpy definition at ``path[0]``,
    the requested start clamped to the limits, whichever solver (the policy's: test_policy_solver.py)."""
    from service.solvers.dls import DLSSolver
    from service.solvers.least_squares import LeastSquaresSolver

    for solver in (DLSSolver(instrument), LeastSquaresSolver(instrument)):
        for _ in range(10):
            T, q0 = instrument.fk(instrument.random_q(rng)), instrument.random_q(rng) * 1.3
            r = solver.solve(T, q0)
            assert np.array_equal(r.path[0], instrument.clamp(q0))
            start = (r.start_position_error_mm, r.start_orientation_error_deg)
            assert start == pose_errors(instrument, instrument.clamp(q0), T)
            assert all(isinstance(v, float) for v in start)
