"""A family of instruments: one structure (the joint types, base to tip) and a range for every parameter.

A model is trained over a family (every training episode draws an instrument from it) and says so in its
metadata; the service serves any description inside the family of the model it is given and refuses one
outside, naming the parameter, its value and the model's range (:meth:`InstrumentFamily.check`).

A family is built around a nominal description by a :class:`Spread`: every length (``a``, ``d``, the
rolling radius, the tool) scaled by ``1 ± lengths``, every joint limit by ``1 ± limits``, every joint's
fixed angle ``θ`` moved by ``± theta_rad`` (an assembly offset); the twists ``α`` and the rolling joints'
``θ_off`` stay as they are (they are the structure). A parameter that is 0 in the nominal description
stays 0. A spread of zeros is the nominal instrument alone.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from service.core.description import InstrumentDescription, Joint, parse_description

FAMILY_VERSION = "endo-ik-family/1"
LENGTHS = ("a", "d", "rolling_radius")  # per joint, mm; and the tool_length
LIMITS = ("lower", "upper")
ANGLES = ("theta",)
FIXED = ("alpha", "theta_off")
_SLACK = 1e-9  # relative: a value written back from JSON at the edge of its range is inside


class FamilyError(ValueError):
    """A description outside a family: ``str()`` names the parameter, its value and the family's range.

    :param parameter: ``joints[2].a``, ``tool_length`` or ``structure``.
    """

    def __init__(self, parameter: str, message: str) -> None:
        super().__init__(message)
        self.parameter = parameter


@dataclass(frozen=True)
class Spread:
    """How far a family reaches around its nominal description.

    :param lengths: every length scaled by a factor in ``[1 - lengths, 1 + lengths]``.
    :param limits: every joint limit scaled by a factor in ``[1 - limits, 1 + limits]``.
    :param theta_rad: every joint's fixed angle θ moved by up to this many rad either way.
    """

    lengths: float = 0.0
    limits: float = 0.0
    theta_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lengths", "limits"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"spread.{name}: expected a number in [0, 1), got {value!r}")
        if not (isinstance(self.theta_rad, int | float) and math.isfinite(self.theta_rad) and self.theta_rad >= 0):
            raise ValueError(f"spread.theta_rad: expected a finite number >= 0, got {self.theta_rad!r}")


def _unit(parameter: str, structure: tuple[str, ...]) -> str:
    """``mm`` or ``rad`` for a parameter of :func:`parameters` on a chain of joint types ``structure``."""
    leaf = parameter.rsplit(".", 1)[-1]
    if leaf in ("lower", "upper"):
        joint = int(parameter[len("joints["):parameter.index("]")])
        return "mm" if structure[joint] == "prismatic" else "rad"
    return "rad" if leaf in ("alpha", "theta", "theta_off") else "mm"


def parameters(description: InstrumentDescription) -> dict[str, float]:
    """Every number of ``description`` by name (``joints[i].a`` …, ``tool_length``), base to tip."""
    out: dict[str, float] = {}
    for i, j in enumerate(description.joints):
        for key in (*LENGTHS, *ANGLES, *FIXED, *LIMITS):
            if key in ("rolling_radius", "theta_off") and j.type != "rolling":
                continue
            out[f"joints[{i}].{key}"] = float(getattr(j, key))
    out["tool_length"] = float(description.tool_length)
    return out


@dataclass(frozen=True)
class InstrumentFamily:
    """The instruments a model serves: ``structure`` and a closed range ``[low, high]`` per parameter.

    :param nominal: the description the family is built around (what training names).
    :param ranges: ``parameter -> (low, high)`` for every parameter of :func:`parameters`.
    :param spread: how the ranges were made (for people; :meth:`check` reads only the ranges).
    """

    nominal: InstrumentDescription
    ranges: dict[str, tuple[float, float]]
    spread: Spread

    @property
    def structure(self) -> tuple[str, ...]:
        return tuple(j.type for j in self.nominal.joints)

    @classmethod
    def around(cls, nominal: InstrumentDescription, spread: Spread) -> InstrumentFamily:
        ranges: dict[str, tuple[float, float]] = {}
        for name, value in parameters(nominal).items():
            leaf = name.rsplit(".", 1)[-1]
            if leaf in LENGTHS or name == "tool_length":
                lo, hi = value * (1 - spread.lengths), value * (1 + spread.lengths)
            elif leaf in LIMITS:
                lo, hi = value * (1 - spread.limits), value * (1 + spread.limits)
            elif leaf in ANGLES:
                lo, hi = value - spread.theta_rad, value + spread.theta_rad
            else:
                lo = hi = value
            ranges[name] = (min(lo, hi), max(lo, hi))
        return cls(replace(nominal, provenance=()), ranges, spread)  # kinematics only: what the metadata holds

    @classmethod
    def exact(cls, nominal: InstrumentDescription) -> InstrumentFamily:
        """The nominal instrument alone."""
        return cls.around(nominal, Spread())

    def rows(self) -> list[tuple[str, float, float, str]]:
        """``(parameter, low, high, unit)`` base to tip, for people."""
        return [(name, *self.ranges[name], _unit(name, self.structure)) for name in parameters(self.nominal)]

    def check(self, description: InstrumentDescription) -> None:
        """Pass when ``description`` is inside the family.

        :raises FamilyError: naming the first parameter outside (or the structure that differs).
        """
        if tuple(j.type for j in description.joints) != self.structure:
            got = ", ".join(j.type for j in description.joints)
            raise FamilyError("structure", f"structure: the model serves {len(self.structure)} joints "
                              f"({', '.join(self.structure)}), the description has {description.dof} ({got})")
        for name, value in parameters(description).items():
            lo, hi = self.ranges[name]
            slack = _SLACK * max(1.0, abs(lo), abs(hi))
            if not lo - slack <= value <= hi + slack:
                unit = _unit(name, self.structure)
                span = f"{lo:.6g}" if lo == hi else f"[{lo:.6g}, {hi:.6g}]"
                raise FamilyError(name, f"{name} = {value:.6g} {unit} is outside the model's range {span} {unit}")

    def contains(self, description: InstrumentDescription) -> bool:
        try:
            self.check(description)
        except FamilyError:
            return False
        return True

    def sample(self, rng: np.random.Generator) -> InstrumentDescription:
        """One instrument of the family: every parameter uniform in its range, independently."""
        drawn = {name: (lo if lo == hi else float(rng.uniform(lo, hi))) for name, (lo, hi) in self.ranges.items()}
        return self.with_parameters(drawn)

    def with_parameters(self, values: dict[str, float]) -> InstrumentDescription:
        """The nominal description with the named parameters set to ``values`` (the others kept)."""
        joints: list[Joint] = []
        for i, j in enumerate(self.nominal.joints):
            changes: dict[str, Any] = {k: values[f"joints[{i}].{k}"] for k in (*LENGTHS, *ANGLES, *FIXED, *LIMITS)
                       if f"joints[{i}].{k}" in values}
            joints.append(replace(j, **changes))
        return replace(self.nominal, joints=tuple(joints),
                       tool_length=values.get("tool_length", self.nominal.tool_length))

    def to_json(self) -> str:
        return json.dumps({"version": FAMILY_VERSION, "structure": list(self.structure),
                           "nominal": json.loads(self.nominal.canonical_json()),
                           "spread": asdict(self.spread),
                           "ranges": {k: list(v) for k, v in self.ranges.items()}}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> InstrumentFamily:
        raw: dict[str, Any] = json.loads(text)
        if raw.get("version") != FAMILY_VERSION:
            raise ValueError(f"family version: expected {FAMILY_VERSION!r}, got {raw.get('version')!r}")
        nominal = parse_description(raw["nominal"])
        ranges = {k: (float(v[0]), float(v[1])) for k, v in raw["ranges"].items()}
        missing = set(parameters(nominal)) - set(ranges)
        if missing:
            raise ValueError(f"family: no range for {sorted(missing)}")
        return cls(nominal, ranges, Spread(**raw.get("spread", {})))
