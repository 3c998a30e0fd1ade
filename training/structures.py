"""Random instrument structures: chains of 3 to 8 joints of the three types, straight at rest.

The distribution a policy shared across joints is to train and be tested on: each chain is a snake-like
instrument in the convention of Table I (modified Denavit-Hartenberg, ``service/core/kinematics.py``):

- an optional insertion first (``prismatic``, along the instrument's axis, 10–80 mm of travel);
- then bends and rolls: a ``rolling`` joint (two cylinders of 1.5–4 mm radius rolling on each other) always
  bends; a ``revolute`` joint bends, or rolls about the instrument's axis (a distal roll); links of 2–20 mm
  between bends, bends to ±0.5–π/2 rad, rolls to ±1–π rad, a tool of 3–20 mm;
- **straight at rest**: at ``q = 0`` every joint's origin and the tip lie on the base's z axis and the tool
  points along it; a bend's axis is perpendicular to the instrument's axis, a roll's along it. The tool
  points along the last joint's axis (a joint turns about its own z), so the last joint is a roll.

The DH angles (``alpha``, ``theta``, a rolling joint's ``theta_off``) are drawn from the right angles Table I
uses and a draw is kept only when the chain it makes is straight at rest with every axis a bend or a roll
(:func:`rest_axes`): rejection sampling, so that no hand-derived rule can drift from the kinematics it must
agree with.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from service.core.description import InstrumentDescription, parse_description
from service.core.family import InstrumentFamily, Spread, StructureFamily
from service.core.kinematics import Instrument
from service.core.structure import forward_on_axis, rest_axes, role

JOINT_COUNTS = (3, 4, 5, 6, 7, 8)
# The numbers drawn (uniform in each range), mm and rad; the shared model's family widens them by its spread
# (service.core.family.StructureFamily). A link runs along x after a bend (a) or along a roll's own axis (d).
# Where they come from (docs/instruments.md, "What the shared model serves"): endoscopic snakes' segments of a few
# mm (the i2Snake's Table I: 4.5-6 mm links, 2.5 mm rolling radii, +-0.87 rad bends, a 20 mm insertion) to the
# wrists of 8 mm laparoscopic instruments (about 9-13 mm between their axes, jaws of 10-20 mm, a pitch and a yaw of
# +-pi/2 each, a wrist roll of about +-pi); an insertion of a continuum or endoscopic instrument past its channel's
# end of up to 80 mm.
BEND_LINK_MM = (2.0, 20.0)
ROLL_LINK_MM = (1.0, 5.0)
RANGES = {"link_mm": (min(BEND_LINK_MM[0], ROLL_LINK_MM[0]), max(BEND_LINK_MM[1], ROLL_LINK_MM[1])),
          "rolling_radius_mm": (1.5, 4.0), "bend_limit_rad": (0.5, math.pi / 2), "roll_limit_rad": (1.0, math.pi),
          "insertion_mm": (10.0, 80.0), "tool_length_mm": (3.0, 20.0)}
_RIGHT = (0.0, math.pi / 2, -math.pi / 2)


def _options(rng: np.random.Generator, j: int, kind: str, after_bend: bool) -> list[dict[str, object]]:
    """Joint ``j`` of ``kind`` with random lengths and limits, once per choice of its right angles, shuffled."""
    limit = 1.0  # a rotational joint's limits are drawn once its role is known (_with_limits)
    base: dict[str, object] = {"name": f"j{j}_{kind}", "type": kind, "d": 0.0, "lower": -limit, "upper": limit,
                               "a": float(rng.uniform(*BEND_LINK_MM)) if after_bend else 0.0}
    if kind == "prismatic":
        base.update(name="insertion", a=0.0, lower=0.0, upper=float(rng.uniform(*RANGES["insertion_mm"])))
    elif kind == "rolling":
        base["rolling_radius"] = float(rng.uniform(*RANGES["rolling_radius_mm"]))
    offsets = _RIGHT if kind == "rolling" else (None,)
    # a bend's link runs along x (a), a roll's along its own axis (d): a revolute joint may be either
    lengths = [(base["a"], 0.0), (0.0, float(rng.uniform(*ROLL_LINK_MM)))] if kind == "revolute" else [(base["a"], 0.0)]
    out = [{**base, "a": a, "d": d, "alpha": alpha, "theta": theta, **({} if off is None else {"theta_off": off})}
           for alpha in _RIGHT for theta in _RIGHT for off in offsets for a, d in lengths]
    return [out[i] for i in rng.permutation(len(out))]


def _chain(joints: list[dict[str, object]], tool_mm: float, name: str) -> InstrumentDescription:
    return parse_description({"name": name, "units": {"length": "mm", "angle": "rad"}, "joints": joints,
                              "tool_length": tool_mm, "source": "training/structures.py: random_structure"})


def _straight_prefix(joints: list[dict[str, object]]) -> bool:
    """Whether the joints so far keep every origin on the base's z axis at rest, each axis a bend or a roll
    (the tool, whose direction the later joints still turn, is left out)."""
    inst = Instrument(_chain(joints, 0.0, "prefix"))
    before, end = inst._frames(np.zeros((1, inst.dof)))
    origins = np.vstack([before[0, :, :3, 3], end[0, :3, 3]])
    return forward_on_axis(origins) and role(inst.joint_types[-1], before[0, -1]) is not None


def random_structure(rng: np.random.Generator, n_joints: int, name: str | None = None,
                     max_draws: int = 200) -> InstrumentDescription:
    """A random chain of ``n_joints`` (3 to 8) joints, straight at rest, with at least one bend and no two rolls
    in a row (see the module docstring): the joint types, lengths and limits drawn, then the right angles found
    joint by joint in a random order, backtracking where a choice leaves no straight continuation; types drawn
    again when none is straight.

    :raises ValueError: for a joint count outside 3–8, or when ``max_draws`` draws of the types make no
        straight chain.
    """
    if n_joints not in JOINT_COUNTS:
        raise ValueError(f"n_joints: expected one of {JOINT_COUNTS}, got {n_joints!r}")
    tool = float(rng.uniform(*RANGES["tool_length_mm"]))
    for _ in range(max_draws):
        kinds = ["prismatic"] if rng.random() < 0.7 else []
        kinds += [str(rng.choice(["rolling", "revolute"], p=[0.6, 0.4])) for _ in range(n_joints - len(kinds) - 1)]
        kinds.append("revolute")  # the tool turns with the last joint's axis: straight at rest, that is a roll
        options = [_options(rng, j, kind, any(k != "prismatic" for k in kinds[:j])) for j, kind in enumerate(kinds)]
        joints = _search(options, [], tool)
        if joints is not None:
            description = _chain(joints, tool, name or f"random-{n_joints}")
            axes = rest_axes(Instrument(description))
            if axes is not None and "bend" in axes and not _coaxial_rolls(axes):
                return _chain(_with_limits(rng, joints, axes), tool, description.name)
    raise ValueError(f"no straight {n_joints}-joint chain in {max_draws} draws")


def _with_limits(rng: np.random.Generator, joints: list[dict[str, object]], axes: list[str]
                 ) -> list[dict[str, object]]:
    """``joints`` with each rotational joint's limits drawn from its role's range (a bend's or a roll's), ± the
    same size (the straight search does not read them)."""
    out = []
    for joint, axis in zip(joints, axes, strict=True):
        if axis != "insertion":
            limit = float(rng.uniform(*RANGES[f"{axis}_limit_rad"]))
            joint = {**joint, "lower": -limit, "upper": limit}
        out.append(joint)
    return out


def _coaxial_rolls(axes: list[str]) -> bool:
    """Two rolls in a row turn about the same axis (one degree of freedom twice): not an instrument."""
    return any(a == b == "roll" for a, b in itertools.pairwise(axes))


def _search(options: list[list[dict[str, object]]], joints: list[dict[str, object]],
            tool: float) -> list[dict[str, object]] | None:
    """The first straight completion of ``joints`` from ``options`` (each joint's choices in order), or None."""
    if len(joints) == len(options):
        return joints if rest_axes(Instrument(_chain(joints, tool, "candidate"))) is not None else None
    for option in options[len(joints)]:
        if _straight_prefix([*joints, option]):
            found = _search(options, [*joints, option], tool)
            if found is not None:
                return found
    return None


def structure_family(joint_counts: tuple[int, ...], spread: Spread, instrument: InstrumentFamily) -> StructureFamily:
    """The family a model trained over these structures serves: :data:`RANGES` widened by the family ``spread``
    around each, and ``instrument`` (the run's own family)."""
    return StructureFamily.of_pool(joint_counts, RANGES, spread, instrument)
