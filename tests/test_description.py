from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.core.description import load_description, parse_description
from service.core.kinematics import Instrument

SHIPPED = Path(__file__).parents[1] / "service" / "data" / "instrument.json"


def test_shipped_description_is_table_one():
    d = load_description()
    assert [j.type for j in d.joints] == ["prismatic", "rolling", "rolling", "rolling", "revolute"]
    assert d.tool_length == pytest.approx(7.09)
    assert [j.rolling_radius for j in d.joints[1:4]] == [2.85, 2.85, 2.85]
    assert (d.joints[0].lower, d.joints[0].upper) == (0.0, 20.0)


def test_hash_is_stable_and_changes_with_any_parameter(tmp_path):
    raw = json.loads(SHIPPED.read_text())
    assert parse_description(raw).sha256 == load_description().sha256
    raw["joints"][2]["a"] = 12.28
    changed = tmp_path / "changed.json"
    changed.write_text(json.dumps(raw))
    assert Instrument.from_file(changed).description.sha256 != load_description().sha256


@pytest.mark.parametrize(
    ("edit", "fragment"),
    [
        (lambda r: r["joints"][1].update(type="spherical"), "joints[1].type"),
        (lambda r: r["joints"][3].pop("rolling_radius"), "joints[3].rolling_radius"),
        (lambda r: r["joints"][0].update(lower=30.0), "joints[0]: expected lower < upper"),
        (lambda r: r.update(tool_length="long"), "tool_length"),
        (lambda r: r.update(joints=[]), "joints: expected a non-empty list"),
    ],
)
def test_bad_descriptions_are_refused_naming_the_field(edit, fragment):
    raw = json.loads(SHIPPED.read_text())
    edit(raw)
    with pytest.raises(ValueError) as err:
        parse_description(raw)
    assert fragment in str(err.value)
