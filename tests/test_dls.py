from __future__ import annotations

import numpy as np
import pytest

from service.core.kinematics import orientation_error_deg, position_error_mm
from service.solvers.dls import DLSConfig, DLSSolver
from service.solvers.result import Tolerance


def test_dls_reaches_reachable_targets_and_fk_of_the_answer_is_the_target(instrument, rng):
    solver = DLSSolver(instrument)
    for _ in range(50):
        target = instrument.fk(instrument.random_q(rng))
        r = solver.solve(target, instrument.random_q(rng))
        assert r.status == "reached"
        reached = instrument.fk(r.q)
        assert position_error_mm(reached, target) <= 0.01
        assert orientation_error_deg(reached, target) <= 0.01
        assert r.position_error_mm == pytest.approx(float(position_error_mm(reached, target)))
        assert r.path.shape == (r.steps + 1, 5)
        np.testing.assert_array_equal(r.path[-1], r.q)


def test_dls_never_leaves_the_joint_limits_even_for_unreachable_targets(instrument, rng):
    solver = DLSSolver(instrument)
    statuses = []
    for _ in range(40):
        target = instrument.fk(instrument.random_q(rng) * 1.2)
        r = solver.solve(target, instrument.random_q(rng))
        assert np.all(instrument.within_limits(r.path))
        statuses.append(r.status)
    assert "unreachable" in statuses


def test_dls_best_effort_is_the_lowest_weighted_error_of_its_path(instrument, rng):
    solver = DLSSolver(instrument)
    target = instrument.fk(np.array([24.0, 1.05, 1.05, 1.05, 1.05]))  # far past every limit
    r = solver.solve(target, np.zeros(5))
    assert r.status == "unreachable"
    w = solver.config.orientation_weight
    T = instrument.fk(r.path)
    cost = np.hypot(position_error_mm(T, target), w * np.radians(orientation_error_deg(T, target)))
    assert cost[-1] == pytest.approx(cost.min())


def test_dls_starting_outside_the_limits_starts_from_the_clamped_start(instrument):
    r = DLSSolver(instrument).solve(instrument.fk(np.zeros(5)), np.array([-5.0, 2.0, -2.0, 0.0, 0.0]))
    np.testing.assert_array_equal(r.path[0], [0.0, 0.88, -0.88, 0.0, 0.0])


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [({"damping": 0.0}, "damping"), ({"orientation_weight": -1.0}, "orientation_weight"),
     ({"max_iterations": 0}, "max_iterations")],
)
def test_bad_dls_settings_are_refused_naming_the_value(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        DLSConfig(**kwargs)


def test_bad_tolerances_are_refused():
    with pytest.raises(ValueError, match="position_mm"):
        Tolerance(position_mm=0.0)
    with pytest.raises(ValueError, match="orientation_deg"):
        Tolerance(orientation_deg=float("nan"))
