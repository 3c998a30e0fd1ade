"""The wire contract: schemas, their examples, and every kind of bad input refused by name."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from service.core.kinematics import FieldError, check_finite_array, check_transform
from service.edge.wire import (
    SCHEMA_NAMES,
    WireError,
    Workspace,
    check_schema,
    common_target,
    decode_joint_state,
    decode_message,
    decode_target,
    full_target,
    pack,
    pose_fields,
    schema,
)
from tests.pages import guide_text
from tests.wire_examples import BAD, valid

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


def test_the_guides_example_messages_validate():
    text = guide_text()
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


@pytest.mark.parametrize(("value", "shown"), [(None, "null"), (True, "true"), ("1", "'1'")])
def test_a_value_of_the_wrong_type_is_named_as_the_sender_wrote_it(instrument, workspace, value, shown):
    """JSON's ``null`` (msgpack's nil) reads ``null``, not Python's ``None``."""
    for payload in (pack({**valid(), "position": [value, 0.0, 56.5]}),
                    json.dumps({**valid(), "position": [value, 0.0, 56.5]}).encode()):
        with pytest.raises(WireError) as err:
            decode_target(payload, instrument, workspace)
        assert str(err.value) == f"position[0]: {shown} is not of type 'number'"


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


# -- JSON beside msgpack: one contract, two encodings ------------------------------------------------------------


def _as_json(payload: bytes) -> bytes | None:
    """A msgpack payload's map as JSON text, when it is one JSON can carry (finite numbers, no bytes)."""
    try:
        message = msgpack.unpackb(payload)
        return json.dumps(message, allow_nan=False).encode()
    except (ValueError, TypeError, msgpack.UnpackException):
        return None


@pytest.mark.parametrize(("encoding", "expected"), [
    ("application/msgpack", "msgpack"), ("application/x-msgpack", "msgpack"), ("application/json", "json"),
    ("text/json", "json"), ("application/json;charset=utf-8", "json"),
])
def test_a_declared_encoding_decides(encoding, expected):
    from service.edge.wire import wire_format

    assert wire_format(b'{"id": 1}', encoding) == expected
    assert wire_format(pack(valid()), encoding) == expected


@pytest.mark.parametrize("encoding", [None, "", "zenoh/bytes", "zenoh/string", "text/plain", "application/cbor"])
def test_otherwise_the_content_decides(encoding):
    """UTF-8 text is JSON, anything else msgpack: no msgpack map is valid UTF-8 (its first byte is 0x80–0x8f or
    0xde/0xdf), and `{` alone is a one-byte msgpack integer."""
    from service.edge.wire import wire_format

    assert wire_format(b'{"id": 1}', encoding) == "json"
    assert wire_format(b'  \n{"id": 1}', encoding) == "json"
    assert wire_format(b"hello", encoding) == "json"  # text: answered in JSON, refused as not JSON
    assert wire_format(pack(valid()), encoding) == "msgpack"
    assert wire_format(b"\x00\x01", encoding) == "msgpack"
    for _, payload, _, _ in BAD:
        if payload[:1] in (b"\x80", b"\x83", b"\x84", b"\x85", b"\x86"):
            assert wire_format(payload, encoding) == "msgpack"


def test_a_json_target_decodes_as_its_msgpack_twin(instrument, workspace):
    for message in (valid(), valid(seed=[1.0, 0, 0, 0, 0], tolerance={"position_mm": 0.05}, stamp_ns=2**62),
                    {"id": 7, "matrix": instrument.fk(np.zeros(5)).tolist()}):
        by_msgpack = decode_target(pack(message), instrument, workspace, "application/msgpack")
        for encoding in ("application/json", "text/plain", None):
            by_json = decode_target(json.dumps(message).encode(), instrument, workspace, encoding)
            assert by_json.id == by_msgpack.id and by_json.stamp_ns == by_msgpack.stamp_ns
            np.testing.assert_array_equal(by_json.target2base, by_msgpack.target2base)
            assert by_json.tolerance == by_msgpack.tolerance


# The catalogue's cases JSON can carry: not the msgpack reader's own (random bytes, truncated or trailing msgpack,
# its size bounds), not NaN or infinities (no JSON number; JSON's own refusal is tested below).
MSGPACK_ONLY = {"random bytes", "truncated msgpack", "trailing bytes", "huge array", "huge string", "oversized payload",
                "NaN position", "infinite quaternion", "NaN seed", "non-finite matrix"}
