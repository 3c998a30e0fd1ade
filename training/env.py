"""The IK environment of section II.C: a gymnasium env and a numpy-batched SB3 ``VecEnv``.

Both are thin shells around :class:`EnvBatch`, which holds ``N`` environments as arrays and builds
on :mod:`service.core.formulation` (the observation and step the service uses).

**Spec.**

- *Instrument*: drawn at every reset from the run's family (``instrument`` in the config,
  :class:`service.core.family.InstrumentFamily`): each environment has its own, a row of an
  :class:`service.core.instrument_batch.InstrumentBatch`.
- *State*: joint vector q (J): insertion mm, then the rotational joints rad (Table I: 5).
- *Target*: a 4×4 tip pose ``fk(q_t)``, ``q_t`` uniform inside the limits; with probability
  ``targets.unreachable_fraction`` ``q_t`` is first scaled by a factor uniform in
  ``[1, targets.unreachable_scale_max]`` (mostly unreachable: the policy learns a best effort).
- *Reset*: new target; q uniform inside the limits.
- *Action*: ``a ∈ [-1, 1]⁵``; ``q ← clamp(q + a·ε·s)`` (:func:`service.core.policy_step.step`).
- *Observation*: :func:`service.core.policy_step.observe` (13 floats ``paper``, 22 ``descent``, 27 ``newton``,
  ``12 + 14·J`` ``joints``).
- *Reward*: ``progress_weight·(log ρ_prev − log ρ) + reach_bonus·[reached] − (position_cost_weight·e_p
  + rot_cost_factor·e_r + time_cost + angle_cost·Σq_rot² + moving_cost_factor·‖Δq‖ + displacement_cost·Δd
  + correction_cost·mean(clip(a, -1, 1)²))`` (``d`` the range-scaled distance from the episode's start: over an
  episode the term sums to the final displacement, what a position goal keeps least; ``a`` the policy's own joint
  action, with ``newton_residual`` its correction to the Newton action: leaving that alone pays) with
  ``e_p`` in mm, ``e_r`` in degrees, ``ρ = max(relative_error − ρ*, progress_floor)`` (the tolerance-relative
  error of :func:`service.core.policy_step.relative_error`, ``hypot(e_p/goal_size, e_r/goal_rot)`` by default)
  where ``ρ*`` is 0, or with ``best_effort_reference`` and a target past the limits the lowest
  achievable value (:mod:`training.best_effort`; the policy does not observe it).
  Each term is in ``info["reward_terms"]``.
- *Goal*: the formulation's (``pose``, or ``position``: the orientation error is not measured at all,
  :func:`service.core.policy_step.measure`; the target's orientation is then irrelevant).
- *Episode end*: terminated when on goal (both errors within the current tolerance) for
  ``on_goal_num`` consecutive steps; truncated after ``max_steps`` steps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from service.core.family import InstrumentFamily
from service.core.goals import joint_motion
from service.core.instrument_batch import InstrumentBatch
from service.core.kinematics import Array, Instrument
from service.core.policy_step import Measurement, measure, observe, relative_error, step, update_on_goal
from training.best_effort import best_relative_error
from training.config import TrainConfig

REWARD_TERMS = ("progress", "reach_bonus", "position_cost", "rotation_cost", "time_cost", "angle_cost", "moving_cost",
                "displacement_cost", "correction_cost")


class EnvBatch:
    """``n`` environments as arrays; environment ``i`` draws from its own generator."""

    render_mode = None  # asked for by SB3's VecEnv; nothing renders

    def __init__(self, config: TrainConfig, n: int, instrument: Instrument | None = None) -> None:
        """``instrument``: the nominal instrument instead of the config's (the family's spread kept)."""
        self.config, self.n = config, n
        self.family = (InstrumentFamily.around(instrument.description, config.instrument.spread) if instrument
                       else config.instrument.family())
        self.instrument = instrument or Instrument(self.family.nominal)
        self.randomized = any(lo != hi for lo, hi in self.family.ranges.values())
        self.kin = InstrumentBatch([self.instrument] * n)
        self.form = config.formulation
        level = config.curriculum.levels[0]
        self.goal_size_mm, self.goal_rot_deg = float(level[0]), float(level[1])
        self.rngs = [np.random.default_rng(i) for i in range(n)]
        dof = self.instrument.dof
        self.q = np.zeros((n, dof))
        self.q_start = np.zeros((n, dof))  # each episode's start: the displacement cost measures from it
        self.target2base = np.tile(np.eye(4), (n, 1, 1))
        self.reachable = np.ones(n, dtype=bool)
        self.on_goal_count = np.zeros(n, dtype=np.int64)
        self.steps = np.zeros(n, dtype=np.int64)
        self.m: Measurement = measure(self.kin, self.q, self.target2base, self.form.goal)
        self.rho = np.ones(n)
        self.rho_best = np.zeros(n)  # best achievable relative error, 0 for a reachable target
        self._rotational = np.array([t != "prismatic" for t in self.instrument.joint_types])

    def seed(self, seed: int) -> None:
        """Environment ``i`` draws from ``default_rng(seed + i)``."""
        self.rngs = [np.random.default_rng(seed + i) for i in range(self.n)]

    def set_tolerance(self, goal_size_mm: float, goal_rot_deg: float) -> None:
        self.goal_size_mm, self.goal_rot_deg = goal_size_mm, goal_rot_deg

    def _rho(self, m: Measurement) -> Array:
        rho = relative_error(self.form, m, self.goal_size_mm, self.goal_rot_deg) - self.rho_best
        return np.maximum(rho, self.config.reward.progress_floor)

    def reset(self, indices: Sequence[int] | np.ndarray) -> None:
        tc = self.config.targets
        idx = np.asarray(indices, dtype=np.int64)
        for i in idx:
            rng = self.rngs[i]
            if self.randomized:
                self.kin.set(int(i), Instrument(self.family.sample(rng)))
            inst = self.kin.instruments[i]
            q_target = inst.random_q(rng)
            unreachable = rng.random() < tc.unreachable_fraction
            if unreachable:
                q_target = q_target * rng.uniform(1.0, tc.unreachable_scale_max)
            self.target2base[i] = inst.fk(q_target)
            self.reachable[i] = not unreachable
            self.q[i] = inst.random_q(rng)
            self.q_start[i] = self.q[i]
            self.rho_best[i] = 0.0
            if unreachable and self.config.reward.best_effort_reference:
                starts = inst.clamp(q_target)[None]  # the clamped target: as good as more starts, and cheaper
                self.rho_best[i] = best_relative_error(
                    inst, self.target2base[i], starts, self.form, self.goal_size_mm, self.goal_rot_deg
                )
        self.on_goal_count[idx] = 0
        self.steps[idx] = 0
        self.m = measure(self.kin, self.q, self.target2base, self.form.goal)
        self.rho = self._rho(self.m)

    def _displacement(self, q: Array) -> Array:
        """``‖(q − q_start) / (upper − lower)‖`` ``(n,)``: how far from the episode's start, joints scaled by their
        range (the position goal's measure of motion, :mod:`service.core.goals`)."""
        return np.asarray(joint_motion(q, self.q_start, self.kin.lower, self.kin.upper))

    def observations(self) -> Array:
        return observe(self.form, self.kin, self.q, self.m, self.goal_size_mm, self.goal_rot_deg)

    def step(self, actions: Array) -> tuple[Array, np.ndarray, np.ndarray, dict[str, Array]]:
        """Advance every environment one step: rewards, terminated, truncated ``(n,)`` and reward terms."""
        inst, rc, dof = self.kin, self.config.reward, self.instrument.dof
        q_new = step(self.form, inst, self.q, actions, self.m)
        m = measure(inst, q_new, self.target2base, self.form.goal)
        self.on_goal_count = update_on_goal(self.on_goal_count, m.on_goal(self.goal_size_mm, self.goal_rot_deg))
        self.steps += 1
        terminated = self.on_goal_count >= self.form.on_goal_num
        truncated = (self.steps >= self.form.max_steps) & ~terminated
        rho = self._rho(m)
        terms = {
            "progress": rc.progress_weight * (np.log(self.rho) - np.log(rho)),
            "reach_bonus": rc.reach_bonus * terminated,
            "position_cost": -rc.position_cost_weight * m.position_mm,
            "rotation_cost": -rc.rot_cost_factor * m.orientation_deg,
            "time_cost": -rc.time_cost * np.ones(self.n),
            "angle_cost": -rc.angle_cost * np.sum(np.where(self._rotational, q_new, 0.0) ** 2, axis=1),
            "moving_cost": -rc.moving_cost_factor * np.linalg.norm(q_new - self.q, axis=1),
            "displacement_cost": -rc.displacement_cost * (self._displacement(q_new) - self._displacement(self.q)),
            "correction_cost": -rc.correction_cost * np.mean(np.clip(actions[:, :dof], -1.0, 1.0) ** 2, axis=1),
        }
        reward = np.sum([terms[k] for k in REWARD_TERMS], axis=0)
        self.q, self.m, self.rho = q_new, m, rho
        return reward, terminated, truncated, terms


def _spaces(config: TrainConfig, instrument: Instrument) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    obs = gym.spaces.Box(-np.inf, np.inf, shape=(config.formulation.observation_width(instrument),), dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, shape=(config.formulation.action_size(instrument),), dtype=np.float32)
    return obs, act


class IKEnv(gym.Env[np.ndarray, np.ndarray]):
    """One environment (see the module docstring for the spec)."""

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium declares it an instance attribute)

    def __init__(self, config: TrainConfig | None = None, instrument: Instrument | None = None) -> None:
        config = config or TrainConfig()
        self.batch = EnvBatch(config, 1, instrument)
        self.observation_space, self.action_space = _spaces(config, self.batch.instrument)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.batch.seed(seed)
        self.batch.reset([0])
        return self.batch.observations()[0], {"reachable": bool(self.batch.reachable[0])}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward, terminated, truncated, terms = self.batch.step(np.asarray(action)[None])
        info = info_of(self.batch, 0, terms, bool(terminated[0]), bool(truncated[0]))
        return self.batch.observations()[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info


def info_of(batch: EnvBatch, i: int, terms: dict[str, Array], terminated: bool, truncated: bool) -> dict[str, Any]:
    info: dict[str, Any] = {
        "reward_terms": {k: float(v[i]) for k, v in terms.items()},
        "position_error_mm": float(batch.m.position_mm[i]),
        "orientation_error_deg": float(batch.m.orientation_deg[i]),
        "reachable": bool(batch.reachable[i]),
    }
    if terminated or truncated:
        info["is_success"] = terminated
        info["TimeLimit.truncated"] = truncated
        info["steps"] = int(batch.steps[i])
    return info


class BatchedIKEnv(VecEnv):
    """``n_envs`` environments stepped together in numpy, auto-reset as SB3 expects.

    Environment ``i`` produces the same transitions as ``IKEnv`` reset with ``seed + i``. To keep
    the step cheap, infos are empty but at an episode's end, where they carry SB3's ``episode``
    record (return, length), ``is_success``, the final errors and each reward term summed over the
    episode (``episode_reward_terms``).
    """

    def __init__(self, config: TrainConfig, n_envs: int | None = None, instrument: Instrument | None = None) -> None:
        n = n_envs or config.n_envs
        self.batch = EnvBatch(config, n, instrument)
        obs_space, act_space = _spaces(config, self.batch.instrument)
        super().__init__(n, obs_space, act_space)
        self._actions = np.zeros((n, config.formulation.action_size(self.batch.instrument)))
        self._seed: int | None = config.seed
        self._returns = np.zeros(n)
        self._term_sums = {k: np.zeros(n) for k in REWARD_TERMS}

    def reset(self) -> np.ndarray:
        if self._seed is not None:
            self.batch.seed(self._seed)
            self._seed = None
        self.batch.reset(np.arange(self.num_envs))
        self._returns[:] = 0.0
        for v in self._term_sums.values():
            v[:] = 0.0
        return self.batch.observations()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        reward, terminated, truncated, terms = self.batch.step(self._actions)
        self._returns += reward
        for k, v in terms.items():
            self._term_sums[k] += v
        done = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if np.any(done):
            terminal_obs = self.batch.observations()
            for i in np.flatnonzero(done):
                info = info_of(self.batch, int(i), terms, bool(terminated[i]), bool(truncated[i]))
                info.pop("reward_terms")
                info["episode_reward_terms"] = {k: float(v[i]) for k, v in self._term_sums.items()}
                info["episode"] = {"r": float(self._returns[i]), "l": int(self.batch.steps[i])}
                info["terminal_observation"] = terminal_obs[i]
                infos[i] = info
            idx = np.flatnonzero(done)
            self._returns[idx] = 0.0
            for v in self._term_sums.values():
                v[idx] = 0.0
            self.batch.reset(idx)
        return self.batch.observations(), reward.astype(np.float32), done, infos

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        if seed is not None:
            self._seed = seed
        return [None if seed is None else seed + i for i in range(self.num_envs)]

    def set_tolerance(self, goal_size_mm: float, goal_rot_deg: float) -> None:
        self.batch.set_tolerance(goal_size_mm, goal_rot_deg)

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self.batch, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self.batch, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        return [getattr(self.batch, method_name)(*method_args, **kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
