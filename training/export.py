"""Export the deterministic PPO actor to one self-contained ONNX file, with a parity check and metadata.

The graph is ``obs (N, D) float32 -> action (N, 5) float32``: the policy network's mean action, the
three layers alone. Every user of it clips it to [-1, 1], as stable-baselines3 clips it in ``predict``:
the step (:func:`service.core.policy_step.step`, the env's and the service's loop) clips every action and
takes a non-finite one as 0, so the graph carries neither SB3's flatten of a flat observation nor a
``Clip`` (two of seven nodes: ~0.3–0.6 µs of a ~2.6 µs run of the actor, measured through the C API). The
observation is scaled by construction (:mod:`service.core.formulation`), so no normalization layer exists
to fold. Metadata (``metadata_props``): see :data:`service.solvers.onnx_policy.METADATA_KEYS`.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from stable_baselines3 import PPO

from service.core.description import parse_description
from service.core.family import Family
from service.core.formulation import FORMULATION_VERSION, Formulation
from service.core.kinematics import Instrument
from service.solvers.onnx_policy import OnnxPolicy
from training.config import TrainConfig, config_from_dict
from training.env import BatchedIKEnv
from training.shared import JointsNetwork, ServingGraph
from training.structures import random_structure, structure_family

PARITY_ATOL = 1e-5


class DeterministicActor(torch.nn.Module):
    """The mean action of an SB3 ``ActorCriticPolicy`` (unclipped: its users clip it, see the module docstring);
    SB3's flatten of a flat ``(N, D)`` observation is the identity and is left out."""

    def __init__(self, model: PPO) -> None:
        super().__init__()
        from stable_baselines3.common.torch_layers import FlattenExtractor

        policy = model.policy
        extractor = policy.pi_features_extractor
        self.features = torch.nn.Identity() if isinstance(extractor, FlattenExtractor) else extractor
        self.latent = policy.mlp_extractor.policy_net
        self.head = policy.action_net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(self.latent(self.features(obs)))


def parity_observations(config: TrainConfig, n: int, seed: int = 123) -> np.ndarray:
    """``n`` observations the policy meets: random states of the training env at every curriculum level."""
    env = BatchedIKEnv(config, n_envs=min(n, 1024))
    env.seed(seed)
    rng = np.random.default_rng(seed)
    chunks, got, level = [], 0, 0
    while got < n:
        env.set_tolerance(*config.curriculum.levels[level % len(config.curriculum.levels)])
        obs = env.reset()
        for _ in range(int(rng.integers(0, 40))):
            env.step_async(rng.uniform(-1, 1, (env.num_envs, config.formulation.action_size(env.batch.instrument))))
            obs = env.step_wait()[0]
        chunks.append(obs)
        got += len(obs)
        level += 1
    return np.concatenate(chunks)[:n].astype(np.float32)


def parity_check(model: PPO, onnx_bytes: bytes, observations: np.ndarray) -> float:
    """Max abs difference between SB3's deterministic ``predict`` and the ONNX graph's action clipped as its users
    clip it."""
    import onnxruntime as ort

    expected, _ = model.predict(observations, deterministic=True)
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    got = np.clip(session.run(None, {session.get_inputs()[0].name: observations})[0], -1.0, 1.0)
    return float(np.max(np.abs(np.asarray(expected, dtype=np.float64) - got)))


