"""The wire contract: schemas, their examples, and every kind of bad input refused by name."""

from __future__ import annotations

import json
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
from jsonschema import Draft202012Validator

from service.core.kinematics import FieldError, check_finite_array, check_transform
from service.edge.wire import (
    SCHEMA_NAMES,
    WireError,
    Workspace,
    check_schema,
    decode_joint_state,
    decode_target,
    pack,
    schema,
)
from service.edge.wire_examples import BAD, valid

ROOT = Path(__file__).parents[1]


@pytest.fixture(scope="module")
def workspace(instrument):
    return Workspace.of(instrument)


@pytest.mark.parametrize("name", SCHEMA_NAMES)
def test_every_schema_is_valid_and_its_examples_validate(name):
    s = schema(name)
    Draft202012Validator.check_schema(s)
    assert s["examples"], f"{name} has no examples"
    for example in s["examples"]:
        check_schema(name, example)


def test_the_readmes_example_messages_validate():
    text = (ROOT / "README.md").read_text()
    # Fenced blocks tagged with their schema: ```json target_pose
    blocks = re.findall(r"```json (\w+)\n(.*?)```", text, flags=re.S)
    for name, block in blocks:
        check_schema(name, json.loads(block))
    assert {name for name, _ in blocks} >= {"target_pose", "joint_command", "ik_result"}


def test_a_valid_target_decodes_to_its_pose(instrument, workspace):
    q = np.array([10.0, 0.2, -0.1, 0.3, 0.4])
    T = instrument.fk(q)
    from service.core.rotations import quaternion_from_matrix

    msg = valid(position=T[:3, 3].tolist(), orientation=quaternion_from_matrix(T[:3, :3]).tolist(),
                seed=[1.0, 0, 0, 0, 0], tolerance={"position_mm": 0.05, "orientation_deg": 0.1},
                allow_approximate=True, stamp_ns=5)
    r = decode_target(pack(msg), instrument, workspace)
    np.testing.assert_allclose(r.target2base, T, atol=1e-12)
    assert r.id == "t1" and r.allow_approximate and r.stamp_ns == 5
    assert r.tolerance is not None and r.tolerance.position_mm == 0.05
    by_matrix = decode_target(pack({"id": 7, "matrix": T.tolist()}), instrument, workspace)
    np.testing.assert_array_equal(by_matrix.target2base, T)


@pytest.mark.parametrize(("case", "payload", "field", "fragment"), BAD, ids=[b[0] for b in BAD])
def test_bad_targets_are_refused_naming_the_field(instrument, workspace, case, payload, field, fragment):
    with pytest.raises(WireError) as err:
        decode_target(payload, instrument, workspace)
    assert err.value.field.startswith(field), str(err.value)
    assert fragment in str(err.value)


def test_improper_and_skewed_matrices_are_refused(instrument, workspace):
    with pytest.raises(WireError, match="determinant"):
        mirrored = instrument.fk(np.zeros(5))
        mirrored[:3, 0] *= -1
        decode_target(pack({"id": 1, "matrix": mirrored.tolist()}), instrument, workspace)
    T = instrument.fk(np.zeros(5))
    T[0, 1] += 1e-3
    with pytest.raises(WireError, match="orthonormal"):
        decode_target(pack({"id": 1, "matrix": T.tolist()}), instrument, workspace)
    T = instrument.fk(np.zeros(5))
    T[3, 3] = 2.0
    with pytest.raises(WireError, match=r"last row"):
        decode_target(pack({"id": 1, "matrix": T.tolist()}), instrument, workspace)


def test_slightly_outside_the_workspace_is_served_as_best_effort(instrument, workspace):
    top = float(workspace.upper_mm[2])
    r = decode_target(pack(valid(position=[0.0, 0.0, top + 5.0])), instrument, workspace)
    assert r.target2base[2, 3] == pytest.approx(top + 5.0)


def test_joint_states_are_checked(instrument):
    q = decode_joint_state(msgpack.packb({"q": [1.0, 0, 0, 0, 0.88 + 1e-9]}), instrument)
    assert q[4] == 0.88
    with pytest.raises(WireError, match="outside the joint limits"):
        decode_joint_state(msgpack.packb({"q": [25.0, 0, 0, 0, 0]}), instrument)
    with pytest.raises(WireError, match="finite"):
        decode_joint_state(msgpack.packb({"q": [float("nan"), 0, 0, 0, 0]}), instrument)


def test_a_kinematics_check_names_its_field_and_the_decoder_passes_the_same_field_on(instrument, workspace):
    """The field travels as an attribute (FieldError), not as text to split; WireError is one."""
    T = instrument.fk(np.zeros(5))
    T[3, 2] = 1.0
    with pytest.raises(FieldError) as checked:
        check_transform(T, "matrix", batch=False)
    assert checked.value.field == "matrix[3]" and checked.value.problem.startswith("last row must be")
    assert str(checked.value) == f"{checked.value.field}: {checked.value.problem}"
    with pytest.raises(WireError) as decoded:
        decode_target(pack({"id": 1, "matrix": T.tolist()}), instrument, workspace)
    assert (decoded.value.field, decoded.value.problem) == (checked.value.field, checked.value.problem)
    assert isinstance(decoded.value, FieldError) and isinstance(decoded.value, ValueError)
    with pytest.raises(FieldError) as finite:
        check_finite_array([0.0, float("nan")], "position: x", (2,), batch=False)  # a name with ": " in it
    assert finite.value.field == "position: x" and finite.value.problem.startswith("expected finite values")
