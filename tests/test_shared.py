"""The model shared across joints: its observation, its network, its family, its restarts, and serving a structure
it was never trained on, with the shipped model (``service/data/policy_shared.onnx``) and real onnxruntime."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from service.core.description import load_description
from service.core.family import FamilyError, InstrumentFamily, StructureFamily, family_from_json
from service.core.kernels.layout import JOINT_FEATURES, JOINT_GLOBALS, NEWTON_CLIP, NEWTON_MM_PER_RAD
from service.core.kinematics import Instrument
from service.core.policy_step import measure, observe
from service.core.structure import rest_axes
from service.edge.wire import pack, pose_fields
from service.solvers.gauss_newton import GaussNewtonConfig, GaussNewtonSolver
from service.solvers.onnx_policy import ModelMismatchError, OnnxPolicy, model_for, model_info, shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.restarts import restart_starts
from service.solvers.result import Tolerance
from tests.zenoh_helpers import client, query, start_service, stop_service
from training.config import load_config
from training.shared import JointsNetwork, ServingGraph, StructureVecEnv
from training.structures import JOINT_COUNTS, random_structure

SHARED = shipped_model_path().parent / "policy_shared.onnx"
HELD_OUT = Path("tests/data/held_out_6.json")
TOL = Tolerance(0.01, 0.01)
CONFIG = load_config("shared")


def _chains(seed: int = 1000) -> list[Instrument]:
    """One held-out random chain per joint count (seeds the training pool does not use), and Table I."""
    rng = np.random.default_rng(seed)
    return [Instrument(random_structure(rng, n, name=f"held-out-{n}")) for n in JOINT_COUNTS] + [Instrument.default()]


@pytest.mark.parametrize("inst", _chains(), ids=lambda i: f"{i.dof}-joints")
def test_the_fused_loop_is_the_plain_loop_bit_for_bit_on_any_chain(inst):
    """The joints observation, the Newton action with its active set and the residual step: the compiled loop and
    the numpy definitions (training's) give the same path on chains of 3 to 8 joints."""
    fused = PolicySolver.load(SHARED, inst, polish=None, restarts=0)
    plain = PolicySolver.load(SHARED, inst, fused=False, polish=None, restarts=0)
    rng = np.random.default_rng(inst.dof)
    for _ in range(20):
        target, start = inst.fk(inst.random_q(rng) * rng.uniform(1.0, 1.2)), inst.random_q(rng)
        a, b = fused.solve(target, start, TOL), plain.solve(target, start, TOL)
        assert a.status == b.status and a.steps == b.steps
        np.testing.assert_array_equal(a.path, b.path)


def test_the_joints_observation_is_each_joints_own_block():
    inst = _chains()[3]  # six joints
    rng = np.random.default_rng(3)
    q = inst.random_q(rng, 4)
    m = measure(inst, q, inst.fk_batch(inst.random_q(rng, 4)))
    obs = observe(CONFIG.formulation, inst, q, m)
    assert obs.shape == (4, JOINT_GLOBALS + inst.dof * JOINT_FEATURES) and obs.dtype == np.float32
    blocks = obs[:, JOINT_GLOBALS:].reshape(4, inst.dof, JOINT_FEATURES)
    assert np.all(blocks[:, :, 0] == 1.0)  # present
    q_unit = 2 * (q - inst.lower) / (inst.upper - inst.lower) - 1
    np.testing.assert_allclose(blocks[:, :, 1], q_unit, atol=1e-6)
    types = np.array([[t == "prismatic", t == "rolling", t == "revolute"] for t in inst.joint_types], dtype=np.float32)
    assert np.array_equal(blocks[0, :, 4:7], types)
    np.testing.assert_allclose(blocks[0, :, 13], np.arange(inst.dof) / (inst.dof - 1))
    # the Jacobian's columns, per full action: the tip's motion if joint j alone moved by its step
    jac = inst.jacobian(q[0])
    eps = np.where(np.array(inst.joint_types) == "prismatic", CONFIG.formulation.trans_step_size_mm,
                   CONFIG.formulation.step_size_rad)
    np.testing.assert_allclose(blocks[0, :, 7:10], (jac[:3] * eps).T / 10.0, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(blocks[0, :, 10:13], (jac[3:] * eps).T, rtol=1e-5, atol=1e-6)


def test_the_newton_action_leaves_out_a_joint_that_a_limit_holds():
    """A joint at its upper limit that the error pushes further up: its Newton action is 0 and the others are the
    damped step of the chain without it (the active set); without the active set it would ask for motion."""
    inst = Instrument.default()
    form = CONFIG.formulation
    at_limit = np.array([10.0, inst.upper[1], 0.0, 0.0, 0.0])
    past = inst.fk(np.array([10.0, inst.upper[1] + 0.3, 0.0, 0.0, 0.0]))  # beyond the limit: pushed outward, held
    inside = inst.fk(np.array([10.0, inst.upper[1] - 0.3, 0.1, 0.0, 0.0]))  # below it: pulled inward, free
    for q_now, tgt, held in ((at_limit, past, True), (at_limit, inside, False)):
        m = measure(inst, q_now[None], tgt)
        newton = observe(form, inst, q_now[None], m)[0, JOINT_GLOBALS:].reshape(inst.dof, JOINT_FEATURES)[:, 3]
        w = np.array([1, 1, 1] + [NEWTON_MM_PER_RAD ** 2] * 3)
        jac = inst.jacobian(q_now)
        e = m.error[0]
        free = np.ones(inst.dof, dtype=bool)
        if held:
            free[1] = False
        jf = jac[:, free]
        dq = np.zeros(inst.dof)
        dq[free] = np.linalg.solve(jf.T @ (w[:, None] * jf) + form.newton_damping ** 2 * np.eye(free.sum()),
                                   jf.T @ (w * e))
        eps = np.where(np.array(inst.joint_types) == "prismatic", form.trans_step_size_mm, form.step_size_rad)
        s = min(1.0, max(m.position_mm[0] / form.step_scale_position_mm,
                         m.orientation_deg[0] / form.step_scale_orientation_deg))
        expected = np.clip(dq / (eps * s), -NEWTON_CLIP, NEWTON_CLIP) / NEWTON_CLIP
        np.testing.assert_allclose(newton, expected, rtol=1e-4, atol=1e-6)
        assert (newton[1] == 0.0) == held


def test_the_network_reads_any_number_of_joints_and_padding_changes_nothing():
    torch.manual_seed(0)
    net = JointsNetwork(32)
    torch.nn.init.normal_(net.out.weight)  # not the zero start: an output to compare
    graph = ServingGraph(net)
    rng = np.random.default_rng(1)
    for inst in _chains()[:6]:
        q = inst.random_q(rng, 3)
        obs = observe(CONFIG.formulation, inst, q, measure(inst, q, inst.fk_batch(inst.random_q(rng, 3))))
        padded = np.zeros((3, JOINT_GLOBALS + 8 * JOINT_FEATURES), dtype=np.float32)
        padded[:, : obs.shape[1]] = obs
        with torch.no_grad():
            a = net(torch.as_tensor(obs)).numpy()
            b = net(torch.as_tensor(padded)).numpy()
            c = np.concatenate([graph(torch.as_tensor(row[None])).numpy() for row in obs])
        assert a.shape == (3, inst.dof) and np.abs(a).max() > 1e-3
        np.testing.assert_allclose(b[:, : inst.dof], a, atol=1e-6)
        assert np.all(b[:, inst.dof:] == 0.0)  # an absent joint gets no action
        np.testing.assert_allclose(c, a, atol=1e-6)


def test_the_shipped_shared_model_takes_any_joint_count_and_names_the_structures_it_serves():
    info = model_info(SHARED)
    family = info.family
    assert isinstance(family, StructureFamily) and family.joint_counts == (3, 8)
    assert family_from_json(family.to_json()) == family
    rng = np.random.default_rng(4)
    for inst in _chains():
        policy = OnnxPolicy.load(SHARED, inst)
        q = inst.random_q(rng, 2)
        obs = observe(policy.formulation, inst, q, measure(inst, q, inst.fk_batch(inst.random_q(rng, 2))))
        assert policy(obs).shape == (2, inst.dof)  # a batch runs row by row through the one-row graph
    folded = Instrument.default().description
    bent = replace(folded, joints=(folded.joints[0], replace(folded.joints[1], alpha=0.4), *folded.joints[2:]))
    with pytest.raises(ModelMismatchError, match="straight at rest") as err:
        OnnxPolicy.load(SHARED, Instrument(bent))
    assert err.value.parameter == "structure"


def test_the_structure_family_names_what_it_refuses():
    family = model_info(SHARED).family
    assert isinstance(family, StructureFamily)
    rng = np.random.default_rng(8)
    for n in JOINT_COUNTS:  # random chains and the family around each: inside
        chain = random_structure(rng, n)
        assert family.contains(chain)
        assert family.contains(InstrumentFamily.around(chain, CONFIG.instrument.spread).sample(rng))
    assert family.contains(Instrument.default().description) and family.contains(load_description("snake-6dof"))
    chain = random_structure(rng, 5)
    long_link = replace(chain, joints=(*chain.joints[:2], replace(chain.joints[2], a=40.0), *chain.joints[3:]))
    with pytest.raises(FamilyError, match=r"joints\[2\].a = 40 mm is outside the model's range \[0.75, 25\] mm"):
        family.check(long_link)
    # a roll's limits and a bend's have their own ranges: a roll of ±3.1 rad is inside, a bend of ±2.5 is not
    axes = rest_axes(Instrument(chain))
    roll, bend = axes.index("roll"), axes.index("bend")
    rolled = replace(chain, joints=tuple(replace(j, lower=-3.1, upper=3.1) if i == roll else j
                                         for i, j in enumerate(chain.joints)))
    assert family.contains(rolled)
    bent = replace(chain, joints=tuple(replace(j, lower=-2.5, upper=2.5) if i == bend else j
                                       for i, j in enumerate(chain.joints)))
    with pytest.raises(FamilyError, match=rf"joints\[{bend}\].lower = -2.5 rad: its size 2.5 rad is outside the "
                                          r"model's range \[0.375, 1.9635\] rad"):
        family.check(bent)


def test_model_for_prefers_the_structures_own_model_and_serves_a_new_one_with_the_shared():
    assert model_for(Instrument.default()) == shipped_model_path()
    assert model_for(Instrument.from_file("snake-6dof")).name == "snake6.onnx"
    assert model_for(Instrument.from_file(HELD_OUT)) == SHARED


def test_restarts_reach_what_one_start_misses_with_a_bounded_path_from_the_request_start():
    inst = Instrument.from_file(HELD_OUT)
    one = PolicySolver.load(SHARED, inst, restarts=0, polish=None)
    again = PolicySolver.load(SHARED, inst, restarts=8, polish=None)
    gn = GaussNewtonSolver(inst)
    gn_again = GaussNewtonSolver(inst, GaussNewtonConfig(pose_restarts=8))
    rng = np.random.default_rng(11)
    missed = rescued = gn_missed = gn_rescued = 0
    bounds = np.where(np.array(inst.joint_types) == "prismatic", 1.0, 0.05) * (1 + 1e-9)
    eps = np.where(np.array(inst.joint_types) == "prismatic", 10.0, 0.5) * (1 + 1e-9)
    for _ in range(150):
        target, start = inst.fk(inst.random_q(rng)), inst.random_q(rng)
        a, b = one.solve(target, start, TOL), again.solve(target, start, TOL)
        if a.status == "reached":  # no restart: the same answer
            np.testing.assert_array_equal(a.path, b.path)
            continue
        missed += 1
        rescued += b.status == "reached"
        assert b.steps > a.steps  # the restarts' steps counted
        np.testing.assert_array_equal(b.path[0], inst.clamp(start))
        assert np.all(inst.within_limits(b.path)) and np.all(np.isfinite(b.path))
        moves = np.abs(np.diff(b.path, axis=0))
        assert np.all(moves <= eps)  # policy steps, and the move to the restart's start in command bounds
        gn_missed += gn.solve(target, start, TOL).status != "reached"
        gn_rescued += gn_again.solve(target, start, TOL).status == "reached"
    assert missed >= 3 and rescued >= 0.8 * missed, (missed, rescued)
    assert gn_rescued >= 1, (gn_missed, gn_rescued)
    assert len(restart_starts(inst, again.formulation.restarts)) == 8
    np.testing.assert_array_equal(restart_starts(inst, 8), restart_starts(inst, 8))
    assert bounds.shape == (inst.dof,)


def test_held_out_chains_are_reached_zero_shot_inside_the_limits():
    """A sample of the held-out evaluation (experiments/shared_eval.py has the full one): chains of 4, 5 and 6 joints
    drawn from a seed the training pool does not use, 100 targets each from random starts, as served."""
    rng = np.random.default_rng(1000)
    for n in (4, 5, 6):
        inst = Instrument(random_structure(rng, n))
        solver = PolicySolver.load(SHARED, inst)
        targets, starts = inst.fk(inst.random_q(rng, 100)), inst.random_q(rng, 100)
        results = [solver.solve(targets[i], starts[i], TOL) for i in range(100)]
        assert sum(r.status == "reached" for r in results) >= 97, n
        for r in results:
            assert np.all(inst.within_limits(r.path)) and np.all(np.isfinite(r.path))


def test_the_environment_pads_each_group_to_the_longest_chain(tmp_path):
    config = replace(CONFIG, structures=replace(CONFIG.structures, pool_per_count=2, groups=4, envs_per_group=3,
                                                switch_every=5))
    env = StructureVecEnv(config)
    obs = env.reset()
    assert obs.shape == (12, JOINT_GLOBALS + 8 * JOINT_FEATURES)
    for g, batch in enumerate(env.groups):
        rows = obs[3 * g: 3 * g + 3, JOINT_GLOBALS:].reshape(3, 8, JOINT_FEATURES)
        assert np.all(rows[:, : batch.instrument.dof, 0] == 1.0) and np.all(rows[:, batch.instrument.dof:] == 0.0)
    rng = np.random.default_rng(0)
    ended = []
    for _ in range(5):
        env.step_async(rng.uniform(-1, 1, (12, 8)))
        obs, rewards, dones, infos = env.step_wait()
        assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards))
        ended += [info for info, done in zip(infos, dones, strict=True) if done]
    assert dones.all()  # the fifth step moves every group to another structure
    switched = [i for i in ended if "reachable" not in i]
    assert switched and all(i["TimeLimit.truncated"] and "terminal_observation" in i for i in switched)


