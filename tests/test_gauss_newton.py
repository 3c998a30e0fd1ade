"""The compiled Gauss-Newton peer: reaches what is reachable, stays inside the limits, and ends a best effort
at a stationary point of DLS's measure (no joint move lowers it)."""

from __future__ import annotations

import numpy as np
import pytest

from service.solvers.gauss_newton import GaussNewtonConfig, GaussNewtonSolver
from service.solvers.registry import build_solvers
from service.solvers.result import Tolerance, pose_errors
from service.tools.evaluate import make_targets


@pytest.fixture(scope="module")
def solver(instrument) -> GaussNewtonSolver:
    return GaussNewtonSolver(instrument)


def test_reachable_targets_are_reached_within_the_tolerance_and_the_limits(instrument, solver):
    targets = make_targets(instrument, 400, seed=5)
    reach = targets.half == "reachable"
    for T, q0 in zip(targets.targets2base[reach], targets.q_starts[reach], strict=True):
        r = solver.solve(T, q0)
        assert r.status == "reached" and r.position_error_mm <= 0.01 and r.orientation_error_deg <= 0.01
        assert instrument.within_limits(r.path).all()
        assert (r.position_error_mm, r.orientation_error_deg) == pytest.approx(pose_errors(instrument, r.q, T),
                                                                               abs=1e-12)
        assert (r.start_position_error_mm, r.start_orientation_error_deg) == pytest.approx(
            pose_errors(instrument, instrument.clamp(q0), T), abs=1e-12)


def test_a_request_tolerance_is_what_stops_it(instrument, solver, rng):
    q = instrument.random_q(rng)
    T = instrument.fk(q)
    loose = solver.solve(T, instrument.random_q(rng), Tolerance(1.0, 1.0))
    tight = solver.solve(T, loose.q, Tolerance(1e-6, 1e-6))
    assert loose.status == "reached" and loose.position_error_mm <= 1.0
    assert tight.status == "reached" and tight.position_error_mm <= 1e-6 and tight.orientation_error_deg <= 1e-6


def test_a_best_effort_is_a_bounded_stationary_point_of_the_weighted_error(instrument, solver):
    targets = make_targets(instrument, 60, seed=9)
    w = GaussNewtonConfig().weight_mm_per_rad
    for T, q0 in zip(targets.targets2base[30:], targets.q_starts[30:], strict=True):  # the scaled half
        r = solver.solve(T, q0)
        if r.status == "reached":
            continue
        assert instrument.within_limits(r.q)

        def cost(q, T=T):
            pos, rot = pose_errors(instrument, q, T)
            return pos ** 2 + (w * np.radians(rot)) ** 2

        best = cost(r.q)
        assert best <= cost(instrument.clamp(q0)) + 1e-12
        for j in range(instrument.dof):  # no single joint move inside the limits does better
            for h in (1e-4, -1e-4):
                q = r.q.copy()
                q[j] += h
                assert cost(instrument.clamp(q)) >= best - 1e-6


def test_the_registry_names_it_gn(instrument):
    (gn,) = build_solvers("gn", instrument)
    assert isinstance(gn, GaussNewtonSolver) and gn.name == "gn"
