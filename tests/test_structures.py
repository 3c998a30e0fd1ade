"""The structure distribution (training/structures.py): random chains of 3–8 joints, straight at rest."""

from __future__ import annotations

import itertools
import json
from importlib import resources

import numpy as np
import pytest

from service.core.description import parse_description
from service.core.kinematics import Instrument
from training.structures import JOINT_COUNTS, RANGES, random_structure, rest_axes


def _table_i() -> dict:
    raw: dict = json.loads(resources.files("service").joinpath("data/instrument.json").read_text())
    return raw


def test_table_i_is_straight_at_rest_with_three_bends_and_a_roll():
    assert rest_axes(Instrument.default()) == ["insertion", "bend", "bend", "bend", "roll"]


def test_a_chain_that_ends_on_a_bend_or_bends_at_rest_is_not_straight():
    raw = _table_i()
    raw["joints"] = raw["joints"][:4]  # no distal roll: the tool turns with pitch_2's axis, across the instrument
    assert rest_axes(Instrument(parse_description(raw))) is None
    raw = _table_i()
    raw["joints"][2]["theta"] = 0.4  # yaw's link no longer along the instrument at rest
    assert rest_axes(Instrument(parse_description(raw))) is None


@pytest.mark.parametrize("n", JOINT_COUNTS)
def test_random_structures_are_straight_instruments_of_the_count_asked(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(5):
        description = random_structure(rng, n)
        inst = Instrument(description)
        axes = rest_axes(inst)
        assert inst.dof == n and axes is not None
        assert axes[-1] == "roll" and "bend" in axes
        assert all(not (a == b == "roll") for a, b in itertools.pairwise(axes))
        assert "insertion" not in axes[1:]  # an insertion comes first or not at all
        _, tip = inst._frames(np.zeros((1, n)))
        np.testing.assert_allclose(tip[0, :2, 3], 0.0, atol=1e-9)  # the tip on the axis, the tool along it
        assert tip[0, 2, 3] > 0 and tip[0, 2, 2] == pytest.approx(1.0)
        for joint, axis in zip(description.joints, axes, strict=True):
            if axis == "insertion":
                assert joint.lower == 0.0 and 10.0 <= joint.upper <= 80.0
            else:  # a bend's limits from the bends' range, a roll's from the rolls'
                low, high = RANGES[f"{axis}_limit_rad"]
                assert joint.lower == -joint.upper and low <= joint.upper <= high
            if joint.type == "rolling":
                assert 1.5 <= joint.rolling_radius <= 4.0
        assert parse_description(description.to_dict()).sha256 == description.sha256  # a description like any


def test_the_distribution_has_every_joint_type_and_is_reproducible_from_its_seed():
    kinds: set[str] = set()
    first = [random_structure(np.random.default_rng(7), n).sha256 for n in JOINT_COUNTS]
    again = [random_structure(np.random.default_rng(7), n).sha256 for n in JOINT_COUNTS]
    assert first == again
    rng = np.random.default_rng(8)
    for n in JOINT_COUNTS:
        for _ in range(4):
            kinds.update(j.type for j in random_structure(rng, n).joints)
    assert kinds == {"prismatic", "rolling", "revolute"}


def test_a_joint_count_outside_three_to_eight_is_refused():
    with pytest.raises(ValueError, match="n_joints"):
        random_structure(np.random.default_rng(0), 9)
