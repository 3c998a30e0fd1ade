"""Instrument families: a model serves the instruments inside its family, zero-shot, and refuses the others by name."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from service.core.description import InstrumentDescription, load_description, parse_description
from service.core.family import FamilyError, InstrumentFamily, Spread, parameters
from service.core.kinematics import Instrument
from service.solvers.onnx_policy import ModelMismatchError, model_info, shipped_model_path
from service.solvers.policy import PolicySolver
from service.solvers.result import pose_errors
from training.config import TrainConfig, load_config
from training.env import BatchedIKEnv

TABLE_I = load_description()
SHIPPED_SPREAD = Spread(lengths=0.25, limits=0.25, theta_rad=0.02)


def _scaled(description: InstrumentDescription, name: str, factor: float) -> InstrumentDescription:
    family = InstrumentFamily.exact(description)
    return family.with_parameters({name: parameters(description)[name] * factor})


def test_a_family_around_table_i_has_the_issues_ranges_and_keeps_the_structure_fixed():
    family = InstrumentFamily.around(TABLE_I, SHIPPED_SPREAD)
    assert family.structure == ("prismatic", "rolling", "rolling", "rolling", "revolute")
    assert family.ranges["joints[2].a"] == pytest.approx((9.2025, 15.3375))
    assert family.ranges["joints[1].rolling_radius"] == pytest.approx((2.1375, 3.5625))
    assert family.ranges["tool_length"] == pytest.approx((7.09 * 0.75, 7.09 * 1.25))
    assert family.ranges["joints[0].upper"] == pytest.approx((15.0, 25.0))
    assert family.ranges["joints[1].lower"] == pytest.approx((-1.1, -0.66))
    assert family.ranges["joints[4].theta"] == pytest.approx((np.pi / 2 - 0.02, np.pi / 2 + 0.02))
    for fixed in ("joints[1].alpha", "joints[3].theta_off", "joints[0].a", "joints[1].d"):
        lo, hi = family.ranges[fixed]
        assert lo == hi  # twists, θ_off and zero lengths are the structure


def test_samples_lie_inside_and_differ_and_the_family_round_trips_through_json():
    family = InstrumentFamily.around(TABLE_I, SHIPPED_SPREAD)
    rng = np.random.default_rng(3)
    drawn = [family.sample(rng) for _ in range(200)]
    assert all(family.contains(d) for d in drawn)
    assert len({d.sha256 for d in drawn}) == 200
    assert InstrumentFamily.from_json(family.to_json()) == family
    assert InstrumentFamily.exact(TABLE_I).contains(TABLE_I)
    assert not InstrumentFamily.exact(TABLE_I).contains(_scaled(TABLE_I, "tool_length", 1.001))


@pytest.mark.parametrize(("name", "factor", "parameter"), [
    ("joints[2].a", 1.3, "joints[2].a"),
    ("joints[1].rolling_radius", 0.7, "joints[1].rolling_radius"),
    ("tool_length", 1.26, "tool_length"),
    ("joints[3].upper", 1.3, "joints[3].upper"),
    ("joints[4].alpha", 0.99, "joints[4].alpha"),
])
def test_a_description_outside_the_family_is_refused_naming_the_parameter_its_value_and_range(name, factor,
                                                                                             parameter):
    family = InstrumentFamily.around(TABLE_I, SHIPPED_SPREAD)
    outside = _scaled(TABLE_I, name, factor)
    with pytest.raises(FamilyError) as err:
        family.check(outside)
    value = parameters(outside)[name]
    assert err.value.parameter == parameter and f"{name} = {value:.6g}" in str(err.value)
    assert "outside the model's range" in str(err.value)


def test_the_shipped_model_refuses_outside_its_family_and_another_structure_with_the_parameter_named():
    family = model_info(shipped_model_path()).family
    assert family.spread == SHIPPED_SPREAD  # the shipped model was trained over the issue's family
    lo, hi = family.ranges["joints[2].a"]
    too_long = _scaled(TABLE_I, "joints[2].a", 1.4)
    with pytest.raises(ModelMismatchError, match=re.escape(f"[{lo:.6g}, {hi:.6g}] mm")) as err:
        PolicySolver.load(shipped_model_path(), instrument=Instrument(too_long))
    assert err.value.parameter == "joints[2].a" and "17.178 mm" in str(err.value)
    # without a model named, the one shared across structures serves it (its links reach 25 mm)
    shared = model_info(shipped_model_path().parent / "policy_shared.onnx").model_id
    assert PolicySolver.load(None, instrument=Instrument(too_long)).model_id == shared
    swapped = replace(TABLE_I, joints=(TABLE_I.joints[0], TABLE_I.joints[1], TABLE_I.joints[4], TABLE_I.joints[3],
                                       TABLE_I.joints[2]))
    with pytest.raises(ModelMismatchError, match="structure: the model serves 5 joints") as err:
        PolicySolver.load(shipped_model_path(), instrument=Instrument(swapped))
    assert err.value.parameter == "structure"


def _variants(n: int, seed: int, tmp_path: Path) -> list[Path]:
    """``n`` recalibrated Table I instruments written as description files: every parameter of the family drawn
    anew (lengths, radii, the tool, each limit, θ offsets), with a generator the training never used."""
    family = InstrumentFamily.around(TABLE_I, SHIPPED_SPREAD)
    rng = np.random.default_rng(seed)
    paths = []
    for i in range(n):
        variant = replace(family.sample(rng), name=f"recalibrated-{i}",
                          provenance=(("calibration", f"generated by tests/test_family.py, seed {seed}"),))
        path = tmp_path / f"variant_{i}.json"
        path.write_text(json.dumps(variant.to_dict()))
        paths.append(path)
    return paths


def test_the_shipped_model_reaches_recalibrated_variants_it_has_never_seen(tmp_path):
    """The issue's acceptance: ≥ 99.9 % of random targets from random starts within 0.01 mm and 0.01°, no joint
    outside the variant's limits, through ``PolicySolver.load(None, instrument=Instrument.from_file(f))``."""
    reached, total, outside = 0, 0, 0
    rng = np.random.default_rng(99)
    for path in _variants(10, seed=20261216, tmp_path=tmp_path):
        inst = Instrument.from_file(path)
        solver = PolicySolver.load(None, instrument=inst)
        assert solver.model_id == PolicySolver.load().model_id  # the shipped model: its family covers the variant
        for _ in range(500):
            target = inst.fk(inst.random_q(rng))
            r = solver.solve(target, inst.random_q(rng))
            pos, ori = pose_errors(inst, r.q, target)
            reached += int(pos <= 0.01 and ori <= 0.01)
            outside += int(not np.all(inst.within_limits(r.path)))
            total += 1
    assert outside == 0
    assert reached / total >= 0.999, f"{reached} of {total}"


def test_training_draws_an_instrument_of_the_family_for_every_episode():
    config = load_config("shipped")
    env = BatchedIKEnv(config, n_envs=8)
    env.reset()
    family = config.instrument.family()
    first = [inst.description.sha256 for inst in env.batch.kin.instruments]
    assert len(set(first)) == 8 and all(family.contains(i.description) for i in env.batch.kin.instruments)
    for i, inst in enumerate(env.batch.kin.instruments):  # each environment's target is its own instrument's
        assert np.allclose(env.batch.kin.fk_batch(env.batch.q)[i], inst.fk(env.batch.q[i]), atol=1e-12)
    env.batch.reset([0])
    assert env.batch.kin.instruments[0].description.sha256 != first[0]
    fixed = BatchedIKEnv(TrainConfig(), n_envs=4)  # the default spread is zero: Table I alone
    fixed.reset()
    assert {i.description.sha256 for i in fixed.batch.kin.instruments} == {TABLE_I.sha256}


def test_a_description_file_round_trips_and_a_family_member_parses_back_identical():
    member = InstrumentFamily.around(TABLE_I, SHIPPED_SPREAD).sample(np.random.default_rng(0))
    assert parse_description(json.loads(json.dumps(member.to_dict()))) == member
