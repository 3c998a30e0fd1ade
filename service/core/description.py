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
from typing import Any, Literal

JointType = Literal["prismatic", "revolute", "rolling"]
JOINT_TYPES: tuple[str, ...] = ("prismatic", "revolute", "rolling")
DEFAULT_DESCRIPTION = "instrument.json"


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
    """The whole kinematic description: joints base to tip and the tool offset along the last z (mm)."""

    name: str
    joints: tuple[Joint, ...]
    tool_length: float

    @property
    def dof(self) -> int:
        return len(self.joints)

    def canonical_json(self) -> str:
        """The description as canonical JSON (sorted keys, no whitespace): what :attr:`sha256` hashes."""
        body = {"name": self.name, "joints": [asdict(j) for j in self.joints], "tool_length": self.tool_length}
        return json.dumps(body, sort_keys=True, separators=(",", ":"))

    @property
    def sha256(self) -> str:
        """Hex SHA-256 of :meth:`canonical_json`: a model trained for this instrument carries it."""
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def _number(entry: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where}.{key}: expected a finite number, got {value!r}")
    return float(value)


def parse_description(raw: dict[str, Any]) -> InstrumentDescription:
    """Build and check an :class:`InstrumentDescription` from its JSON form.

    :raises ValueError: naming the field that is missing or wrong.
    """
    joints_raw = raw.get("joints")
    if not isinstance(joints_raw, list) or not joints_raw:
        raise ValueError(f"joints: expected a non-empty list, got {joints_raw!r}")
    joints = []
    for i, entry in enumerate(joints_raw):
        where = f"joints[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {entry!r}")
        kind = entry.get("type")
        if kind not in JOINT_TYPES:
            raise ValueError(f"{where}.type: expected one of {JOINT_TYPES}, got {kind!r}")
        rolling = kind == "rolling"
        joint = Joint(
            name=str(entry.get("name", f"joint_{i + 1}")),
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
        if not joint.lower < joint.upper:
            raise ValueError(f"{where}: expected lower < upper, got {joint.lower} and {joint.upper}")
        joints.append(joint)
    return InstrumentDescription(
        name=str(raw.get("name", "instrument")),
        joints=tuple(joints),
        tool_length=_number(raw, "tool_length", "description"),
    )


def load_description(path: str | Path | None = None) -> InstrumentDescription:
    """Read a description file; ``None`` reads the shipped one (Table I of the paper)."""
    if path is None:
        text = resources.files("service").joinpath("data").joinpath(DEFAULT_DESCRIPTION).read_text()
    else:
        text = Path(path).read_text()
    return parse_description(json.loads(text))
