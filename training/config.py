"""Training configuration: every parameter in one place, loaded from a JSON file.

Four presets ship in ``training/configs/``, one for each kind of shipped model: ``shipped.json`` (the shipped
pose model, ``policy.onnx``: the ``newton`` observation, the residual Newton step without the gain action, its
correction paid for, policy steps of 0.5 rad / 10 mm commanded as bounded moves; 5 steps median),
``descent.json`` (``snake6.onnx``: the ``descent`` observation, steps of 0.05 rad / 1 mm), ``position.json``
(the shipped position model: ``descent`` with the position goal and the displacement cost) and ``shared.json``
(the model shared across joints, ``policy_shared.onnx``: the ``joints`` observation over random chains of 3–8
joints and Table I's family, the per-joint network, the Newton action's active set, restarts;
``training/shared.py``). The paper's formulation taken literally (section II.C.8) and the speed levers measured
on the way to ``shipped`` are studies, not products: their presets are in ``experiments/configs/``
(experiments/README.md), loaded by path like any file of the user's.
A file names only what it changes from the defaults below; unknown keys are refused.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from service.core.description import InstrumentDescription, load_description, parse_description
from service.core.family import InstrumentFamily, Spread
from service.core.formulation import Formulation, as_written

CONFIG_DIR = Path(__file__).parent / "configs"
NETWORKS = ("mlp", "joints_local")  # SB3's MLP, or the network shared across joints (training.shared)


@dataclass(frozen=True)
class RewardConfig:
    """Reward ``r = progress_weight·Δlog + reach_bonus·reached − (costs)``; each term is in ``info``.

    :param position_cost_weight: weight of the position cost, the position error norm in mm (paper: 1).
    :param rot_cost_factor: weight of the rotational cost, the orientation error in degrees (Rot_Cost_Factor).
    :param time_cost: constant cost per step (Time_Cost).
    :param angle_cost: weight of the sum of squared rotational joint angles, rad² (Angle_Cost).
    :param moving_cost_factor: weight of the norm of the joint step, mm and rad (Moving_Cost_Factor).
    :param progress_weight: weight of the decrease of ``log(relative error)`` over the step.
    :param progress_floor: relative error below which no further progress is rewarded.
    :param reach_bonus: reward on the step that completes the reach.
    :param displacement_cost: weight of the change of the range-scaled distance from the episode's start
        (summed over an episode: the final displacement; the position goal's least motion).
    :param correction_cost: weight of the mean square of the policy's joint action, clipped to [-1, 1] (with
        ``newton_residual``: of its correction to the Newton action, so that taking the Newton step pays).
    :param best_effort_reference: for a target past the limits, measure progress towards the best
        achievable error (found at reset by bounded least squares, never observed by the policy)
        rather than towards zero.
    """

    position_cost_weight: float = 0.0
    rot_cost_factor: float = 0.0
    time_cost: float = 0.01
    angle_cost: float = 0.0
    moving_cost_factor: float = 0.0
    progress_weight: float = 1.0
    progress_floor: float = 0.1
    reach_bonus: float = 1.0
    best_effort_reference: bool = False
    displacement_cost: float = 0.0
    correction_cost: float = 0.0


@dataclass(frozen=True)
class TargetConfig:
    """Where training targets come from.

    :param unreachable_fraction: share of episodes whose target joint vector is scaled past the limits.
    :param unreachable_scale_max: such a vector is scaled by a factor drawn uniformly in [1, this].
    """

    unreachable_fraction: float = 0.0
    unreachable_scale_max: float = 1.25


@dataclass(frozen=True)
class CurriculumConfig:
    """Tolerance levels, tightened when the success rate at the current level passes a threshold.

    :param levels: ``[goal_size_mm, goal_rot_deg]`` pairs, loosest first; the last is the goal.
    :param threshold: success rate over the window that moves to the next level.
    :param window: episodes with a reachable target over which the success rate is measured.
    """

    levels: tuple[tuple[float, float], ...] = ((1.0, 1.0), (0.3, 0.3), (0.1, 0.1), (0.03, 0.03), (0.01, 0.01))
    threshold: float = 0.9
    window: int = 2000


@dataclass(frozen=True)
class PPOConfig:
    """stable-baselines3 PPO hyperparameters (names as in ``sb3.PPO``); ``network``: ``mlp`` (SB3's, one input per
    index) or ``joints_local`` (the network shared across joints, :mod:`training.shared`: ``net_arch[0]`` its
    width)."""

    learning_rate: float = 3e-4
    n_steps: int = 128
    batch_size: int = 2048
    n_epochs: int = 5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    log_std_init: float = -1.0
    net_arch: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    network: str = "mlp"

    def __post_init__(self) -> None:
        if self.network not in NETWORKS:
            raise ValueError(f"ppo.network: expected one of {NETWORKS}, got {self.network!r}")


@dataclass(frozen=True)
class InstrumentConfig:
    """The instruments a run trains over: a description and the family around it.

    :param description: a description file's path, the description itself (an object, as a run's
        ``config.json`` holds it), or ``None`` for the shipped one (Table I).
    :param spread: the family around it (:class:`service.core.family.Spread`); every episode draws an
        instrument from it. Zeros: the description alone.
    """

    description: str | dict[str, Any] | None = None
    spread: Spread = field(default_factory=Spread)

    def load(self) -> InstrumentDescription:
        """The description.

        :raises ValueError: naming the field for a description that is not valid; :raises OSError: no such file.
        """
        if self.description is None or isinstance(self.description, str):
            return load_description(self.description)
        return parse_description(self.description)

    def family(self) -> InstrumentFamily:
        return InstrumentFamily.around(self.load(), self.spread)


@dataclass(frozen=True)
class StructuresConfig:
    """Training over many structures (the shared model, ``training/shared.py``); off with no joint counts.

    :param joint_counts: the chains' joint counts (``training/structures.py``); empty: the instrument family alone.
    :param pool_per_count: random structures drawn per joint count at the start of a run (seeded by ``pool_seed``).
    :param pool_seed: the pool's seed; held-out structures are drawn from other seeds.
    :param groups: environment groups; each holds one structure (its rows the family around it) at a time.
    :param envs_per_group: environments per group.
    :param switch_every: environment steps after which a group moves to another structure.
    :param instrument_fraction: share of switches that give the group the run's instrument family (Table I's).
    """

    joint_counts: tuple[int, ...] = ()
    pool_per_count: int = 64
    pool_seed: int = 0
    groups: int = 32
    envs_per_group: int = 8
    switch_every: int = 256
    instrument_fraction: float = 0.15

    def __post_init__(self) -> None:
        if self.joint_counts and (self.groups < 1 or self.envs_per_group < 1 or self.switch_every < 1
                                  or self.pool_per_count < 1 or not 0.0 <= self.instrument_fraction <= 1.0):
            raise ValueError("structures: groups, envs_per_group, switch_every and pool_per_count must be >= 1, "
                             "instrument_fraction in [0, 1]")


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    :param name: run name (folder under the output directory).
    :param total_timesteps: environment steps in all.
    :param n_envs: environments stepped together in one numpy batch.
    :param seed: seed of the environments and of torch.
    :param checkpoint_every: environment steps between checkpoints.
    """

    name: str = "shipped"
    total_timesteps: int = 10_000_000
    n_envs: int = 64
    seed: int = 0
    checkpoint_every: int = 500_000
    instrument: InstrumentConfig = field(default_factory=InstrumentConfig)
    formulation: Formulation = field(default_factory=Formulation)
    reward: RewardConfig = field(default_factory=RewardConfig)
    targets: TargetConfig = field(default_factory=TargetConfig)
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    structures: StructuresConfig = field(default_factory=StructuresConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def with_description_inline(self) -> TrainConfig:
        """This config with its instrument's description written out (a run folder is then self-contained)."""
        inline = InstrumentConfig(self.instrument.load().to_dict(), self.instrument.spread)
        return replace(self, instrument=inline)


def _build(cls: Any, raw: dict[str, Any], where: str) -> Any:
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: expected an object, got {raw!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = set(raw) - set(known)
    if unknown:
        raise ValueError(f"{where}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    kwargs: dict[str, Any] = {}
    defaults = cls()
    for name, value in raw.items():
        default = getattr(defaults, name)
        if is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            kwargs[name] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def config_from_dict(raw: dict[str, Any]) -> TrainConfig:
    """A :class:`TrainConfig` from its JSON form (only what differs from the defaults need be given)."""
    cfg: TrainConfig = _build(TrainConfig, raw, "config")
    return cfg


def written_config(raw: dict[str, Any]) -> TrainConfig:
    """The :class:`TrainConfig` a model file records (``endo_ik.train_config``): written whole when it was made, so
    a formulation field it lacks did not exist then and means what :data:`~service.core.formulation.ABSENT_MEANS`
    says (a preset, by contrast, names what it changes from today's defaults: :func:`config_from_dict`)."""
    return config_from_dict({**raw, "formulation": as_written(raw.get("formulation", {}))})


def with_overrides(config: TrainConfig, assignments: list[str]) -> TrainConfig:
    """``config`` with ``KEY=VALUE`` assignments applied; KEY is dotted (``formulation.step_size_rad``),
    VALUE is JSON (``0.02``, ``true``, ``[[1, 1], [0.1, 0.1]]``) or else a plain string.

    :raises ValueError: on a malformed assignment or an unknown key.
    """
    raw = config.to_dict()
    for assignment in assignments:
        key, sep, text = assignment.partition("=")
        if not sep or not key:
            raise ValueError(f"--set: expected KEY=VALUE, got {assignment!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ValueError(f"--set: {key!r}: {part!r} is not a section of the config")
            node = node[part]
        if leaf not in node:
            raise ValueError(f"--set: {key!r}: unknown key {leaf!r}; known: {sorted(node)}")
        node[leaf] = value
    return config_from_dict(raw)


def presets() -> list[str]:
    """The names of the shipped presets (``training/configs/*.json``)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.json"))


def load_config(path: str | Path) -> TrainConfig:
    """Read a config file; a bare name (``paper``, ``shipped``) reads the preset of that name.

    :raises FileNotFoundError: when there is neither such a file nor such a preset.
    :raises ValueError: when the file is not JSON or not a valid config.
    """
    p = Path(path)
    if not p.exists() and (CONFIG_DIR / f"{path}.json").exists():
        p = CONFIG_DIR / f"{path}.json"
    if not p.exists():
        raise FileNotFoundError(f"config: no file {str(path)!r} and no preset of that name "
                                f"(presets: {', '.join(presets())})")
    try:
        raw = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"config {p}: not JSON: {err}") from None
    return config_from_dict(raw)
