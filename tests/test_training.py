"""Training smoke test: the real `endo-ik train` and `endo-ik export` on a tiny budget."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from stable_baselines3 import PPO

from service.cli import main
from service.core.description import load_description
from service.core.family import InstrumentFamily, Spread
from service.core.kinematics import Instrument
from service.solvers.onnx_policy import ModelMismatchError, OnnxPolicy
from service.solvers.policy import PolicySolver
from training.config import load_config
from training.export import export, parity_check, parity_observations
from training.train import train

TINY = 16_384  # two rollouts of 64 envs × 128 steps
# The tests of the trained run are `slow` (make test-slow, CI): the command line's refusals, the config and the
# reproducibility stay in `make test`.


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    # The shipped preset with short episodes, so that a tiny budget sees many of them end.
    raw = json.loads(Path("training/configs/shipped.json").read_text())
    raw["formulation"]["max_steps"] = 40
    config_path = out / "tiny.json"
    config_path.write_text(json.dumps(raw))
    assert main(["train", "--config", str(config_path), "--timesteps", str(TINY), "--name", "tiny", "--out", str(out),
                 "--export", str(out / "tiny.onnx"), "--no-progress"]) == 0
    return out / "tiny"


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_training_writes_metrics_checkpoints_and_the_learning_curve(run):
    assert (run / "model.zip").exists()
    assert (run / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    header = (run / "progress.csv").read_text().splitlines()[0]
    for column in ("curriculum/success_rate", "rollout/ep_rew_mean", "time/fps", "curriculum/goal_size_mm"):
        assert column in header
    assert list((run / "tb").glob("*/events.out.tfevents.*")) or list(run.glob("events.out.tfevents.*"))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["timesteps"] >= TINY
    assert sorted((run / "checkpoints").glob("step_*.zip"))


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_export_matches_the_sb3_policy_on_10000_observations(run):
    model = PPO.load(run / "model.zip", device="cpu")
    onnx_path = run.parent / "tiny.onnx"
    config = load_config(run / "config.json")
    observations = parity_observations(config, 10_000, seed=7)
    assert observations.shape == (10_000, config.formulation.observation_width(Instrument.default()))
    assert parity_check(model, onnx_path.read_bytes(), observations) <= 1e-5


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_exported_model_has_dynamic_batch_and_metadata(run):
    graph = onnx.load(str(run.parent / "tiny.onnx"))
    meta = {p.key: p.value for p in graph.metadata_props}
    assert meta["endo_ik.instrument_sha256"] == load_description().sha256
    assert json.loads(meta["endo_ik.train_config"])["name"] == "tiny"
    assert int(meta["endo_ik.timesteps"]) >= TINY
    form = json.loads(meta["endo_ik.formulation"])
    assert form["goal_size_mm"] > 0 and form["step_size_rad"] > 0
    policy = OnnxPolicy.load(run.parent / "tiny.onnx", Instrument.default())
    inst = Instrument.default()
    width, size = policy.formulation.action_size(inst), policy.formulation.observation_width(inst)
    assert policy(np.zeros((7, size), dtype=np.float32)).shape == (7, width)
    assert np.all(np.abs(policy(np.random.default_rng(0).normal(size=(100, size)).astype(np.float32))) <= 1.0)


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_the_exported_model_carries_the_family_it_was_trained_over(run):
    graph = onnx.load(str(run.parent / "tiny.onnx"))
    meta = {p.key: p.value for p in graph.metadata_props}
    family = InstrumentFamily.from_json(meta["endo_ik.family"])
    assert family == load_config(run / "config.json").instrument.family()
    assert family.spread == Spread(lengths=0.25, limits=0.25, theta_rad=0.02)  # the shipped preset's
    assert family.ranges["joints[2].a"] == pytest.approx((12.27 * 0.75, 12.27 * 1.25))
    # the run folder holds the description itself, whatever file named it
    assert json.loads((run / "config.json").read_text())["instrument"]["description"]["name"] == "i2snake-5dof"


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_loader_refuses_an_instrument_outside_the_models_family(run, tmp_path):
    raw = json.loads(Path("service/data/instrument.json").read_text())
    raw["joints"][2]["a"] = 13.0  # inside: +6 %
    inside = tmp_path / "inside.json"
    inside.write_text(json.dumps(raw))
    assert OnnxPolicy.load(run.parent / "tiny.onnx", Instrument.from_file(inside))
    raw["joints"][2]["a"] = 16.0  # outside: +30 %
    other = tmp_path / "other.json"
    other.write_text(json.dumps(raw))
    message = "joints[2].a = 16 mm is outside the model's range [9.2025, 15.3375] mm"
    with pytest.raises(ModelMismatchError, match=re.escape(message)) as err:
        OnnxPolicy.load(run.parent / "tiny.onnx", Instrument.from_file(other))
    assert err.value.parameter == "joints[2].a"
    with pytest.raises(ModelMismatchError, match=re.escape(message)):
        PolicySolver.load(run.parent / "tiny.onnx", instrument=Instrument.from_file(other))


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_loader_refuses_another_formulation_version_and_foreign_models(run, tmp_path):
    graph = onnx.load(str(run.parent / "tiny.onnx"))
    for prop in graph.metadata_props:
        if prop.key == "endo_ik.formulation_version":
            prop.value = "endo-ik-formulation/0"
    edited = tmp_path / "edited.onnx"
    onnx.save(graph, str(edited))
    with pytest.raises(ModelMismatchError, match="observation/step version"):
        OnnxPolicy.load(edited, Instrument.default())
    del graph.metadata_props[:]
    onnx.save(graph, str(edited))
    with pytest.raises(ModelMismatchError, match="not an endo-ik policy"):
        OnnxPolicy.load(edited, Instrument.default())
    with pytest.raises(FileNotFoundError):
        OnnxPolicy.load(tmp_path / "missing.onnx", Instrument.default())


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_resume_continues_from_the_latest_checkpoint(run, tmp_path):
    config = replace(load_config(run / "config.json"), total_timesteps=TINY + 8192)
    before = (run / "progress.csv").read_text().splitlines()
    run_dir = train(config, run.parent, resume=True, progress=False)
    assert json.loads((run_dir / "summary.json").read_text())["timesteps"] == TINY + 8192
    after = (run_dir / "progress.csv").read_text().splitlines()  # the metrics before the interruption kept
    steps = [int(float(row.split(",")[after[0].split(",").index("time/total_timesteps")])) for row in after[1:]]
    assert len(after) == len(before) + 1 and steps == sorted(steps) and steps[-1] == TINY + 8192


def test_training_is_reproducible_on_one_thread(tmp_path):
    config = replace(load_config("shipped"), total_timesteps=8192, name="a")
    a = train(config, tmp_path, progress=False)
    b = train(replace(config, name="b"), tmp_path, progress=False)
    pa = PPO.load(a / "model.zip", device="cpu").policy.state_dict()
    pb = PPO.load(b / "model.zip", device="cpu").policy.state_dict()
    assert torch.get_num_threads() == 1
    for key in pa:
        torch.testing.assert_close(pa[key], pb[key], rtol=0, atol=0)


@pytest.mark.slow  # the module\'s tiny training run (about 35 s) and what it exports
def test_export_refuses_when_parity_fails(run, tmp_path, monkeypatch):
    import training.export as ex

    monkeypatch.setattr(ex, "PARITY_ATOL", -1.0)  # any difference, even 0, now fails
    with pytest.raises(RuntimeError, match="parity"):
        export(run / "model.zip", tmp_path / "x.onnx", run, parity_n=100)
    assert not (tmp_path / "x.onnx").exists()


def test_config_overrides_apply_and_unknown_keys_are_refused():
    from training.config import with_overrides

    base = load_config("shipped")
    cfg = with_overrides(base, ["formulation.step_size_rad=0.02", "curriculum.levels=[[1, 1], [0.1, 0.1]]", "name=x"])
    assert cfg.formulation.step_size_rad == 0.02
    assert cfg.curriculum.levels == ((1, 1), (0.1, 0.1))
    assert cfg.name == "x"
    with pytest.raises(ValueError, match="unknown key 'step_size'"):
        with_overrides(base, ["formulation.step_size=0.02"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        with_overrides(base, ["formulation.step_size_rad"])
    with pytest.raises(ValueError, match="observation"):
        with_overrides(base, ["formulation.observation=raw"])


def _endo_ik(*argv: str, no_torch: bool = False) -> subprocess.CompletedProcess:
    """``endo-ik ARGV`` in a fresh interpreter; ``no_torch``: as if the training extras were not installed."""
    hide = "import sys; sys.modules['torch'] = None; " if no_torch else ""
    code = f"{hide}import sys; from service.cli import main; sys.exit(main({list(argv)!r}))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_without_the_training_extras_train_says_what_to_install_in_one_line(tmp_path):
    for argv in (["train", "--timesteps", "1", "--out", str(tmp_path)], ["export", str(tmp_path)]):
        out = _endo_ik(*argv, no_torch=True)
        assert out.returncode == 2 and out.stdout == "", out.stderr
        assert out.stderr.splitlines() == [f"endo-ik {argv[0]}: needs the training extras (torch is not installed): "
                                           "pip install 'endo-ik[train]'"]
    assert "train" in _endo_ik("--help", no_torch=True).stdout
    assert not list(tmp_path.iterdir())


def test_trains_user_errors_are_one_line_and_exit_code_2(tmp_path):
    for argv, message in ((["train", "--config", "nonesuch"], "config: no file 'nonesuch' and no preset"),
                          (["train", "--set", "formulation.step_size=1"], "unknown key 'step_size'"),
                          (["train", "--resume", "--out", str(tmp_path), "--name", "none"], "resume: no checkpoint"),
                          (["export", str(tmp_path / "none")], "no ")):
        out = _endo_ik(*argv)
        assert out.returncode == 2 and len(out.stderr.splitlines()) == 1, out.stderr
        assert out.stderr.startswith(f"endo-ik {argv[0]}: ") and message in out.stderr, out.stderr
    assert not list(tmp_path.iterdir())  # refused before anything was written