def test_a_structure_no_model_was_trained_on_is_served_over_zenoh(tmp_path):
    inst = Instrument.from_file(HELD_OUT)
    settings = tmp_path / "settings.json"
    settings.write_text(json.dumps({"instruments": [{"name": "arm", "description": str(HELD_OUT.resolve())}]}))
    svc = start_service(tmp_path, "--settings", str(settings), instrument="arm")
    rng = np.random.default_rng(6)
    try:
        with client(svc.port, instrument="arm") as (session, _joints, _results):
            reached = 0
            for k in range(10):
                ok, r = query(session, "endo/ik/arm/solve", pack({"id": f"arm-{k}", **pose_fields(inst.fk(
                    inst.random_q(rng))), "seed": inst.random_q(rng).tolist()}))
                assert ok and r["instrument"] == "arm" and r["model"] == model_info(SHARED).model_id, r
                assert len(r["q"]) == 6 and np.all(inst.within_limits(np.array(r["q"])))
                reached += r["status"] == "reached"
            assert reached >= 9
    finally:
        stop_service(svc)


def test_a_run_over_structures_trains_resumes_and_exports_a_graph_for_any_joint_count(tmp_path):
    """The real `endo-ik train` over structures on a tiny budget, resumed, then `endo-ik export`: the graph takes
    chains of 3 and 8 joints, the loader serves them, and the family it carries names the structures."""
    from service.cli import main

    sets = ["structures.pool_per_count=1", "structures.groups=2", "structures.envs_per_group=4", "ppo.n_steps=16",
            "ppo.batch_size=64", "checkpoint_every=128"]
    argv = ["train", "--config", "shared", "--out", str(tmp_path), "--name", "tiny", "--no-progress",
            *(x for s in sets for x in ("--set", s))]
    assert main([*argv, "--timesteps", "128"]) == 0
    assert main([*argv, "--timesteps", "256", "--resume"]) == 0
    run = tmp_path / "tiny"
    assert json.loads((run / "summary.json").read_text())["timesteps"] == 256
    assert main(["export", str(run), "--out", str(tmp_path / "tiny.onnx")]) == 0
    info = model_info(tmp_path / "tiny.onnx")
    assert isinstance(info.family, StructureFamily) and info.family.joint_counts == (3, 8)
    rng = np.random.default_rng(2)
    for n in (3, 8):
        inst = Instrument(random_structure(rng, n))
        r = PolicySolver.load(tmp_path / "tiny.onnx", inst).solve(inst.fk(inst.random_q(rng)), inst.random_q(rng))
        assert len(r.q) == n and np.all(inst.within_limits(r.path))


def test_the_polish_ends_where_a_redundant_chains_normal_equations_are_singular():
    """Seven joints, a target at the tip's own position turned 20°: the best effort's measure (k = 1.5) weighs the
    vanishing position error without bound, its normal equations are singular to machine precision, and the polish
    ends with the configuration it has instead of raising (the shared model's best efforts met it on held-out
    chains)."""
    from scipy.spatial.transform import Rotation

    from service.core.kernels.layout import chain_array
    from service.core.kernels.polish import polish

    rng = np.random.default_rng(5)
    inst = Instrument(random_structure(rng, 7))
    q = inst.random_q(rng)
    target = inst.fk(q)
    target[:3, :3] = Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix() @ target[:3, :3]
    out = q.copy()
    polish(out, target, chain_array(inst), float(np.degrees(0.2)), 1.5, 1e-3, 100, 0.0, 0.0)
    assert np.all(np.isfinite(out)) and np.all(inst.within_limits(out))