JSON_CASES = [b for b in BAD if b[0] not in MSGPACK_ONLY]


def test_the_json_cases_are_every_case_json_can_carry():
    assert {b[0] for b in BAD if _as_json(b[1]) is None or len(b[1]) > 16 * 1024} | {"huge array", "huge string"} \
        == MSGPACK_ONLY
    assert len(JSON_CASES) == len(BAD) - len(MSGPACK_ONLY)


@pytest.mark.parametrize(("case", "payload", "field", "fragment"), JSON_CASES, ids=[b[0] for b in JSON_CASES])
def test_every_rule_refuses_json_the_same_way(instrument, workspace, case, payload, field, fragment):
    """The schemas and the checks after them are the same for both encodings: the same field, the same words."""
    text = _as_json(payload)
    assert text is not None
    with pytest.raises(WireError) as as_msgpack:
        decode_target(payload, instrument, workspace, "application/msgpack")
    with pytest.raises(WireError) as as_json:
        decode_target(text, instrument, workspace)
    assert (as_json.value.field, as_json.value.problem) == (as_msgpack.value.field, as_msgpack.value.problem)


@pytest.mark.parametrize(("payload", "encoding", "fragment"), [
    (b"hello", None, "not valid JSON"),
    (b"hello", "application/msgpack", "not a msgpack map"),  # `h` is the msgpack integer 104, then "ello"
    (b'{"id": "x", "position": [0, 0, 56.5], "orientation": [0, 0, 1, 0]}', "application/msgpack",
     "not a msgpack map"),  # the README's JSON target declared as msgpack: `{` is the integer 123
    (b'{"id": "x", "position": [0, 0, 56.5]', None, "not valid JSON"),
    (b'{"id": NaN}', None, "NaN is not a JSON number"),
    (b"\xc1\xff", "application/json", "not UTF-8"),
    (b"[" * 8000, None, "not valid JSON"),
])
def test_a_payload_in_neither_encoding_says_what_the_service_accepts(instrument, workspace, payload, encoding,
                                                                       fragment):
    with pytest.raises(WireError) as err:
        decode_target(payload, instrument, workspace, encoding)
    text = str(err.value)
    assert err.value.field == "payload" and fragment in text and "\n" not in text
    assert "trailing bytes" not in text
    assert "msgpack map (encoding application/msgpack)" in text and "JSON object (encoding application/json" in text


def test_a_json_joint_state_is_read_as_its_msgpack_twin(instrument):
    q = decode_joint_state(b'{"q": [1.0, 0, 0, 0, 0.1]}', instrument)
    np.testing.assert_array_equal(q, decode_joint_state(pack({"q": [1.0, 0, 0, 0, 0.1]}), instrument))
    with pytest.raises(WireError, match="JointState as a msgpack map"):
        decode_joint_state(b"q=1,0,0,0,0", instrument)


def test_json_bytes_is_the_same_map_and_valid_json():
    from service.edge.wire import json_bytes

    result = schema("ik_result")["examples"][0]
    assert json.loads(json_bytes(result)) == result
    text = json_bytes({"message": "x -20.0…20.0 mm, 50.4°", "e": float("inf")}).decode()
    assert "…" in text and "°" in text and json.loads(text) == {"message": "x -20.0…20.0 mm, 50.4°", "e": None}


# -- the common request's decoder: what it accepts, the full decoder accepts, into the same request ---------------

def _same_request(a, b) -> bool:
    return (a.id == b.id and type(a.id) is type(b.id) and a.seed is None and b.seed is None and a.tolerance is None
            and b.tolerance is None and a.allow_approximate == b.allow_approximate and a.stamp_ns == b.stamp_ns
            and a.goal == b.goal and a.deadline_us == b.deadline_us and a.prefer == b.prefer
            and a.target2base.tobytes() == b.target2base.tobytes())


def _agrees(message, instrument, workspace, goals=("pose", "position", "position_priority")) -> bool | None:
    """Whether the common decoder agrees with the full one on ``message``: ``True`` when it accepted (and the full
    decoder made the same request), ``None`` when it left the message to the full decoder; raises otherwise."""
    common = common_target(message, workspace, goals)
    if common is None:
        return None
    full = full_target(message, instrument, workspace, goals)  # raises WireError if the common one let bad input by
    assert _same_request(common, full), (message, common, full)
    return True


