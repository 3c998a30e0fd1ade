"""The wire contract read by a validator that is not ours: Ajv (JavaScript) in strict mode.

``scripts/ajv/check.mjs`` compiles every schema with all of Ajv's strict restrictions (no union types, no keyword
without its type, every required property defined, no unknown keyword or format) and validates the schemas'
examples and the messages this test gives it: every record of the committed regression set (the viewer channels
of its Foxglove export included), the README's example messages. Ajv and ajv-formats are the exact versions of
``scripts/ajv/package-lock.json``, installed by ``make test`` (``npm ci``) into ``scripts/ajv/node_modules``.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import msgpack
import pytest
from mcap.reader import make_reader

from service.edge.foxglove import SCHEMAS as VIEWER_SCHEMAS
from service.edge.wire import SCHEMA_NAMES
from tests.pages import guide_text

ROOT = Path(__file__).parents[1]
AJV = ROOT / "scripts" / "ajv"
REGRESSION = ROOT / "recordings" / "regression" / "session.mcap"
FILE_SCHEMAS = ("instrument",)  # schemas of files the service reads, not of wire messages (SCHEMA_NAMES)
DESCRIPTIONS = [ROOT / "service" / "data" / "instrument.json", ROOT / "service" / "data" / "snake6.json"]


def ajv(schema_dir: Path, messages: list | None = None, tmp: Path | None = None) -> subprocess.CompletedProcess:
    node = shutil.which("node")
    if node is None or not (AJV / "node_modules" / "ajv").is_dir():
        pytest.fail("Ajv is not installed: `make test` installs it (npm ci --prefix scripts/ajv; node 18 or later)")
    args = [node, str(AJV / "check.mjs"), str(schema_dir)]
    if messages is not None:
        assert tmp is not None
        (tmp / "messages.json").write_text(json.dumps(messages))
        args.append(str(tmp / "messages.json"))
    return subprocess.run(args, capture_output=True, text=True, timeout=120)


def test_every_schema_compiles_in_ajvs_strict_mode_and_its_examples_validate():
    out = ajv(ROOT / "schemas")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"{len(SCHEMA_NAMES) + len(FILE_SCHEMAS)} schemas compiled" in out.stdout and "0 problems" in out.stdout
    on_disk = {p.name.removesuffix(".schema.json") for p in (ROOT / "schemas").glob("*.schema.json")}
    assert on_disk == {*SCHEMA_NAMES, *FILE_SCHEMAS}


def _bad(edit: Callable[[dict], object]) -> dict:
    """The Table I description with ``edit`` made to it."""
    raw: dict = json.loads(DESCRIPTIONS[0].read_text())
    edit(raw)
    return raw


# bad descriptions of the Table I file (joints[1..3] rolling, joints[4] revolute) and what Ajv says of each
BAD_DESCRIPTIONS = [
    (lambda r: r["joints"][1].update(rolling_radius=0.0), "data/joints/1/rolling_radius must be > 0"),
    (lambda r: r["joints"][3].pop("rolling_radius"), "data/joints/3 must have required property 'rolling_radius'"),
    (lambda r: r["joints"][4].update(rolling_radius=2.85), "data/joints/4/rolling_radius must be equal to constant"),
    (lambda r: r["joints"][1].update(type="spherical"), "data/joints/1/type must be equal to one of the allowed"),
    (lambda r: r["joints"][4].update(upper=3.2), "data/joints/4/upper must be <= 3.141592653589793"),
    (lambda r: r.update(joints=r["joints"] * 2), "data/joints must NOT have more than 8 items"),
    (lambda r: r.update(tool_length=-1.0), "data/tool_length must be >= 0"),
    (lambda r: r.update(provenance={"date": 20261216}), "data/provenance/date must be string"),
    (lambda r: r.update(colour="red"), "data must NOT have additional properties"),
]


def test_the_shipped_instrument_descriptions_validate_and_bad_ones_do_not(tmp_path):
    """The description files, read by Ajv too: the shipped ones are valid, each bad one refused for its fault."""
    shipped = [["instrument", json.loads(p.read_text())] for p in DESCRIPTIONS]
    bad = [["instrument", _bad(edit)] for edit, _ in BAD_DESCRIPTIONS]
    out = ajv(ROOT / "schemas", shipped + bad, tmp_path)
    assert out.returncode == 1, out.stdout + out.stderr
    problems = [line for line in out.stdout.splitlines() if line.startswith("message ")]
    assert len(problems) == len(bad), out.stdout
    for k, (line, (_, fragment)) in enumerate(zip(problems, BAD_DESCRIPTIONS, strict=True), start=len(shipped)):
        assert line.startswith(f"message {k} (instrument): ") and fragment in line, line
    assert f"{len(shipped) + len(bad)} messages; {len(bad)} problems" in out.stdout


def _recorded_messages(path: Path) -> list[tuple[str, object]]:
    """``(schema name, message)`` of every record a reader should find valid: all but the bytes of requests that
    were refused (bad input, recorded as received) or never read (dropped by conflation: no result says what
    they held)."""
    rows, refused, answered, requests = [], set(), set(), []
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/request"):  # read once its result says it was not refused
                requests.append((message.sequence, schema.name, channel.message_encoding, message.data))
                continue
            body = _body(channel.message_encoding, message.data)
            if channel.topic.endswith("/result"):
                answered.add(message.sequence)
                if body["status"] == "rejected":
                    refused.add(message.sequence)
            rows.append((schema.name, body))
    rows += [(name, _body(encoding, data)) for sequence, name, encoding, data in requests
             if sequence in answered and sequence not in refused]
    return rows


def _body(encoding: str, data: bytes) -> object:
    return json.loads(data) if encoding == "json" else msgpack.unpackb(data)


def test_every_recorded_message_and_every_readme_example_validates_in_strict_mode(tmp_path):
    from service.cli import main

    exported = tmp_path / "viz.mcap"
    assert main(["replay", "--export-foxglove", str(exported), str(REGRESSION)]) == 0
    messages = _recorded_messages(exported)
    kinds = {name for name, _ in messages}
    assert kinds >= {"target_pose", "record_start", "joint_command", "ik_result", "record_rejected",
                     "record_dropped", *VIEWER_SCHEMAS}, kinds
    # a refused joint state's record carries its bytes as hex: described, and valid
    assert any(name == "record_rejected" and body["payload"] for name, body in messages)
    messages += [(name, json.loads(block)) for name, block in re.findall(r"```json (\w+)\n(.*?)```", guide_text(),
                                                                        re.S)]
    schemas = tmp_path / "schemas"
    shutil.copytree(ROOT / "schemas", schemas, ignore=shutil.ignore_patterns("__*"))
    for name, body in VIEWER_SCHEMAS.items():  # the viewer channels' schemas, as the recordings hold them
        (schemas / f"{name}.schema.json").write_text(json.dumps(body))
    out = ajv(schemas, [list(m) for m in messages], tmp_path)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr
    assert f"{len(messages)} messages; 0 problems" in out.stdout


def test_strict_mode_refuses_what_the_schemas_no_longer_do(tmp_path):
    """The check bites: a union type and a required property defined elsewhere, as five schemas had them."""
    (tmp_path / "union.schema.json").write_text(json.dumps(
        {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object",
         "properties": {"id": {"type": ["string", "integer"]}}}))
    (tmp_path / "required.schema.json").write_text(json.dumps(
        {"$schema": "https://json-schema.org/draft/2020-12/schema", "type": "object",
         "properties": {"matrix": {"type": "array"}}, "oneOf": [{"not": {"required": ["matrix"]}}]}))
    out = ajv(tmp_path)
    assert out.returncode == 1
    assert "union type" in out.stdout and 'required property "matrix" is not defined' in out.stdout
