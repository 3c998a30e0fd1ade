"""One policy for every instrument: the network shared across joints and the environment over many structures.

**The network** (:class:`JointsNetwork`) reads the ``joints`` observation (:mod:`service.core.formulation`):
``JOINT_GLOBALS`` floats of the error that every joint shares, then ``JOINT_FEATURES`` floats per joint. Each
joint's block goes through the same layers (a per-joint MLP that also sees the shared floats), and each joint's
action is read from its own code alone (the ``joints_local`` network; a pool over the joints' codes measured no
better, experiments/results/shared_model/designs.md). Nothing in it depends on a joint's
index or on the number of joints: the exported graph (:class:`ServingGraph`) takes
``(1, JOINT_GLOBALS + J·JOINT_FEATURES)`` for any ``J`` (a dynamic axis) and returns ``(1, J)``. The action is a
correction to each joint's Newton action (``newton_residual``), and the last layer starts at zero: before any
training the model is the Newton loop (``experiments/structure_floor.py``'s floor).

**The environment** (:class:`StructureVecEnv`) holds ``groups`` groups of ``envs_per_group`` environments. A group
holds one structure at a time (its rows the family around it, :class:`service.core.family.InstrumentFamily`), drawn
from a pool of random chains (:mod:`training.structures`), or the run's own instrument family (Table I's) for a
share of the draws; every ``switch_every`` steps it moves to another. A group's observations are padded to the
largest joint count with absent joints (all zeros, ``present`` 0), and its rows take the first ``J`` of the action.
Everything else (the observation, the step, the reward, the reach) is :class:`training.env.EnvBatch`'s.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from service.core.description import InstrumentDescription
from service.core.kernels.layout import JOINT_FEATURES, JOINT_GLOBALS
from service.core.kinematics import Instrument
from training.config import TrainConfig
from training.env import REWARD_TERMS, EnvBatch, info_of
from training.structures import random_structure


def structure_pool(config: TrainConfig) -> list[InstrumentDescription]:
    """The run's random structures: ``pool_per_count`` per joint count, from ``pool_seed``."""
    sc = config.structures
    rng = np.random.default_rng(sc.pool_seed)
    return [random_structure(rng, n, name=f"pool-{n}-{k}") for n in sc.joint_counts for k in range(sc.pool_per_count)]