def test_the_common_decoder_accepts_none_of_the_refusal_catalogue(instrument, workspace):
    for case, payload, _, _ in BAD:
        try:
            message = decode_message(payload)
        except WireError:
            continue
        assert common_target(message, workspace) is None, case


def test_the_common_decoder_takes_the_common_request_as_the_full_decoder_does(instrument, workspace):
    rng = np.random.default_rng(3)
    taken = 0
    for k in range(300):
        T = instrument.fk(instrument.random_q(rng))
        fields = pose_fields(T)
        message = {"id": k if k % 2 else f"r-{k}", **fields}
        if k % 3 == 0:
            message |= {"allow_approximate": bool(k % 2), "stamp_ns": 1_797_000_000_000_000_000 + k}
        if k % 5 == 0:
            message["priority"] = "position" if k % 2 else "pose"
        if k % 7 == 0:
            message["deadline_us"] = 500 if k % 2 else 250.5
        if k % 4 == 0:
            message["prefer"] = ("nearest", "smooth", "any")[k % 3]
        for payload in (pack(message), json.dumps(message).encode()):
            assert _agrees(decode_message(payload), instrument, workspace)
            taken += 1
    assert taken == 600
    # served the full way: a goal the solver does not serve, a seed, a tolerance, integers past 2^53, outside the box
    T = pose_fields(instrument.fk(instrument.random_q(rng)))
    assert common_target({"id": 1, **T, "priority": "position"}, workspace, ("pose",)) is None
    assert common_target({"id": 1, **T, "seed": [0.0] * 5}, workspace) is None
    assert common_target({"id": 1, **T, "tolerance": {"position_mm": 0.1}}, workspace) is None
    assert common_target({"id": 1, **T, "position": [2**60, 0, 0]}, workspace) is None
    beyond = workspace.upper_mm + 1.0  # within the margin: the full decoder's best-effort target
    assert common_target({"id": 1, **T, "position": beyond.tolist()}, workspace) is None
    assert full_target({"id": 1, **T, "position": beyond.tolist()}, instrument, workspace).id == 1


_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-200, 200),
                     st.integers(-(2**64), 2**64), st.booleans(), st.none(), st.text(max_size=3))
_near_unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1),
                       st.floats(-2e-6, 2e-6)).map(lambda v: _unit(v))


def _unit(v):
    n = math.sqrt(sum(x * x for x in v[:4])) or 1.0
    return [x / n * (1.0 + v[4]) for x in v[:4]]


_fields = st.fixed_dictionaries({}, optional={
    "id": st.one_of(st.integers(-(2**64), 2**64), st.text(max_size=130), st.booleans(), st.floats(), st.none()),
    "position": st.one_of(st.lists(_numbers, max_size=4), st.lists(st.floats(-60, 60), min_size=3, max_size=3),
                          st.text(max_size=3)),
    "orientation": st.one_of(_near_unit, st.lists(_numbers, max_size=5)),
    "allow_approximate": st.one_of(st.booleans(), st.integers(0, 1), st.none()),
    "stamp_ns": st.one_of(st.integers(-5, 2**65), st.floats(), st.booleans()),
    "priority": st.one_of(st.sampled_from(["pose", "position", "orientation", "Pose"]), st.integers(0, 1)),
    "seed": st.lists(st.floats(-1, 1), min_size=5, max_size=5),
    "prefer": st.one_of(st.sampled_from(["nearest", "smooth", "any", "Nearest", ""]), st.integers(0, 1), st.none()),
    "deadline_us": st.one_of(st.floats(), st.integers(-5, 2 * 10**6), st.booleans(), st.just(1e6), st.just(0.0)),
    "matrix": st.just(np.eye(4).tolist()),
    "colour": st.text(max_size=3),
})


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(message=_fields, through=st.sampled_from(["dict", "msgpack", "json"]))
def test_whatever_the_common_decoder_accepts_the_full_decoder_accepts_the_same(instrument, workspace, message,
                                                                               through):
    if through == "msgpack":
        try:
            message = decode_message(pack(message))
        except (WireError, OverflowError, TypeError, ValueError):
            return  # not packable or not readable: the common decoder is never asked
    elif through == "json":
        try:
            message = decode_message(json.dumps(message, allow_nan=True).encode())
        except WireError:
            return
    try:
        _agrees(message, instrument, workspace)
    except WireError as err:  # the common decoder accepted what the full one refuses
        pytest.fail(f"accepted by the common decoder, refused by the full one: {err} ({message!r})")