def joint_count_parity(actor: torch.nn.Module, onnx_bytes: bytes, config: TrainConfig, total: int = 10_000) -> float:
    """Max abs difference between the shared network and its ONNX graph (both clipped as their users clip them)
    on observations of each joint count the run covers, unpadded (the graph's dynamic joint axis): ``total``
    random-start observations in all, of a random structure per count."""
    n = max(1, total // len(config.structures.joint_counts))
    import onnxruntime as ort

    from service.core.policy_step import measure, observe

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    rng = np.random.default_rng(7)
    worst = 0.0
    for count in config.structures.joint_counts:
        inst = Instrument(random_structure(rng, count))
        q = inst.random_q(rng, n)
        obs = observe(config.formulation, inst, q, measure(inst, q, inst.fk_batch(inst.random_q(rng, n))))
        with torch.no_grad():
            expected = np.clip(actor(torch.as_tensor(obs)).numpy(), -1.0, 1.0)
        got = np.clip(np.concatenate([session.run(None, {name: row[None]})[0] for row in obs]), -1.0, 1.0)
        if got.shape != (n, count):
            raise RuntimeError(f"export: the graph gives {got.shape} for {count} joints, expected {(n, count)}")
        worst = max(worst, float(np.max(np.abs(expected - got))))
    return worst


def export(model_zip: Path, out: Path, run_dir: Path | None = None, parity_n: int = 10_000) -> dict[str, Any]:
    """Write ``out`` (ONNX) from an SB3 model and its run folder; returns the metadata written.

    :raises RuntimeError: when the parity check exceeds :data:`PARITY_ATOL`.
    """
    run_dir = run_dir or model_zip.parent
    config = config_from_dict(json.loads((run_dir / "config.json").read_text()))
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    model = PPO.load(model_zip, device="cpu")
    level = summary.get("tolerance") or list(config.curriculum.levels[-1])
    formulation: Formulation = config.formulation.with_tolerance(float(level[0]), float(level[1]))
    shared = config.structures.joint_counts != ()
    own = config.instrument.family()
    instrument = Instrument(own.nominal)
    # a shared model serves any chain of the structures, and the run's own family
    family: Family = structure_family(config.structures.joint_counts, config.instrument.spread, own) if shared else own
    network = model.policy.mlp_extractor.actor if shared else None
    assert network is None or isinstance(network, JointsNetwork)
    actor = (DeterministicActor(model) if network is None else ServingGraph(network)).eval()
    dim = config.formulation.observation_width(instrument)
    # a shared model's graph takes any number of joints: the observation's width and the action's are dynamic
    axes = ({"observation": {1: "width"}, "action": {1: "joints"}} if shared  # one observation at a time
            else {"observation": {0: "batch"}, "action": {0: "batch"}})
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad():
        raw_path = Path(tmp) / "actor.onnx"
        torch.onnx.export(
            actor, (torch.zeros(1, dim),), str(raw_path), input_names=["observation"], output_names=["action"],
            dynamic_axes=axes, opset_version=17, dynamo=False,
        )
        graph = onnx.load(str(raw_path))
    if shared:
        # the graph serves chains with every joint present: checked against the network at each joint count
        assert network is not None
        diff = joint_count_parity(network, graph.SerializeToString(), config, parity_n)
    else:
        observations = parity_observations(config, parity_n)
        diff = parity_check(model, graph.SerializeToString(), observations)
    if diff > PARITY_ATOL:
        raise RuntimeError(f"export parity: max |sb3 - onnx| = {diff:.3g} > {PARITY_ATOL} on {parity_n} observations")
    meta = {
        "endo_ik.instrument_sha256": instrument.description.sha256,
        "endo_ik.instrument": instrument.description.canonical_json(),
        "endo_ik.family": family.to_json(),
        "endo_ik.formulation_version": FORMULATION_VERSION,
        "endo_ik.formulation": formulation.to_json(),
        "endo_ik.goals": json.dumps(list(formulation.goals)),
        "endo_ik.train_config": config.to_json(),
        "endo_ik.timesteps": str(summary.get("timesteps", model.num_timesteps)),
        "endo_ik.curriculum_switches": json.dumps(summary.get("switches", [])),
        "endo_ik.parity_max_abs_diff": f"{diff:.3e}",
        "endo_ik.parity_observations": str(parity_n),
    }
    onnx.helper.set_model_props(graph, meta)
    onnx.checker.check_model(graph)
    data = graph.SerializeToString()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    OnnxPolicy.from_bytes(data, instrument)  # the loader accepts what we wrote
    return {**meta, "sha256": hashlib.sha256(data).hexdigest(), "parity_max_abs_diff": diff}


def with_restarts(model: Path, out: Path, restarts: int) -> str:
    """Write ``out``: the exported ``model`` with its best-effort restarts (``formulation.restarts``, in the
    formulation and in the training config it records) set to ``restarts``, its graph and every other entry as they
    were. Restarts are a serving setting training does not read: they are chosen after a held-out evaluation (the
    model card says which). Returns the new file's sha256 (a new model id: the solve of a best effort differs).

    :raises ValueError: for a negative count, or a file that is not an exported model.
    """
    if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < 0:
        raise ValueError(f"restarts: expected an integer >= 0, got {restarts!r}")
    graph = onnx.load(str(model))
    meta = {p.key: p.value for p in graph.metadata_props}
    if "endo_ik.formulation" not in meta:
        raise ValueError(f"{model}: not an exported model (no endo_ik.formulation in its metadata)")
    formulation = replace(Formulation.from_json(meta["endo_ik.formulation"]), restarts=restarts)
    meta["endo_ik.formulation"] = formulation.to_json()
    if "endo_ik.train_config" in meta:
        config = json.loads(meta["endo_ik.train_config"])
        config.setdefault("formulation", {})["restarts"] = restarts
        meta["endo_ik.train_config"] = config_from_dict(config).to_json()
    del graph.metadata_props[:]
    onnx.helper.set_model_props(graph, meta)
    onnx.checker.check_model(graph)
    data = graph.SerializeToString()
    OnnxPolicy.from_bytes(data, Instrument(parse_description(json.loads(meta["endo_ik.instrument"]))))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    return hashlib.sha256(data).hexdigest()
