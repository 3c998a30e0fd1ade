from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import onnxruntime as ort
import pytest
from jsonschema import Draft202012Validator

from service.core.description import MAX_JOINTS, InstrumentDescription, load_description, parse_description
from service.core.kinematics import Instrument

ROOT = Path(__file__).parents[1]
SHIPPED = ROOT / "service" / "data" / "instrument.json"
SNAKE6 = ROOT / "service" / "data" / "snake6.json"
MODEL = ROOT / "service" / "data" / "policy.onnx"
SCHEMA = json.loads((ROOT / "schemas" / "instrument.schema.json").read_text())
TABLE_ONE_SHA256_PREFIX = "2c3fd2ddfc66"

Edit = Callable[[dict[str, Any]], object]


def _shipped() -> dict[str, Any]:
    raw: dict[str, Any] = json.loads(SHIPPED.read_text())
    return raw


def _set(*path: str | int, value: object) -> Edit:
    """An edit that sets ``raw[path[0]]…[path[-1]] = value``."""

    def edit(raw: dict[str, Any]) -> None:
        node: Any = raw
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


class Case(NamedTuple):
    """A bad edit of the shipped Table I description and the field path its error must start with."""

    id: str
    edit: Edit
    field: str
    in_schema: bool = True  # whether the schema can say it too


# joints[0] is prismatic, joints[1..3] rolling, joints[4] revolute
INVALID = [
    Case("negative rolling radius", _set("joints", 1, "rolling_radius", value=-2.85), "joints[1].rolling_radius"),
    Case("zero rolling radius", _set("joints", 2, "rolling_radius", value=0.0), "joints[2].rolling_radius"),
    Case("rolling radius missing", lambda r: r["joints"][3].pop("rolling_radius"), "joints[3].rolling_radius"),
    Case("rolling radius on a revolute joint", _set("joints", 4, "rolling_radius", value=2.85),
         "joints[4].rolling_radius"),
    Case("theta_off on a prismatic joint", _set("joints", 0, "theta_off", value=0.1), "joints[0].theta_off"),
    Case("lower above upper", _set("joints", 0, "lower", value=30.0), "joints[0].lower", in_schema=False),
    Case("lower equal to upper", _set("joints", 4, "lower", value=0.88), "joints[4].lower", in_schema=False),
    Case("NaN", _set("joints", 2, "a", value=math.nan), "joints[2].a", in_schema=False),
    Case("infinity", _set("joints", 1, "d", value=math.inf), "joints[1].d", in_schema=False),
    Case("minus infinity limit", _set("joints", 0, "upper", value=-math.inf), "joints[0].upper", in_schema=False),
    Case("string for a number", _set("joints", 1, "alpha", value="1.57"), "joints[1].alpha"),
    Case("boolean for a number", _set("joints", 0, "d", value=True), "joints[0].d"),
    Case("number missing", lambda r: r["joints"][2].pop("theta"), "joints[2].theta"),
    Case("unknown top-level key", _set("colour", value="red"), "colour"),
    Case("unknown joint key", _set("joints", 4, "offset", value=1.0), "joints[4].offset"),
    Case("no joints", _set("joints", value=[]), "joints"),
    Case("joints missing", lambda r: r.pop("joints"), "joints"),
    Case("nine joints", lambda r: r.update(joints=r["joints"] + copy.deepcopy(r["joints"][1:])), "joints"),
    Case("a joint not an object", _set("joints", 2, value=5), "joints[2]"),
    Case("bad type", _set("joints", 1, "type", value="spherical"), "joints[1].type"),
    Case("type missing", lambda r: r["joints"][1].pop("type"), "joints[1].type"),
    Case("revolute limit beyond pi", _set("joints", 4, "upper", value=3.2), "joints[4].upper"),
    Case("rolling limit beyond pi", _set("joints", 2, "upper", value=math.pi + 1e-9), "joints[2].upper"),
    Case("negative tool length", _set("tool_length", value=-1.0), "tool_length"),
    Case("provenance not strings", _set("provenance", value={"date": 20261216}), "provenance"),
    Case("provenance not an object", _set("provenance", value=["Table I"]), "provenance"),
    Case("string tool length", _set("tool_length", value="long"), "tool_length"),
    Case("infinite tool length", _set("tool_length", value=math.inf), "tool_length", in_schema=False),
    Case("rotational lower limit beyond -pi", _set("joints", 1, "lower", value=-3.2), "joints[1].lower"),
    Case("lengths in metres", _set("units", value={"length": "m", "angle": "rad"}), "units"),
    Case("a name that is not a string", _set("name", value=None), "name"),
    Case("a joint name that is not a string", _set("joints", 1, "name", value=3), "joints[1].name"),
]


def _param(case: Case, *values: object) -> Any:
    """``values`` as a pytest param named for the case."""
    return pytest.param(*values, id=case.id)


def _refused(raw: dict[str, Any]) -> str:
    with pytest.raises(ValueError) as err:
        parse_description(raw)
    return str(err.value)


def test_shipped_description_is_table_one():
    d = load_description()
    assert [j.type for j in d.joints] == ["prismatic", "rolling", "rolling", "rolling", "revolute"]
    assert d.tool_length == pytest.approx(7.09)
    assert [j.rolling_radius for j in d.joints[1:4]] == [2.85, 2.85, 2.85]
    assert (d.joints[0].lower, d.joints[0].upper) == (0.0, 20.0)


