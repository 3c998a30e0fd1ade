"""The shipped pose model (``training/configs/shipped.json``): the ``newton`` observation, the residual Newton step,
large policy steps commanded as interpolated bounded moves, fewer steps than the model before it
(``policy_descent.onnx``), the stall stop; its loop fused is its loop plain, bit for bit."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.core.formulation import command_steps, error_scales, step_sizes
from service.core.kernels.layout import NEWTON_CLIP, NEWTON_DAMPING, NEWTON_MM_PER_RAD
from service.core.kernels.loop import interpolate_path
from service.core.kinematics import Instrument
from service.core.policy_step import descent_features, measure, step_scale
from service.solvers.fused import FusedLoop
from service.solvers.onnx_policy import shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance
from tests.protocol import earlier_formulation, mixed_targets

INST = Instrument.default()
FAST = shipped_model_path()  # the shipped pose model: the fast one
DESCENT = Path(__file__).resolve().parents[1] / "experiments" / "models" / "policy_descent.onnx"  # shipped before it


@pytest.fixture(scope="module")
def fast() -> PolicySolver:
    return PolicySolver.load(FAST, INST, goal_models=())


def test_the_newton_features_are_the_damped_gauss_newton_step_as_an_action():
    form = earlier_formulation(observation="newton", step_size_rad=0.5, trans_step_size_mm=10.0,
                               step_scale_position_mm=5.0, step_scale_orientation_deg=10.0)
    rng = np.random.default_rng(4)
    q, targets = INST.random_q(rng, 50), INST.fk(INST.random_q(rng, 50))
    m = measure(INST, q, targets)
    s_p, s_r = error_scales(form, form.goal_size_mm, form.goal_rot_deg)
    got = descent_features(INST, form, q, m.error, np.full(50, float(s_p)), np.full(50, float(s_r)))[:, INST.dof + 1:]
    _, jacs = INST.fk_and_jacobian(q)
    w = np.array([1.0, 1.0, 1.0] + [NEWTON_MM_PER_RAD ** 2] * 3)
    scale = step_scale(form, m)
    for i in range(50):
        J = jacs[i]
        dq = np.linalg.solve(J.T @ (w[:, None] * J) + NEWTON_DAMPING ** 2 * np.eye(INST.dof), J.T @ (w * m.error[i]))
        want = np.clip(dq / (step_sizes(form, INST) * scale[i]), -NEWTON_CLIP, NEWTON_CLIP)
        np.testing.assert_allclose(got[i], want, rtol=1e-9, atol=1e-12)


def test_a_path_is_interpolated_to_the_command_bound_and_keeps_its_rows():
    rng = np.random.default_rng(2)
    rows = INST.random_q(rng, 6)
    bounds = np.array([1.0, 0.05, 0.05, 0.05, 0.05])
    out = interpolate_path(rows, bounds)
    assert np.all(np.abs(np.diff(out, axis=0)) <= bounds + 1e-12) and INST.within_limits(out).all()
    kept = [int(np.flatnonzero((out == r).all(axis=1))[0]) for r in rows]
    assert kept == sorted(kept) and kept[0] == 0 and kept[-1] == len(out) - 1
    np.testing.assert_array_equal(interpolate_path(out, bounds), out)  # already bounded: unchanged


def test_the_fast_loop_fused_is_the_plain_loop_bit_for_bit(fast):
    plain = PolicySolver.load(FAST, INST, fused=False, goal_models=())
    targets, starts = mixed_targets(INST, 300, 9)
    for i in range(300):
        a, b = fast.solve(targets[i], starts[i]), plain.solve(targets[i], starts[i])
        assert np.array_equal(a.path, b.path) and a.status == b.status and a.steps == b.steps
        assert (a.position_error_mm, a.orientation_error_deg) == (b.position_error_mm, b.orientation_error_deg)


def test_the_fast_model_reaches_in_fewer_steps_and_commands_bounded_moves_only(fast):
    shipped = PolicySolver.load(DESCENT, INST, goal_models=())
    bounds = command_steps(fast.formulation, INST)
    assert np.all(bounds < step_sizes(fast.formulation, INST))  # its policy steps are larger than a command
    targets, starts = mixed_targets(INST, 600, 10)
    steps, shipped_steps = [], []
    for i in range(300):  # the reachable half
        r = fast.solve(targets[i], starts[i], Tolerance(0.01, 0.01))
        assert r.status == "reached" and INST.within_limits(r.path).all()
        assert np.all(np.abs(np.diff(r.path, axis=0)) <= bounds + 1e-12)
        steps.append(r.steps)
        shipped_steps.append(shipped.solve(targets[i], starts[i]).steps)
    for i in range(300, 600):  # the mostly unreachable half: bounded too, never outside the limits
        r = fast.solve(targets[i], starts[i])
        assert INST.within_limits(r.path).all() and np.all(np.abs(np.diff(r.path, axis=0)) <= bounds + 1e-12)
    assert np.median(steps) <= 0.5 * np.median(shipped_steps)


def test_a_residual_step_with_no_correction_is_a_bounded_gauss_newton_step():
    """``newton_residual``: the policy's action is added to the Newton action; a policy that outputs zeros (and the
    gain at 1) reaches every reachable target in the few steps Gauss-Newton takes, its moves bounded."""
    form = replace(PolicySolver.load(FAST, INST, goal_models=()).formulation, newton_residual=True)

    def zero(obs: np.ndarray) -> np.ndarray:
        action = np.zeros((obs.shape[0], INST.dof + 1))
        action[:, -1] = 1.0
        return action

    solver = PolicySolver(zero, form, INST)
    targets, starts = mixed_targets(INST, 200, 11)
    steps = []
    for i in range(100):
        r = solver.solve(targets[i], starts[i], Tolerance(0.01, 0.01))
        assert r.status == "reached" and INST.within_limits(r.path).all()
        assert np.all(np.abs(np.diff(r.path, axis=0)) <= command_steps(form, INST) + 1e-12)
        steps.append(r.steps)
    assert np.median(steps) <= 6


def test_the_residual_loop_fused_is_the_plain_loop_bit_for_bit(fast):
    form = replace(fast.formulation, newton_residual=True)
    session = fast.fused._session
    fused = PolicySolver(fast.policy, form, INST, fused=FusedLoop(INST, form, session))
    plain = PolicySolver(fast.policy, form, INST)
    targets, starts = mixed_targets(INST, 200, 12)
    for i in range(200):
        a, b = fused.solve(targets[i], starts[i]), plain.solve(targets[i], starts[i])
        assert np.array_equal(a.path, b.path) and a.status == b.status and a.steps == b.steps


def test_a_non_finite_error_gives_no_newton_action_rather_than_a_failed_solve():
    form = earlier_formulation(observation="newton", step_size_rad=0.5, trans_step_size_mm=10.0)
    q = INST.random_q(np.random.default_rng(5), 3)
    error = np.full((3, 6), np.nan)
    got = descent_features(INST, form, q, error, np.full(3, 1.0), np.full(3, 1.0))[:, INST.dof + 1:]
    assert np.all(got == 0.0)


def test_a_stalled_best_effort_stops_stall_steps_after_its_best_and_keeps_it(fast):
    """``stall_steps``: the loop stops once its best is that many steps old; until then it is the loop without
    the stop, step for step, so what it answers is that loop's best so far; fused = plain with it too."""
    from service.core.kernels.layout import S_BEST_INDEX

    k = 10
    model = fast.policy
    form = replace(fast.formulation, stall_steps=k)
    loop = FusedLoop(INST, form, model.session, model.data)
    stalled, plain = PolicySolver(model, form, INST, fused=loop), PolicySolver(model, form, INST)
    full = PolicySolver(model, replace(form, stall_steps=0), INST,
                        fused=FusedLoop(INST, replace(form, stall_steps=0), model.session, model.data))
    targets, starts = mixed_targets(INST, 300, 13)
    stopped = reached = reached_full = 0
    for i in range(300):
        a = stalled.solve(targets[i], starts[i])
        best = int(loop._state[S_BEST_INDEX])
        b, f = plain.solve(targets[i], starts[i]), full.solve(targets[i], starts[i])
        assert np.array_equal(a.path, b.path) and (a.status, a.steps) == (b.status, b.steps)
        assert (a.position_error_mm, a.orientation_error_deg) == (b.position_error_mm, b.orientation_error_deg)
        assert a.steps <= f.steps
        if a.steps < f.steps:  # stopped by the stall: a best effort whose best is k steps old
            assert a.status == "unreachable" and a.steps - best == k
            assert np.array_equal(a.path, f.path[: len(a.path)])  # the same loop so far
            stopped += 1
        else:
            assert np.array_equal(a.path, f.path) and a.status == f.status
        reached, reached_full = reached + (a.status == "reached"), reached_full + (f.status == "reached")
    assert stopped > 50 and reached == reached_full
