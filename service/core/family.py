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

import itertools
import json
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from service.core.description import InstrumentDescription, Joint, parse_description
from service.core.kinematics import Instrument
from service.core.structure import rest_axes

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


def _in_range(value: float, lo: float, hi: float) -> bool:
    """``lo <= value <= hi`` with the slack of a value written back from JSON at the edge of its range."""
    slack = _SLACK * max(1.0, abs(lo), abs(hi))
    return lo - slack <= value <= hi + slack


class _Membership:
    """What both kinds of family answer from their :meth:`check`."""

    def check(self, description: InstrumentDescription) -> None:
        raise NotImplementedError

    def contains(self, description: InstrumentDescription) -> bool:
        try:
            self.check(description)
        except FamilyError:
            return False
        return True


@dataclass(frozen=True)
class InstrumentFamily(_Membership):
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
            if not _in_range(value, lo, hi):
                unit = _unit(name, self.structure)
                span = f"{lo:.6g}" if lo == hi else f"[{lo:.6g}, {hi:.6g}]"
                raise FamilyError(name, f"{name} = {value:.6g} {unit} is outside the model's range {span} {unit}")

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


STRUCTURES_KIND = "structures"
STRAIGHT_SLACK = 0.2  # how far from straight at rest a member may be: a θ spread of 0.02 rad a joint, over 8 joints