class JointsNetwork(torch.nn.Module):
    """The actor shared across joints: ``obs (N, G + J·F) -> action (N, J)``, ``J`` any (see the module docstring).

    ``h_j = tanh(W₂ tanh(W₁x_j + U₁g + b₁) + b₂)`` per joint (``x_j`` its block, ``g`` the shared floats),
    ``a_j = w·tanh(W₃h_j + b₃)``, 0 for an absent joint: each joint's action from its own block and the shared
    floats alone. (A pooled head, ``+ U₃·mean_j h_j``, measured no better: experiments/results/shared_model; the
    critic pools, :class:`_Value`.)
    """

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        self.joint_in = torch.nn.Linear(JOINT_FEATURES, width)
        self.shared_in = torch.nn.Linear(JOINT_GLOBALS, width, bias=False)
        self.joint_hidden = torch.nn.Linear(width, width)
        self.head_joint = torch.nn.Linear(width, width)
        self.out = torch.nn.Linear(width, 1, bias=False)
        torch.nn.init.zeros_(self.out.weight)  # the Newton loop before any training

    def codes(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each joint's code ``(N, J, width)``, the pool ``(N, width)`` and the present flags ``(N, J)``."""
        shared = obs[:, :JOINT_GLOBALS]
        joints = obs[:, JOINT_GLOBALS:].reshape(obs.shape[0], -1, JOINT_FEATURES)
        present = joints[:, :, 0]
        h = torch.tanh(self.joint_in(joints) + self.shared_in(shared).unsqueeze(1))
        h = torch.tanh(self.joint_hidden(h)) * present.unsqueeze(2)
        pool = h.sum(dim=1) / present.sum(dim=1, keepdim=True).clamp(min=1.0)
        return h, pool, present

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h, _, present = self.codes(obs)
        a = self.out(torch.tanh(self.head_joint(h))).squeeze(2)
        return a * present


class ServingGraph(torch.nn.Module):
    """The exported graph of a :class:`JointsNetwork`: the same function for one observation ``(1, G + J·F)``
    whose joints are all present (the service's loop: a chain of ``J`` joints, nothing padded), written as matrix
    products over the joints, ``(J, F)``, so that onnxruntime fuses each layer with its bias and activation: 8
    nodes, where the batched form takes 19 (each node of a graph this small costs about
    as much as its arithmetic; experiments/results/shared_model). :class:`service.solvers.onnx_policy.OnnxPolicy` runs a
    batch through it row by row."""

    def __init__(self, network: JointsNetwork) -> None:
        super().__init__()
        self.net = network

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.net
        joints = obs[:, JOINT_GLOBALS:].reshape(-1, JOINT_FEATURES)  # (J, F): the joints are the rows
        shared = F.linear(obs[:, :JOINT_GLOBALS], n.shared_in.weight, n.joint_in.bias)  # (1, width)
        h = torch.tanh(torch.addmm(shared, joints, n.joint_in.weight.t()))
        h = torch.tanh(F.linear(h, n.joint_hidden.weight, n.joint_hidden.bias))
        h = torch.tanh(F.linear(h, n.head_joint.weight, n.head_joint.bias))
        return F.linear(n.out.weight, h)  # (1, J): the joints as the columns of one product


class _Critic(torch.nn.Module):
    """The value's features: the same kind of per-joint code, pooled, with the shared floats: ``(N, width)``."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.codes = JointsNetwork(width)
        self.mix = torch.nn.Linear(width + JOINT_GLOBALS, width)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        _, pool, _ = self.codes.codes(obs)
        return torch.tanh(self.mix(torch.cat([pool, obs[:, :JOINT_GLOBALS]], dim=1)))


class _Extractor(torch.nn.Module):
    """SB3's ``mlp_extractor``: the actor's latent is the action mean itself (``action_net`` the identity)."""

    def __init__(self, width: int, max_joints: int) -> None:
        super().__init__()
        self.actor = JointsNetwork(width)
        self.critic = _Critic(width)
        self.latent_dim_pi, self.latent_dim_vf = max_joints, width

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.actor(features)

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.critic(features)


class JointsPolicy(ActorCriticPolicy):
    """SB3's actor-critic with :class:`JointsNetwork` as the actor: the mean action is the network's output (the
    Gaussian's ``log_std`` one per action index, for exploration only; the exported graph is the mean)."""

    def __init__(self, *args: Any, width: int = 64, **kwargs: Any) -> None:
        self._width = width
        kwargs["ortho_init"] = False  # the network initialises itself (its last layer at zero)
        super().__init__(*args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        assert self.action_space.shape is not None
        self.mlp_extractor = _Extractor(self._width, int(self.action_space.shape[0]))  # type: ignore[assignment]

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        self.action_net = torch.nn.Identity()
        self.optimizer = self.optimizer_class(  # type: ignore[call-arg]  # as SB3 makes it
            self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)


class StructureVecEnv(VecEnv):
    """``groups × envs_per_group`` environments over many structures, auto-reset as SB3 expects (see the module
    docstring); infos as :class:`training.env.BatchedIKEnv`'s. A group's move to another structure ends its
    episodes as truncated, without ``reachable`` (the curriculum does not count them)."""

    def __init__(self, config: TrainConfig) -> None:
        sc = config.structures
        self.config = config
        self.pool = structure_pool(config)
        self.family = config.instrument.family()
        self.max_joints = max(max(sc.joint_counts), Instrument(self.family.nominal).dof)
        self.width = JOINT_GLOBALS + self.max_joints * JOINT_FEATURES
        n = sc.groups * sc.envs_per_group
        obs_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.width,), dtype=np.float32)
        act_space = gym.spaces.Box(-1.0, 1.0, shape=(self.max_joints,), dtype=np.float32)
        super().__init__(n, obs_space, act_space)
        self.rng = np.random.default_rng(config.seed)
        self.tolerance = tuple(config.curriculum.levels[0])
        self.groups: list[EnvBatch] = []
        self.ages = np.zeros(sc.groups, dtype=np.int64)
        self._actions = np.zeros((n, self.max_joints))
        self._returns = np.zeros(n)
        self._term_sums = {k: np.zeros(n) for k in REWARD_TERMS}

    def _draw(self) -> EnvBatch:
        """A group on a structure drawn from the pool, or on the run's family."""
        sc = self.config.structures
        if self.rng.random() < sc.instrument_fraction:
            batch = EnvBatch(self.config, sc.envs_per_group)
        else:
            description = self.pool[int(self.rng.integers(len(self.pool)))]
            batch = EnvBatch(self.config, sc.envs_per_group, Instrument(description))
        batch.seed(int(self.rng.integers(2**31)))
        batch.set_tolerance(*self.tolerance)
        batch.reset(np.arange(sc.envs_per_group))
        return batch

    def _rows(self, g: int) -> slice:
        k = self.config.structures.envs_per_group
        return slice(g * k, (g + 1) * k)

    def _padded(self, batch: EnvBatch) -> np.ndarray:
        obs = batch.observations()
        out = np.zeros((obs.shape[0], self.width), dtype=np.float32)
        out[:, : obs.shape[1]] = obs
        return out

    def observations(self) -> np.ndarray:
        return np.concatenate([self._padded(b) for b in self.groups])

    def reset(self) -> np.ndarray:
        self.groups = [self._draw() for _ in range(self.config.structures.groups)]
        self.ages[:] = 0
        self._returns[:] = 0.0
        for v in self._term_sums.values():
            v[:] = 0.0
        return self.observations()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        sc = self.config.structures
        n = self.num_envs
        rewards, dones = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool)
        infos: list[dict[str, Any]] = [{} for _ in range(n)]
        obs = np.zeros((n, self.width), dtype=np.float32)
        for g, batch in enumerate(self.groups):
            rows = self._rows(g)
            reward, terminated, truncated, terms = batch.step(self._actions[rows, : batch.instrument.dof])
            self.ages[g] += 1
            switch = self.ages[g] >= sc.switch_every
            done = terminated | truncated | switch
            self._returns[rows] += reward
            for k, v in terms.items():
                self._term_sums[k][rows] += v
            rewards[rows], dones[rows] = reward, done
            if np.any(done):
                terminal = self._padded(batch)
                for i in np.flatnonzero(done):
                    r = rows.start + int(i)
                    info = info_of(batch, int(i), terms, bool(terminated[i]), bool(truncated[i] or switch))
                    info.pop("reward_terms")
                    if switch and not terminated[i]:
                        info.pop("reachable")  # cut short by the move: not a failure to reach
                    info["episode_reward_terms"] = {k: float(v[r]) for k, v in self._term_sums.items()}
                    info["episode"] = {"r": float(self._returns[r]), "l": int(batch.steps[i])}
                    info["terminal_observation"] = terminal[i]
                    infos[r] = info
                    self._returns[r] = 0.0
                    for v in self._term_sums.values():
                        v[r] = 0.0
            if switch:
                self.groups[g] = batch = self._draw()
                self.ages[g] = 0
            elif np.any(done):
                batch.reset(np.flatnonzero(done))
            obs[rows] = self._padded(batch)
        return obs, rewards, dones, infos

    @property
    def rngs(self) -> list[np.random.Generator]:
        """Every generator the environment draws from (checkpointed with the run)."""
        return [self.rng, *(r for b in self.groups for r in b.rngs)]

    def set_tolerance(self, goal_size_mm: float, goal_rot_deg: float) -> None:
        self.tolerance = (goal_size_mm, goal_rot_deg)
        for b in self.groups:
            b.set_tolerance(goal_size_mm, goal_rot_deg)

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        return [seed for _ in range(self.num_envs)]

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
