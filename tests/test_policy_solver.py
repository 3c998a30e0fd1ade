"""The shipped policy through PolicySolver: the fused loop equals the plain loop; reach, limits, polish."""

from __future__ import annotations

import numpy as np
import pytest

from service.formulation import step_sizes
from service.kinematics import orientation_error_deg, position_error_mm
from service.solver import PolicySolver, Tolerance
from training.evaluate import make_targets


@pytest.fixture(scope="module")
def fused():
    return PolicySolver.load()


@pytest.fixture(scope="module")
def plain():
    return PolicySolver.load(fused=False)


def test_the_fused_loop_equals_the_plain_loop_on_1000_targets(instrument, fused, plain):
    """Same status, steps and path on every reached target; on a best effort the same status and errors.

    The kernels compute sin, cos and 4×4 products in another order than numpy, so configurations differ
    in the last bits (1e-15). A reach converges and forgets that; the best effort of an unreachable target
    keeps moving around its optimum for all 300 steps, and in a few of them the last bits grow into a
    different path after ~100 steps (seen: 3 of 1,000, errors apart by at most 0.03 mm and 0.04°).
    """
    targets = make_targets(instrument, 1000, seed=11)  # 500 reachable, 500 mostly unreachable
    statuses, diverged = set(), 0
    for T, q0 in zip(targets.base2targets, targets.q_starts, strict=True):
        a, b = fused.solve(T, q0), plain.solve(T, q0)
        assert a.status == b.status
        statuses.add(a.status)
        same = a.steps == b.steps and a.path.shape == b.path.shape and np.allclose(a.path, b.path, rtol=0, atol=1e-9)
        if a.status == "reached":
            assert same
            continue
        diverged += not same
        assert a.position_error_mm == pytest.approx(b.position_error_mm, abs=0.05)
        assert a.orientation_error_deg == pytest.approx(b.orientation_error_deg, abs=0.05)
    assert statuses == {"reached", "unreachable"}
    assert diverged <= 10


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
    from service.fused import PolishConfig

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
        # the polish moves the tip by microns: the configuration is the policy's
        assert np.max(np.abs(r.path[-1] - r.path[-2])) < 1e-3
        assert r.info["polish_iterations"] <= PolishConfig().max_iterations


def test_polish_is_not_applied_to_unreachable_targets(instrument):
    from service.fused import PolishConfig

    polished = PolicySolver.load(polish=PolishConfig())
    r = polished.solve(instrument.fk(np.array([24.0, 1.05, 1.05, -1.05, 1.0])), np.zeros(5))
    assert r.status == "unreachable" and r.solver == "policy"