@dataclass(frozen=True)
class StructureFamily(_Membership):
    """The instruments a model shared across joints serves: any chain of ``joint_counts`` joints of the three
    types that is an instrument's (straight at rest, each axis a bend or a roll, no two rolls in a row:
    :func:`service.core.structure.rest_axes`), its numbers inside ``ranges``; and every member of ``instrument``
    (the run's own family, Table I's).

    :param joint_counts: the fewest and the most joints, ``(3, 8)``.
    :param ranges: ``link_mm`` (every ``a`` and ``d``), ``rolling_radius_mm``, ``bend_limit_rad`` and
        ``roll_limit_rad`` (the size of each rotational limit, either side, of a joint that bends or rolls at rest;
        a model made before the two were told apart has one ``rotational_limit_rad`` for both), ``insertion_mm`` (a
        prismatic joint's upper limit, its lower 0), ``tool_length_mm``: ``(low, high)`` each.
    :param instrument: the family trained beside the structures; its nominal is the model's :attr:`nominal`.
    """

    joint_counts: tuple[int, int]
    ranges: dict[str, tuple[float, float]]
    instrument: InstrumentFamily

    @property
    def nominal(self) -> InstrumentDescription:
        return self.instrument.nominal

    @classmethod
    def of_pool(cls, joint_counts: tuple[int, ...], ranges: dict[str, tuple[float, float]], spread: Spread,
                instrument: InstrumentFamily) -> StructureFamily:
        """The family of random structures drawn with ``ranges`` (``training/structures.py``'s), each with the family
        ``spread`` around it (lengths and limits scaled by ``1 ± spread``), and ``instrument``."""
        widened = {}
        for name, (lo, hi) in ranges.items():
            s = spread.limits if name.endswith("_limit_rad") else spread.lengths
            widened[name] = (0.0 if lo == 0.0 else lo * (1 - s), hi * (1 + s))
        return cls((min(joint_counts), max(joint_counts)), widened, instrument)

    def rows(self) -> list[tuple[str, float, float, str]]:
        """``(parameter, low, high, unit)``, for people."""
        lo, hi = self.joint_counts
        return [("joints", float(lo), float(hi), "count"),
                *((name, *self.ranges[name], name.rsplit("_", 1)[-1]) for name in sorted(self.ranges))]

    def check(self, description: InstrumentDescription) -> None:
        """Pass when ``description`` is in the family (the instrument family's member, or a chain inside the ranges).

        :raises FamilyError: naming what is outside (``structure``, or the parameter and its range).
        """
        if self.instrument.contains(description):
            return
        lo, hi = self.joint_counts
        if not lo <= description.dof <= hi:
            raise FamilyError("structure", f"structure: the model serves chains of {lo} to {hi} joints, the "
                              f"description has {description.dof}")
        axes = rest_axes(Instrument(description), STRAIGHT_SLACK)
        if axes is None:
            raise FamilyError("structure", "structure: the model serves chains straight at rest (every joint on the "
                              "instrument's axis at q = 0, each axis a bend or a roll); this one is not")
        if any(a == b == "roll" for a, b in itertools.pairwise(axes)):
            raise FamilyError("structure", "structure: two rolls in a row (one degree of freedom twice)")
        for i, (j, axis) in enumerate(zip(description.joints, axes, strict=True)):
            values = [(f"joints[{i}].a", "link_mm", j.a), (f"joints[{i}].d", "link_mm", j.d)]
            if j.type == "rolling":
                values.append((f"joints[{i}].rolling_radius", "rolling_radius_mm", j.rolling_radius))
            if j.type == "prismatic":
                values.append((f"joints[{i}].upper", "insertion_mm", j.upper))
                if j.lower != 0.0:
                    raise FamilyError(f"joints[{i}].lower", f"joints[{i}].lower = {j.lower:.6g} mm: the model serves "
                                      "insertions from 0")
            else:
                limit = "rotational_limit_rad" if "rotational_limit_rad" in self.ranges else f"{axis}_limit_rad"
                values += [(f"joints[{i}].lower", limit, -j.lower), (f"joints[{i}].upper", limit, j.upper)]
            for parameter, name, value in values:
                self._within(parameter, name, float(value), allow_zero=name == "link_mm")
        self._within("tool_length", "tool_length_mm", float(description.tool_length), allow_zero=False)

    def _within(self, parameter: str, name: str, value: float, allow_zero: bool) -> None:
        lo, hi = self.ranges[name]
        if not (_in_range(value, lo, hi) or (allow_zero and value == 0.0)):
            unit = name.rsplit("_", 1)[-1]
            what = (f"{parameter} = {-value:.6g} {unit}: its size {value:.6g} {unit}" if parameter.endswith(".lower")
                    and name.endswith("_limit_rad") else f"{parameter} = {value:.6g} {unit}")
            raise FamilyError(parameter, f"{what} is outside the model's range [{lo:.6g}, {hi:.6g}] {unit}")

    def to_json(self) -> str:
        return json.dumps({"version": FAMILY_VERSION, "kind": STRUCTURES_KIND, "joint_counts": list(self.joint_counts),
                           "ranges": {k: list(v) for k, v in self.ranges.items()},
                           "instrument": json.loads(self.instrument.to_json())}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> StructureFamily:
        raw: dict[str, Any] = json.loads(text)
        if raw.get("version") != FAMILY_VERSION or raw.get("kind") != STRUCTURES_KIND:
            raise ValueError(f"family: expected {FAMILY_VERSION!r} of kind {STRUCTURES_KIND!r}")
        lo, hi = (int(v) for v in raw["joint_counts"])
        ranges = {k: (float(v[0]), float(v[1])) for k, v in raw["ranges"].items()}
        names = {"link_mm", "rolling_radius_mm", "insertion_mm", "tool_length_mm"}
        names |= {"rotational_limit_rad"} if "rotational_limit_rad" in ranges else {"bend_limit_rad", "roll_limit_rad"}
        missing = names - set(ranges)
        if missing:
            raise ValueError(f"family: no range for {sorted(missing)}")
        return cls((lo, hi), ranges, InstrumentFamily.from_json(json.dumps(raw["instrument"])))


Family = InstrumentFamily | StructureFamily


def family_from_json(text: str) -> Family:
    """The family a model's metadata names: of one structure (:class:`InstrumentFamily`) or of many
    (:class:`StructureFamily`)."""
    if json.loads(text).get("kind") == STRUCTURES_KIND:
        return StructureFamily.from_json(text)
    return InstrumentFamily.from_json(text)
