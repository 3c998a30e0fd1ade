from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from service.core.formulation import step_sizes
from service.core.policy_step import measure, relative_error
from tests.protocol import earlier_formulation
from training.best_effort import best_effort_optimum
from training.config import load_config
from training.env import REWARD_TERMS, BatchedIKEnv, IKEnv

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(params=["shipped", str(ROOT / "experiments" / "configs" / "paper.json")], ids=["shipped", "paper"])
def config(request):
    return load_config(request.param)


def test_env_passes_gymnasium_checker(config):
    check_env(IKEnv(config), skip_render_check=True)


def test_batched_env_produces_the_single_envs_transitions(config):
    n, seed, steps = 4, 11, 120
    batched = BatchedIKEnv(config, n)
    batched.seed(seed)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.2, 1.2, size=(steps, n, batched.action_space.shape[0]))
    singles = [IKEnv(config) for _ in range(n)]
    obs_b = batched.reset()
    obs_s = np.stack([env.reset(seed=seed + i)[0] for i, env in enumerate(singles)])
    np.testing.assert_array_equal(obs_b, obs_s)
    dones_seen = 0
    for t in range(steps):
        batched.step_async(actions[t])
        obs_b, rew_b, done_b, infos = batched.step_wait()
        for i, env in enumerate(singles):
            obs, rew, terminated, truncated, _ = env.step(actions[t, i])
            assert rew == pytest.approx(rew_b[i], rel=1e-6, abs=1e-6)
            assert (terminated or truncated) == done_b[i]
            if done_b[i]:
                dones_seen += 1
                np.testing.assert_array_equal(infos[i]["terminal_observation"], obs)
                obs, _ = env.reset()
            np.testing.assert_array_equal(obs_b[i], obs)
    if config.formulation.max_steps <= steps:
        assert dones_seen > 0


def test_reward_is_the_sum_of_its_terms_and_each_is_reported(config):
    env = IKEnv(config)
    env.reset(seed=3)
    for _ in range(10):
        _, reward, _, _, info = env.step(env.action_space.sample())
        terms = info["reward_terms"]
        assert set(terms) == set(REWARD_TERMS)
        assert reward == pytest.approx(sum(terms.values()))


def test_the_correction_cost_is_the_mean_square_of_the_clipped_joint_action(config):
    env = IKEnv(replace(config, reward=replace(config.reward, correction_cost=0.5)))
    env.reset(seed=3)
    action = np.array([0.2, -0.4, 3.0, 0.0, -1.0, 0.7][: env.action_space.shape[0]])
    terms = env.step(action)[4]["reward_terms"]
    joints = np.clip(action[: env.batch.instrument.dof], -1, 1)
    assert terms["correction_cost"] == pytest.approx(-0.5 * np.mean(joints**2))


def test_a_step_never_exceeds_the_step_size_nor_leaves_the_limits(config):
    env = IKEnv(config)
    env.reset(seed=4)
    eps = step_sizes(config.formulation, env.batch.instrument)
    for _ in range(200):
        q0 = env.batch.q[0].copy()
        env.step(np.random.default_rng().uniform(-3, 3, env.action_space.shape[0]))
        q1 = env.batch.q[0]
        assert np.all(np.abs(q1 - q0) <= eps + 1e-12)
        assert env.batch.kin.instruments[0].within_limits(q1)  # the episode's own instrument's limits


def test_episode_ends_when_on_goal_for_on_goal_num_steps(config):
    env = IKEnv(config)
    env.reset(seed=5)
    batch = env.batch
    batch.target2base[0] = batch.kin.instruments[0].fk(batch.q[0])  # the target where the tip is (its own instrument)
    batch.m = measure(batch.kin, batch.q, batch.target2base)
    for k in range(1, config.formulation.on_goal_num + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape[0]))
        assert terminated == (k == config.formulation.on_goal_num)
        assert not truncated


def test_episode_is_truncated_at_max_steps():
    config = load_config("shipped")
    env = IKEnv(config)
    env.reset(seed=6)
    env.batch.target2base[0][:3, 3] += 500.0  # unreachable: never on goal
    for k in range(1, config.formulation.max_steps + 1):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape[0]))
        assert not terminated
        assert truncated == (k == config.formulation.max_steps)


@pytest.mark.parametrize("norm, mm_per_deg", [(2.0, None), (1.5, 0.26)])
def test_best_effort_reference_is_the_lowest_relative_error_inside_the_limits(instrument, rng, norm, mm_per_deg):
    """ρ* of a target past the limits: its configuration is inside the limits, its error is what
    relative_error says of it, and no configuration of a dense random sample, nor any small move
    from it, does better."""
    form = earlier_formulation(best_effort_norm=norm, best_effort_mm_per_deg=mm_per_deg)
    samples = instrument.random_q(rng, 20_000)
    for _ in range(3):
        q_target = instrument.random_q(rng) * 1.2
        T = instrument.fk(q_target)
        q, rho = best_effort_optimum(instrument, T, instrument.clamp(q_target)[None], form, 0.002, 0.01)
        assert np.all(instrument.within_limits(q[None]))
        assert relative_error(form, measure(instrument, q[None], T), 0.002, 0.01)[0] == pytest.approx(rho, rel=1e-9)
        assert rho <= relative_error(form, measure(instrument, samples, T), 0.002, 0.01).min()
        nearby = instrument.clamp(q + rng.normal(scale=1e-3, size=(2000, 5)))
        assert rho <= relative_error(form, measure(instrument, nearby, T), 0.002, 0.01).min() * (1 + 1e-6)
