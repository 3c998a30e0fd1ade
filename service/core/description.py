"""The instrument as data: the joint table of the paper's Table I, loaded from one JSON file.

This is the only module that reads the description from disk; everything else receives an
:class:`InstrumentDescription` and trusts it. The file's format is ``service/data/instrument.json``:
one entry per joint, base to tip, in modified Denavit-Hartenberg form (Craig's convention),
lengths in mm and angles in rad.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from service.core.types import JointType

JOINT_TYPES: tuple[str, ...] = ("prismatic", "revolute", "rolling")
DEFAULT_DESCRIPTION = "instrument.json"
MAX_JOINTS = 8  # the kernels take any count; the schema and the families are stated up to this
TOP_LEVEL_KEYS = ("name", "source", "provenance", "units", "convention", "joints", "tool_length")
JOINT_KEYS = ("name", "type", "a", "alpha", "d", "theta", "lower", "upper", "rolling_radius", "theta_off")


@dataclass(frozen=True)
class Joint:
    """One joint of the chain, modified DH (Craig).

    :param name: human-readable name (``insertion``, ``pitch_1``…).
    :param type: ``prismatic`` (q in mm along z), ``revolute`` (q in rad about z) or ``rolling``
        (two equal cylinders of ``rolling_radius`` rolling on each other, total bend q in rad).
    :param a: link length along the previous x axis, mm.
    :param alpha: link twist about the previous x axis, rad.
    :param d: link offset along z, mm.
    :param theta: fixed part of the joint angle about z, rad.
    :param lower: lower joint limit (mm or rad).
    :param upper: upper joint limit (mm or rad).
    :param rolling_radius: radius of the rolling surfaces, mm (rolling joints only).
    :param theta_off: rotation about z after the rolling step, rad (rolling joints only).
    """

    name: str
    type: JointType
    a: float
    alpha: float
    d: float
    theta: float
    lower: float
    upper: float
    rolling_radius: float = 0.0
    theta_off: float = 0.0


@dataclass(frozen=True)
class InstrumentDescription:
    """The whole kinematic description: joints base to tip and the tool offset along the last z (mm).

    :param provenance: where the numbers come from (``source``, ``calibration``, ``date``, … as strings); not
        part of the kinematics, so not of :attr:`sha256`.
    """

    name: str
    joints: tuple[Joint, ...]
    tool_length: float
    provenance: tuple[tuple[str, str], ...] = ()

    @property
    def dof(self) -> int:
        return len(self.joints)

    def canonical_json(self) -> str:
        """The description as canonical JSON (sorted keys, no whitespace): what :attr:`sha256` hashes."""
        body = {"name": self.name, "joints": [asdict(j) for j in self.joints], "tool_length": self.tool_length}
        return json.dumps(body, sort_keys=True, separators=(",", ":"))

    def to_dict(self) -> dict[str, Any]:
        """The description as its file holds it (``schemas/instrument.schema.json``), provenance included."""
        body: dict[str, Any] = {"name": self.name, "units": {"length": "mm", "angle": "rad"}}
        if self.provenance:
            body["provenance"] = dict(self.provenance)
        joints = []
        for j in self.joints:
            entry = asdict(j)
            if j.type != "rolling":
                entry.pop("rolling_radius")
                entry.pop("theta_off")
            joints.append(entry)
        return {**body, "joints": joints, "tool_length": self.tool_length}

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of :meth:`canonical_json`: a model trained for this instrument carries it."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def _number(entry: dict[str, Any], key: str, where: str | None, default: float | None = None) -> float:
    field = f"{where}.{key}" if where else key
    if key not in entry and default is None:
        raise ValueError(f"{field}: missing (a finite number)")
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{field}: expected a finite number, got {value!r}")
    return float(value)


def _text(entry: dict[str, Any], key: str, field: str, default: str) -> str:
    value = entry.get(key, default)
    if not isinstance(value, str) or not value:
        raise ValueError(f"{field}: expected a non-empty string, got {value!r}")
    return value


def parse_description(raw: dict[str, Any]) -> InstrumentDescription:
    """Build and check an :class:`InstrumentDescription` from its JSON form.

    :raises ValueError: naming the field that is missing or wrong.
    """
    if not isinstance(raw, dict):
        raise ValueError(f"description: expected an object, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(TOP_LEVEL_KEYS))
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown field (known: {', '.join(TOP_LEVEL_KEYS)})")
    joints_raw = raw.get("joints")
    if not isinstance(joints_raw, list) or not 1 <= len(joints_raw) <= MAX_JOINTS:
        got = f"{len(joints_raw)} joints" if isinstance(joints_raw, list) else repr(joints_raw)
        raise ValueError(f"joints: expected a list of 1 to {MAX_JOINTS} joints, got {got}")
    units = raw.get("units", {"length": "mm", "angle": "rad"})
    if units != {"length": "mm", "angle": "rad"}:
        raise ValueError(f"units: lengths are mm and angles rad, got {units!r}")
    for key in ("source", "convention"):
        if key in raw:
            _text(raw, key, key, "")
    joints = []
    for i, entry in enumerate(joints_raw):
        where = f"joints[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {entry!r}")
        unknown = sorted(set(entry) - set(JOINT_KEYS))
        if unknown:
            raise ValueError(f"{where}.{unknown[0]}: unknown field (known: {', '.join(JOINT_KEYS)})")
        kind = entry.get("type")
        if kind not in JOINT_TYPES:
            raise ValueError(f"{where}.type: expected one of {JOINT_TYPES}, got {kind!r}")
        rolling = kind == "rolling"
        joint = Joint(
            name=_text(entry, "name", f"{where}.name", f"joint_{i + 1}"),
            type=kind,
            a=_number(entry, "a", where),
            alpha=_number(entry, "alpha", where),
            d=_number(entry, "d", where),
            theta=_number(entry, "theta", where),
            lower=_number(entry, "lower", where),
            upper=_number(entry, "upper", where),
            rolling_radius=_number(entry, "rolling_radius", where, None if rolling else 0.0),
            theta_off=_number(entry, "theta_off", where, 0.0),
        )
        for key in ("rolling_radius", "theta_off"):  # the canonical form writes 0 for the other joints
            if not rolling and getattr(joint, key) != 0.0:
                raise ValueError(f"{where}.{key}: only a rolling joint has one (this joint is {kind})")
        if rolling and not joint.rolling_radius > 0.0:
            raise ValueError(f"{where}.rolling_radius: expected a positive radius (mm), got {joint.rolling_radius}")
        if not joint.lower < joint.upper:
            raise ValueError(f"{where}.lower: expected lower < upper, got {joint.lower} and {joint.upper}")
        if kind != "prismatic" and not (-math.pi <= joint.lower and joint.upper <= math.pi):
            bad = "lower" if joint.lower < -math.pi else "upper"
            raise ValueError(f"{where}.{bad}: a rotational joint's limits lie within [-π, π] rad, "
                             f"got [{joint.lower}, {joint.upper}]")
        joints.append(joint)
    tool_length = _number(raw, "tool_length", None)
    if tool_length < 0.0:
        raise ValueError(f"tool_length: expected a length >= 0 (mm), got {tool_length}")
    return InstrumentDescription(
        name=_text(raw, "name", "name", "instrument"),
        joints=tuple(joints),
        tool_length=tool_length,
        provenance=_provenance(raw),
    )


def _provenance(raw: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """``provenance`` (an object of strings) with the older top-level ``source`` folded in."""
    given = raw.get("provenance", {})
    if not isinstance(given, dict) or not all(isinstance(v, str) for v in given.values()):
        raise ValueError(f"provenance: expected an object of strings (source, calibration, date, …), got {given!r}")
    merged = {**({"source": raw["source"]} if isinstance(raw.get("source"), str) else {}), **given}
    return tuple(sorted(merged.items()))


def _data_folder() -> Path:
    return Path(str(resources.files("service").joinpath("data")))


def shipped_descriptions() -> dict[str, Path]:
    """The descriptions shipped with the package, by their ``name`` (Table I first)."""
    found: dict[str, Path] = {}
    for path in [_data_folder() / DEFAULT_DESCRIPTION, *sorted(_data_folder().glob("*.json"))]:
        found.setdefault(str(json.loads(path.read_text()).get("name", path.stem)), path)
    return found


def resolve_description(given: str | Path | None) -> Path:
    """The file a user means: ``None`` Table I's, a file that exists, or a shipped description's name.

    :raises FileNotFoundError: naming the shipped descriptions, for anything else.
    """
    if given is None:
        return _data_folder() / DEFAULT_DESCRIPTION
    path = Path(given)
    if path.is_file():
        return path
    shipped = shipped_descriptions()
    if str(given) in shipped:
        return shipped[str(given)]
    if not path.suffix and path.name in shipped:  # a settings file's name, made relative to the file's folder
        return shipped[path.name]
    raise FileNotFoundError(f"instrument description: no file {str(given)!r} and no shipped description of that "
                            f"name (shipped: {', '.join(shipped)})")


def load_description(path: str | Path | None = None) -> InstrumentDescription:
    """Read a description (:func:`resolve_description`: ``None`` reads Table I's).

    :raises FileNotFoundError: for no such file or shipped name; :raises ValueError: naming the field refused
        (the message starts with the file).
    """
    resolved = resolve_description(path)
    try:
        raw = json.loads(resolved.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{resolved}: not JSON: {err}") from None
    try:
        return parse_description(raw)
    except ValueError as err:
        raise ValueError(f"{resolved}: {err}") from None
