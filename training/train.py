"""PPO training with a tolerance curriculum (stable-baselines3), checkpoints and resume.

A run lives in ``OUT/<name>/``: ``progress.csv`` and ``tb/`` (metrics), ``checkpoints/`` (model,
curriculum and environment generator state every ``checkpoint_every`` steps), ``curriculum.json``
(every switch), ``model.zip`` (the final policy), ``learning_curve.png`` and ``summary.json``.
Seeded and reproducible on one torch thread.
"""

from __future__ import annotations

import json
import pickle
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import CSVOutputFormat, Logger, configure
from tqdm import tqdm

from training.config import TrainConfig
from training.env import BatchedIKEnv
from training.shared import JointsPolicy, StructureVecEnv


class NoCheckpoint(FileNotFoundError):
    """Resume was asked for and the run has no checkpoint."""


@dataclass
class CurriculumState:
    """Where the curriculum stands: the level index and every switch so far."""

    level: int = 0
    switches: list[dict[str, Any]] = field(default_factory=list)


class CurriculumCallback(BaseCallback):
    """Tightens the tolerance when the success rate on reachable targets passes the threshold."""

    def __init__(self, config: TrainConfig, state: CurriculumState) -> None:
        super().__init__()
        self.cfg, self.state = config.curriculum, state
        self.outcomes: deque[bool] = deque(maxlen=self.cfg.window)
        self.final_errors: deque[tuple[float, float]] = deque(maxlen=self.cfg.window)
        self.steps_to_goal: deque[int] = deque(maxlen=self.cfg.window)

    def _on_training_start(self) -> None:
        self.training_env.env_method("set_tolerance", *self.cfg.levels[self.state.level])

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"], strict=True):
            if done and info.get("reachable"):
                self.outcomes.append(bool(info["is_success"]))
                self.final_errors.append((info["position_error_mm"], info["orientation_error_deg"]))
                if info["is_success"]:
                    self.steps_to_goal.append(info["steps"])
        full = len(self.outcomes) >= self.cfg.window
        if full and np.mean(self.outcomes) >= self.cfg.threshold and self.state.level + 1 < len(self.cfg.levels):
            old = self.cfg.levels[self.state.level]
            self.state.level += 1
            new = self.cfg.levels[self.state.level]
            self.state.switches.append({
                "timesteps": int(self.num_timesteps), "from": list(old), "to": list(new),
                "success_rate": float(np.mean(self.outcomes)),
            })
            self.training_env.env_method("set_tolerance", *new)
            self.outcomes.clear()
            if self.verbose:
                tqdm.write(f"curriculum: {old} -> {new} at {self.num_timesteps} steps")
        return True

    def _on_rollout_end(self) -> None:
        level = self.cfg.levels[self.state.level]
        self.logger.record("curriculum/level", self.state.level)
        self.logger.record("curriculum/goal_size_mm", level[0])
        self.logger.record("curriculum/goal_rot_deg", level[1])
        if self.outcomes:
            self.logger.record("curriculum/success_rate", float(np.mean(self.outcomes)))
        if self.final_errors:
            errs = np.array(self.final_errors)
            self.logger.record("curriculum/final_position_error_mm_median", float(np.median(errs[:, 0])))
            self.logger.record("curriculum/final_orientation_error_deg_median", float(np.median(errs[:, 1])))
        if self.steps_to_goal:
            self.logger.record("curriculum/steps_to_goal_median", float(np.median(self.steps_to_goal)))


class CheckpointCallback(BaseCallback):
    """Saves model, curriculum state and environment generators every ``every`` steps."""

    def __init__(self, folder: Path, every: int, state: CurriculumState) -> None:
        super().__init__()
        self.folder, self.every, self.state = folder, every, state
        self.next_at = every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            save_checkpoint(self.model, self.folder, self.state)
            self.next_at += self.every
        return True


class ProgressCallback(BaseCallback):
    def __init__(self, total: int, initial: int) -> None:
        super().__init__()
        self.bar = tqdm(total=total, initial=initial, unit="step", unit_scale=True, desc="train", smoothing=0.05)
        self.last = initial

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self.last)
        self.last = self.num_timesteps
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def save_checkpoint(model: BaseAlgorithm, folder: Path, state: CurriculumState) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"step_{model.num_timesteps:010d}"
    model.save(stem.with_suffix(".zip"))
    env = model.get_env()
    assert isinstance(env, BatchedIKEnv | StructureVecEnv)
    extra = {"curriculum": state, "rngs": [r.bit_generator.state for r in env_generators(env)]}
    stem.with_suffix(".state.pkl").write_bytes(pickle.dumps(extra))
    return stem.with_suffix(".zip")


def env_generators(env: BatchedIKEnv | StructureVecEnv) -> list[np.random.Generator]:
    """The generators a run's environment draws from: checkpointed, and restored on resume (a structure run's
    own, which then draws its groups afresh)."""
    return env.rngs if isinstance(env, StructureVecEnv) else env.batch.rngs


