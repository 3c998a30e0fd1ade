"""The shipped policy through PolicySolver: the fused loop equals the plain loop; reach, limits, polish."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.formulation import step_sizes
from service.core.kernels.layout import P_OBSERVATION
from service.core.kinematics import orientation_error_deg, position_error_mm
from service.solvers.policy import PolicySolver
from service.solvers.result import Tolerance, pose_errors
from service.tools.evaluate import make_targets


@pytest.fixture(scope="module")
def fused():
    return PolicySolver.load()


@pytest.fixture(scope="module")
def plain():
    return PolicySolver.load(fused=False)


def test_the_fused_loop_equals_the_plain_loop_on_1000_targets(instrument, fused, plain):
    """Bit for bit: the same status, steps, path and errors on every one of 1,000 targets, best efforts included.

    An unreachable target's best effort moves around its optimum for all 300 steps, where a difference in
    the last bit of one product grows into another path: the equality holds only because the kernels
    compute every product and transcendental function as the numpy definitions do (service/core/libm.py).
    """
    targets = make_targets(instrument, 1000, seed=11)  # 500 reachable, 500 mostly unreachable
    statuses = []
    for T, q0 in zip(targets.targets2base, targets.q_starts, strict=True):
        a, b = fused.solve(T, q0), plain.solve(T, q0)
        assert (a.status, a.steps) == (b.status, b.steps)
        assert np.array_equal(a.path, b.path)
        assert (a.position_error_mm, a.orientation_error_deg) == (b.position_error_mm, b.orientation_error_deg)
        assert (a.start_position_error_mm, a.start_orientation_error_deg) == \
            (b.start_position_error_mm, b.start_orientation_error_deg) == pose_errors(instrument, a.path[0], T)
        statuses.append(a.status)
    assert statuses.count("reached") > 500 and statuses.count("unreachable") > 100


def test_the_kernels_measure_and_observe_as_the_numpy_definitions_do_bit_for_bit(instrument, fused, rng):
    """Stage by stage, on 5,000 random configurations and targets: tip pose, pose error, errors, observation."""
    from service.core.formulation import error_scales
    from service.core.kernels import kinematics as kernels
    from service.core.kernels.loop import _descent, _newton, _observe
    from service.core.policy_step import measure, observe
    from service.solvers.result import pose_errors

    loop = fused.fused
    form = fused.formulation
    q = instrument.random_q(rng, 5000)
    targets = instrument.fk_batch(instrument.random_q(rng, 5000) * 1.1)
    m = measure(instrument, q, targets)
    obs_np = observe(form, instrument, q, m, form.goal_size_mm, form.goal_rot_deg)
    tip, frames, e = np.empty((4, 4)), np.empty((instrument.dof, 4, 4)), np.empty(6)
    obs = np.zeros((1, form.observation_width(instrument)), dtype=np.float32)
    tips = instrument.fk_batch(q)
    kind = int(loop.params[P_OBSERVATION])
    for i in range(len(q)):
        target = np.ascontiguousarray(targets[i])
        pos, rot = kernels.pose_errors_into(q[i], target, loop.chain, e, tip, frames)
        assert np.array_equal(tip, tips[i])
        assert np.array_equal(e, m.error[i])
        assert (pos, rot) == (m.position_mm[i], m.orientation_deg[i])
        assert kernels.pose_errors(q[i], target, loop.chain) == (pos, rot) == pose_errors(instrument, q[i], target)
        on_goal = pos <= form.goal_size_mm and rot <= form.goal_rot_deg
        desc = np.zeros(2 * instrument.dof + 1)
        if form.observation in ("descent", "newton"):
            s_p, s_r = error_scales(form, form.goal_size_mm, form.goal_rot_deg)
            jac = kernels.jacobian(q[i], tip, frames, loop.chain)
            _descent(q[i], e, jac, loop.chain, loop.params, s_p, s_r, desc)
            if form.observation == "newton":  # the shipped model's: the Newton action after the descent
                _newton(q[i], e, jac, loop.chain, loop.params, desc[instrument.dof + 1:])
        _observe(q[i], e, pos, rot, on_goal, form.goal_size_mm, form.goal_rot_deg, loop.chain, kind, desc, obs)
        assert np.array_equal(obs[0], obs_np[i])


def test_reachable_targets_are_reached_within_limits_and_step_sizes(instrument, fused, rng):
    eps = step_sizes(fused.formulation, instrument)
    results = [(T, fused.solve(T, instrument.random_q(rng)))
               for T in instrument.fk(instrument.random_q(rng, 200))]
    # the shipped model reaches 99.94 % of the protocol's reachable targets (docs/model_card.md)
    assert sum(r.status == "reached" for _, r in results) >= 198
    for T, r in results:
        assert np.all(instrument.within_limits(r.path))
        assert np.all(np.abs(np.diff(r.path, axis=0)) <= eps + 1e-12)
        if r.status != "reached":
            continue
        reached = instrument.fk(r.q)
        assert position_error_mm(reached, T) <= fused.tolerance.position_mm
        assert orientation_error_deg(reached, T) <= fused.tolerance.orientation_deg


def test_a_looser_requested_tolerance_stops_sooner(instrument, fused, rng):
    T = instrument.fk(np.array([15.0, -0.5, 0.4, 0.3, -0.6]))
    q0 = np.zeros(5)
    tight = fused.solve(T, q0)
    loose = fused.solve(T, q0, tolerance=Tolerance(0.5, 0.5))
    assert loose.status == "reached" and loose.steps < tight.steps
    assert loose.position_error_mm <= 0.5


def test_polish_brings_reached_targets_to_1e_6_and_keeps_the_whole_body_configuration(instrument, rng):
    from service.solvers.polish import PolishConfig

    polished = PolicySolver.load(polish=PolishConfig())
    assert polished.name == "policy+polish"
    for _ in range(100):
        T = instrument.fk(instrument.random_q(rng))
        r = polished.solve(T, instrument.random_q(rng))
        if r.status != "reached":  # the rare policy miss: no polish, the policy's own result
            assert r.solver == "policy"
            continue
        assert r.solver == "policy+polish"
        assert r.position_error_mm < 1e-6 and r.orientation_error_deg < 1e-6
        assert r.info["policy_position_error_mm"] >= r.position_error_mm
        assert np.all(instrument.within_limits(r.path))
        # the polish moves the tip by microns (a reach is within 0.002 mm and 0.01°): the configuration
        # is the policy's, no joint moves by more than a few thousandths of a mm or rad
        assert np.max(np.abs(r.path[-1] - r.path[-2])) < 5e-3
        assert r.info["polish_iterations"] <= PolishConfig().max_iterations


def test_polish_takes_a_best_effort_to_the_bounded_optimum_within_the_step_size(instrument):
    """Targets past the limits: the polished best effort is never worse than the policy's in the policy's
    own measure (the one it ranks its path by and was trained on), as good as scipy's bounded least
    squares on that measure, and its path keeps the policy's step size."""
    from service.core.formulation import step_sizes
    from service.core.policy_step import measure, relative_error
    from service.solvers.polish import PolishConfig
    from training.best_effort import best_effort_optimum

    plain, polished = PolicySolver.load(), PolicySolver.load(polish=PolishConfig())
    form = polished.formulation
    eps = step_sizes(form, instrument)
    targets = make_targets(instrument, 80, seed=5)
    checked = 0
    for T, q0 in zip(targets.targets2base[40:], targets.q_starts[40:], strict=True):
        a, b = plain.solve(T, q0), polished.solve(T, q0)
        if a.status == "reached":
            continue
        checked += 1
        assert b.solver == "policy+polish" and b.info["polish_iterations"] <= PolishConfig().best_effort_iterations

        def rel(q, T=T):
            return relative_error(form, measure(instrument, q[None], T), form.goal_size_mm, form.goal_rot_deg)[0]

        assert rel(b.q) <= rel(a.q)
        assert np.all(instrument.within_limits(b.path))
        assert np.all(np.abs(np.diff(b.path, axis=0)) <= eps * (1 + 1e-9))
        _, best = best_effort_optimum(instrument, T, a.q[None], form, form.goal_size_mm, form.goal_rot_deg)
        assert rel(b.q) <= best * 1.001 + 1e-9
    assert checked >= 15