def test_hash_is_stable_and_changes_with_any_parameter(tmp_path):
    raw = _shipped()
    assert parse_description(raw).sha256 == load_description().sha256
    raw["joints"][2]["a"] = 12.28
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(raw))
    assert Instrument.from_file(changed).description.sha256 != load_description().sha256


def test_the_table_one_hash_is_the_one_the_shipped_model_was_trained_for():
    """Anything that changes the canonical form (a key, a default, a float's text) unpairs the shipped model."""
    sha256 = load_description().sha256
    assert sha256.startswith(TABLE_ONE_SHA256_PREFIX)
    metadata = ort.InferenceSession(str(MODEL), providers=["CPUExecutionProvider"]).get_modelmeta()
    assert metadata.custom_metadata_map["endo_ik.instrument_sha256"] == sha256


@pytest.mark.parametrize(("edit", "field"), [_param(c, c.edit, c.field) for c in INVALID])
def test_bad_descriptions_are_refused_naming_the_field(edit: Edit, field: str):
    raw = _shipped()
    edit(raw)
    message = _refused(raw)
    assert message.startswith(f"{field}:"), message


def test_a_description_that_is_not_an_object_is_refused():
    assert _refused([]).startswith("description:")  # type: ignore[arg-type]


@pytest.mark.parametrize("n", [1, MAX_JOINTS])
def test_one_to_max_joints_are_accepted(n: int):
    raw = _shipped()
    rolling = raw["joints"][1]
    raw["joints"] = [raw["joints"][0], *[copy.deepcopy(rolling) for _ in range(n - 1)]]
    assert parse_description(raw).dof == n


def test_the_canonical_zeros_of_a_non_rolling_joint_are_accepted():
    """The canonical form (the model's metadata) writes rolling_radius and theta_off 0 for every joint."""
    d = load_description()
    again = parse_description(json.loads(d.canonical_json()))
    assert again.joints == d.joints and again.sha256 == d.sha256
    assert again.joints[0].rolling_radius == 0.0 and again.joints[4].theta_off == 0.0


@pytest.mark.parametrize("path", [SHIPPED, SNAKE6], ids=lambda p: p.name)
def test_to_dict_round_trips(path: Path):
    d = load_description(path)
    assert parse_description(d.to_dict()) == d
    assert parse_description(json.loads(json.dumps(d.to_dict()))) == d


def test_provenance_is_kept_and_not_hashed():
    d = load_description(SNAKE6)
    assert dict(d.provenance)["date"] == "2026-12-16" and dict(d.provenance)["source"].startswith("endo-ik:")
    assert d.to_dict()["provenance"] == json.loads(SNAKE6.read_text())["provenance"]
    raw = _shipped()
    table_one = parse_description(raw)
    assert dict(table_one.provenance) == {"source": raw["source"]}  # the older top-level source, folded in
    raw.pop("source")
    raw["provenance"] = {"calibration": "bench 2026-12-01", "date": "2026-12-02"}
    recalibrated = parse_description(raw)
    assert dict(recalibrated.provenance) == raw["provenance"]
    assert recalibrated.sha256 == table_one.sha256 and recalibrated != table_one
    assert "provenance" not in recalibrated.canonical_json() and "bench" not in recalibrated.canonical_json()


def test_provenance_wins_over_the_older_source():
    raw = {**_shipped(), "source": "old", "provenance": {"source": "new"}}
    assert dict(parse_description(raw).provenance) == {"source": "new"}


def test_the_six_joint_snake_is_straight_at_rest():
    """At q = 0 the tip lies on the base z axis, pointing along it: 59.2 mm = 4 rolling steps of 2 x 2.85 mm,
    the links 12.27 + 7.0 + 7.0 mm, the distal offset 3.04 mm and the tool 7.09 mm."""
    instrument = Instrument.from_file(SNAKE6)
    assert instrument.dof == 6
    assert instrument.joint_types == ("prismatic", "rolling", "rolling", "rolling", "rolling", "revolute")
    tip = instrument.fk(np.zeros(6))
    np.testing.assert_allclose(tip[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(tip[:3, 3], [0.0, 0.0, 59.2], atol=1e-9)


def test_the_schema_is_valid_and_its_examples_are_the_shipped_files():
    Draft202012Validator.check_schema(SCHEMA)
    assert SCHEMA["examples"] == [json.loads(SHIPPED.read_text()), json.loads(SNAKE6.read_text())]


@pytest.mark.parametrize("k", range(len(SCHEMA["examples"])))
def test_every_schema_example_parses(k: int):
    assert isinstance(parse_description(SCHEMA["examples"][k]), InstrumentDescription)


@pytest.mark.parametrize("path", [SHIPPED, SNAKE6], ids=lambda p: p.name)
def test_the_parsers_dict_is_valid_under_the_schema(path: Path):
    Draft202012Validator(SCHEMA).validate(load_description(path).to_dict())


@pytest.mark.parametrize(("edit", "in_schema"), [pytest.param(c.edit, c.in_schema, id=c.id) for c in INVALID])
def test_the_schema_refuses_what_it_can_express(edit: Edit, in_schema: bool):
    """The schema and the parser agree on every bad description but those the schema cannot say (finiteness,
    lower < upper): the parser alone refuses these."""
    raw = _shipped()
    edit(raw)
    assert Draft202012Validator(SCHEMA).is_valid(raw) is not in_schema