def continue_csv(logger: Logger, previous: str) -> None:
    """A resumed run's ``progress.csv`` goes on from the rows written before the interruption: they are written back
    first, and the writer takes their columns (it adds a column the resumed run logs anew, as it always does)."""
    lines = previous.splitlines()
    if not lines:
        return
    for fmt in logger.output_formats:
        if isinstance(fmt, CSVOutputFormat):
            fmt.file.write("\n".join(lines) + "\n")
            fmt.file.flush()
            fmt.keys = lines[0].split(fmt.separator)


def make_env(config: TrainConfig) -> BatchedIKEnv | StructureVecEnv:
    """The run's environment: over many structures when the config names joint counts, else its family."""
    return StructureVecEnv(config) if config.structures.joint_counts else BatchedIKEnv(config)


def latest_checkpoint(folder: Path) -> Path | None:
    found = sorted(folder.glob("step_*.zip"))
    return found[-1] if found else None


def make_model(config: TrainConfig, env: BatchedIKEnv | StructureVecEnv, run_dir: Path) -> PPO:
    p = config.ppo
    activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[p.activation]
    if p.network == "joints_local":
        return PPO(
            JointsPolicy, env, learning_rate=p.learning_rate, n_steps=p.n_steps, batch_size=p.batch_size,
            n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
            ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm, seed=config.seed, device="cpu",
            verbose=0, policy_kwargs={"width": p.net_arch[0], "log_std_init": p.log_std_init},
        )
    return PPO(
        "MlpPolicy", env, learning_rate=p.learning_rate, n_steps=p.n_steps, batch_size=p.batch_size,
        n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range, ent_coef=p.ent_coef,
        vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm, seed=config.seed, device="cpu", verbose=0,
        policy_kwargs={"net_arch": list(p.net_arch), "activation_fn": activation, "log_std_init": p.log_std_init},
    )


def train(config: TrainConfig, out: Path, resume: bool = False, progress: bool = True) -> Path:
    """Train (or resume) the run ``out/<config.name>``; returns the run folder.

    :raises NoCheckpoint: when ``resume`` and the run has no checkpoint.
    """
    torch.set_num_threads(1)
    run_dir = out / config.name
    ckpt_dir = run_dir / "checkpoints"
    checkpoint = latest_checkpoint(ckpt_dir) if resume else None
    if resume and checkpoint is None:  # refused before anything is written
        raise NoCheckpoint(f"resume: no checkpoint in {ckpt_dir}")
    config = config.with_description_inline()  # the run folder says which instrument, whatever file named it
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    env = make_env(config)
    state = CurriculumState()
    if checkpoint is not None:
        model = PPO.load(checkpoint, env=env, device="cpu")
        extra = pickle.loads(checkpoint.with_suffix("").with_suffix(".state.pkl").read_bytes())
        state = extra["curriculum"]
        env.reset()
        for rng, rng_state in zip(env_generators(env), extra["rngs"], strict=False):
            rng.bit_generator.state = rng_state
        tqdm.write(f"resuming {checkpoint.name} at {model.num_timesteps} steps, curriculum level {state.level}")
    else:
        model = make_model(config, env, run_dir)
    csv_path = run_dir / "progress.csv"
    previous_csv = csv_path.read_text() if checkpoint is not None and csv_path.exists() else ""
    logger = configure(str(run_dir), ["csv", "tensorboard"])  # SB3's CSV writer starts progress.csv afresh
    continue_csv(logger, previous_csv)
    model.set_logger(logger)
    done_steps = model.num_timesteps
    remaining = max(config.total_timesteps - done_steps, 0)
    curriculum = CurriculumCallback(config, state)
    curriculum.verbose = int(progress)
    callbacks: list[BaseCallback] = [curriculum, CheckpointCallback(ckpt_dir, config.checkpoint_every, state)]
    if progress:
        callbacks.append(ProgressCallback(config.total_timesteps, done_steps))
    t0 = time.perf_counter()
    model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=checkpoint is None)
    wall_s = time.perf_counter() - t0
    model.save(run_dir / "model.zip")
    save_checkpoint(model, ckpt_dir, state)
    summary_path = run_dir / "summary.json"
    previous = json.loads(summary_path.read_text()) if checkpoint is not None and summary_path.exists() else {}
    summary = {
        "timesteps": int(model.num_timesteps),
        "wall_time_s": previous.get("wall_time_s", 0.0) + wall_s,
        "steps_per_second_this_session": remaining / wall_s if wall_s > 0 else None,
        "curriculum_level": state.level,
        "tolerance": list(config.curriculum.levels[state.level]),
        "switches": state.switches,
    }
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    (run_dir / "curriculum.json").write_text(json.dumps(state.switches, indent=2) + "\n")
    from training.plots import learning_curve

    learning_curve(run_dir / "progress.csv", state.switches, run_dir / "learning_curve.png", title=config.name)
    return run_dir
