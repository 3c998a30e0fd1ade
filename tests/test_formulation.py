from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from service.core.formulation import ABSENT_MEANS, FORMULATION_VERSION, Formulation, step_sizes
from service.core.kinematics import pose_error
from service.core.policy_step import measure, observe, relative_error, step, step_scale, update_on_goal
from service.solvers.onnx_policy import model_info, shipped_model_path, shipped_models
from tests.protocol import earlier_formulation

EARLY_MODEL = Path(__file__).resolve().parents[1] / "experiments" / "models" / "policy_descent.onnx"


def test_paper_observation_is_the_13_floats_of_section_2c6(instrument, rng):
    form = earlier_formulation(observation="paper", goal_size_mm=10.0, goal_rot_deg=10.0)
    q = instrument.random_q(rng, 3)
    targets = instrument.fk(instrument.random_q(rng, 3))
    obs = observe(form, instrument, q, measure(instrument, q, targets))
    e = pose_error(instrument.fk(q), targets)
    assert obs.shape == (3, 13) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:, :5], q, rtol=1e-6)
    np.testing.assert_allclose(obs[:, 5:8], e[:, :3], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(obs[:, 8], np.linalg.norm(e[:, :3], axis=1), rtol=1e-6)
    np.testing.assert_allclose(obs[:, 9:12], e[:, 3:], rtol=1e-5, atol=1e-6)
    on_goal = (np.linalg.norm(e[:, :3], axis=1) <= 10) & (np.degrees(np.linalg.norm(e[:, 3:], axis=1)) <= 10)
    np.testing.assert_array_equal(obs[:, 12], on_goal)


def test_the_descent_observations_error_floats_by_hand(instrument):
    form = earlier_formulation(goal_size_mm=0.01, goal_rot_deg=0.1)
    q = np.array([[10.0, 0.0, 0.44, 0.0, 0.0]])
    target = instrument.fk(q[0]).copy()
    target[:3, 3] += [0.0, 3.0, 4.0]  # 5 mm away, same orientation... then turned 2° about base x
    c, s = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    target[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ target[:3, :3]
    obs = observe(form, instrument, q, measure(instrument, q, target))[0]
    np.testing.assert_allclose(obs[:5], [0.0, 0.0, 0.5, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[5:8], [0.0, 0.6, 0.8], atol=1e-6)
    assert obs[8] == pytest.approx(np.log10(5.0) / 3, abs=1e-6)
    np.testing.assert_allclose(obs[9:12], [1.0, 0.0, 0.0], atol=1e-6)
    assert obs[12] == pytest.approx(np.log10(2.0) / 3, abs=1e-6)
    assert obs[13] == 0.0
    assert obs[14] == pytest.approx(-2 / 3, abs=1e-6) and obs[15] == pytest.approx(-1 / 3, abs=1e-6)


def test_adaptive_step_shrinks_with_the_error_and_never_exceeds_the_step_size(instrument, rng):
    form = earlier_formulation(step_scale_position_mm=2.0, step_scale_orientation_deg=4.0)
    q = instrument.random_q(rng, 200)
    targets = instrument.fk(instrument.random_q(rng, 200))
    m = measure(instrument, q, targets)
    s = step_scale(form, m)
    expected = np.minimum(np.maximum(m.position_mm / 2.0, m.orientation_deg / 4.0), 1.0)
    np.testing.assert_allclose(s, expected)
    q_next = step(form, instrument, q, np.ones((200, 5)) * 5.0, m)
    assert np.all(np.abs(q_next - q) <= step_sizes(form, instrument) + 1e-12)
    assert np.all(instrument.within_limits(q_next))


def test_the_gain_action_scales_the_whole_step_between_gain_min_and_one(instrument):
    form = earlier_formulation(adaptive_step=False, gain_action=True, gain_min=0.01)
    assert form.action_size(instrument) == 6
    q = np.tile([[10.0, 0.0, 0.0, 0.0, 0.0]], (3, 1))
    m = measure(instrument, q, instrument.fk(np.zeros(5)))
    a = np.array([[1.0, 1, 1, 1, 1, g] for g in (1.0, 0.0, -1.0)])
    dq = step(form, instrument, q, a, m) - q
    np.testing.assert_allclose(dq[:, 1], [0.05, 0.005, 0.0005])
    np.testing.assert_allclose(dq[:, 0], [1.0, 0.1, 0.01])


def test_non_finite_actions_move_nothing(instrument):
    form = earlier_formulation(adaptive_step=False)
    q = np.array([[10.0, 0.1, 0.2, 0.3, 0.4]])
    m = measure(instrument, q, instrument.fk(np.zeros(5)))
    q_next = step(form, instrument, q, np.array([[np.nan, np.inf, -np.inf, 1.0, 0.0]]), m)
    np.testing.assert_allclose(q_next, [[10.0, 0.1, 0.2, 0.35, 0.4]])


def test_on_goal_counter_and_relative_error(instrument):
    count = update_on_goal(np.array([0, 3, 7]), np.array([True, True, False]))
    np.testing.assert_array_equal(count, [1, 4, 0])
    q = np.zeros((1, 5))
    target = instrument.fk(q[0]).copy()
    target[0, 3] += 0.03
    m = measure(instrument, q, target)
    assert relative_error(earlier_formulation(), m, 0.01, 0.01)[0] == pytest.approx(3.0)


def test_relative_error_with_the_best_effort_norm_and_weighting(instrument, rng):
    q = instrument.random_q(rng, 200)
    m = measure(instrument, q, instrument.fk(instrument.random_q(rng, 200)))
    form = earlier_formulation(best_effort_norm=1.5, best_effort_mm_per_deg=0.26)
    x, y = m.position_mm / (0.26 * 0.02), m.orientation_deg / 0.02
    # the tolerance's position size is ignored: the model's mm per degree decides the trade-off
    np.testing.assert_allclose(relative_error(form, m, 0.5, 0.02), (x**1.5 + y**1.5) ** (1 / 1.5), rtol=1e-12)
    # k = 2 without a weighting is the tolerance-relative hypot
    np.testing.assert_array_equal(relative_error(earlier_formulation(), m, 0.5, 0.02),
                                  np.hypot(m.position_mm / 0.5, m.orientation_deg / 0.02))
    with pytest.raises(ValueError, match="best_effort_norm"):
        earlier_formulation(best_effort_norm=0.5)
    with pytest.raises(ValueError, match="best_effort_mm_per_deg"):
        earlier_formulation(best_effort_mm_per_deg=0.0)


def test_formulation_round_trips_through_json_and_refuses_other_versions():
    form = earlier_formulation(step_size_rad=0.02, on_goal_num=7)
    assert Formulation.from_json(form.to_json()) == form
    with pytest.raises(ValueError, match="version"):
        Formulation.from_json(form.to_json().replace(FORMULATION_VERSION, "endo-ik-formulation/0"))
    with pytest.raises(ValueError, match="step_size_rad"):
        earlier_formulation(step_size_rad=-1.0)
    with pytest.raises(ValueError, match="observation"):
        earlier_formulation(observation="raw")  # type: ignore[arg-type]


def test_the_default_formulation_is_the_shipped_pose_models_and_json_names_every_field():
    shipped = model_info(shipped_model_path())
    assert Formulation() == Formulation.from_json(shipped.metadata["endo_ik.formulation"])
    written = json.loads(Formulation().to_json())
    assert set(written) == {f.name for f in fields(Formulation)} | {"version"}  # no field left to the defaults


def test_a_formulation_written_before_a_field_existed_reads_as_it_was_written():
    """A model file (or recording) lacking a field was written when that field's default was another: the pose
    model shipped before ``policy.onnx`` (written before the residual step, the stall stop and the command bounds
    existed) reads as trained, not as today's defaults would fill it."""
    early = json.loads(model_info(EARLY_MODEL).metadata["endo_ik.formulation"])
    assert not {"newton_residual", "stall_steps", "command_step_rad"} & set(early)
    form = Formulation.from_json(json.dumps(early))
    assert (form.observation, form.newton_residual, form.stall_steps, form.command_step_rad) == ("descent", False,
                                                                                                   0, None)
    assert form != Formulation() and set(ABSENT_MEANS) == {f.name for f in fields(Formulation)} - {"observation"}
    with pytest.raises(ValueError, match="no observation"):
        Formulation.from_json(json.dumps({k: v for k, v in early.items() if k != "observation"}))


def test_a_retired_field_reads_at_its_off_value_and_is_refused_at_any_other():
    """A shipped model made before ``cancellation_scale`` was retired names it ``null``: it loads (one made since
    leaves it out); a file that used it cannot be served by this version, and says so."""
    written_by_model = [json.loads(model_info(path).metadata["endo_ik.formulation"]) for path in shipped_models()]
    older = [f for f in written_by_model if "cancellation_scale" in f]
    assert older and all(f["cancellation_scale"] is None for f in older)  # policy.onnx, among others
    written = json.loads(Formulation().to_json())
    assert "cancellation_scale" not in written
    assert Formulation.from_json(json.dumps({**written, "cancellation_scale": None})) == Formulation()
    with pytest.raises(ValueError, match="cancellation_scale is retired"):
        Formulation.from_json(json.dumps({**written, "cancellation_scale": 0.6}))


@pytest.mark.parametrize("norm, mm_per_deg", [(2.0, None), (1.5, 0.26)])
def test_descent_observation_points_where_the_relative_error_falls_fastest(instrument, rng, norm, mm_per_deg):
    """Against finite differences of relative_error (small errors, where the linearized rotation error
    holds): the direction matches the steepest descent in action space and the last float its rate."""
    form = earlier_formulation(observation="descent", best_effort_norm=norm, best_effort_mm_per_deg=mm_per_deg)
    eps = step_sizes(form, instrument)
    q = instrument.random_q(rng, 40) * 0.9  # off the limits
    targets = instrument.fk_batch(q + rng.normal(scale=2e-3, size=q.shape))
    m = measure(instrument, q, targets)
    obs = observe(form, instrument, q, m).astype(np.float64)
    assert obs.shape == (40, 22)
    rho = relative_error(form, m, form.goal_size_mm, form.goal_rot_deg)
    h = 1e-6
    for i in range(len(q)):
        grad = np.empty(5)  # of rho, per unit action
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = h * eps[j]
            up, down = (relative_error(form, measure(instrument, (q[i] + s * dq)[None], targets[i]),
                                       form.goal_size_mm, form.goal_rot_deg)[0] for s in (1, -1))
            grad[j] = (up - down) / (2 * h)
        assert np.dot(-grad / np.linalg.norm(grad), obs[i, 16:21]) > 0.999
        assert 10 ** (3 * obs[i, 21]) == pytest.approx(np.linalg.norm(grad) / rho[i], rel=1e-2)


def test_descent_observation_holds_a_joint_that_would_leave_its_limit(instrument):
    form = earlier_formulation(observation="descent")
    q = np.array([[10.0, 0.88, 0.0, 0.0, 0.0]])  # joint 2 at its upper limit
    target = instrument.fk(np.array([10.0, 0.95, 0.0, 0.0, 0.0]))  # past it
    obs = observe(form, instrument, q, measure(instrument, q, target))
    assert obs[0, 17] == 0.0 and np.linalg.norm(obs[0, 16:21]) == pytest.approx(1.0, rel=1e-6)
