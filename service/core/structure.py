"""Whether a chain is an instrument's: straight at rest, each axis a bend or a roll (the shape of Table I's chain
and of every random structure of ``training/structures.py``; the shared model's family requires it,
:class:`service.core.family.StructureFamily`).

At ``q = 0`` every joint's origin and the tip lie on the base's z axis, each at or beyond the one before, the tool
points along it, and each joint's axis is perpendicular to it (a bend) or along it (an insertion, a roll).
"""

from __future__ import annotations

import numpy as np

from service.core.kinematics import Instrument

STRAIGHT_TOLERANCE = 1e-9  # exact right angles, as a description writes them


def rest_axes(instrument: Instrument, tolerance: float = STRAIGHT_TOLERANCE) -> list[str] | None:
    """What each joint does at rest (``q = 0``): ``insertion``, ``bend`` or ``roll``; ``None`` when the chain is
    not straight at rest (an origin or the tip off the base's z axis or behind the one before, the tool not
    along it, an insertion not along it, or a rotation axis neither perpendicular nor parallel to it); within
    ``tolerance`` (relative for lengths, of a cosine for angles)."""
    before, tip = instrument._frames(np.zeros((1, instrument.dof)))
    origins = np.vstack([before[0, :, :3, 3], tip[0, :3, 3]])
    if not forward_on_axis(origins, tolerance) or tip[0, 2, 2] < 1.0 - tolerance:
        return None
    out = []
    for j, kind in enumerate(instrument.joint_types):
        joint_role = role(kind, before[0, j], tolerance)
        if joint_role is None:
            return None
        out.append(joint_role)
    return out


def role(kind: str, frame: np.ndarray, tolerance: float = STRAIGHT_TOLERANCE) -> str | None:
    """What a joint of ``kind`` whose frame at rest is ``frame`` ``(4, 4)`` does: ``insertion`` (prismatic, along
    the instrument's axis), ``bend`` (its axis perpendicular to it), ``roll`` (revolute, along it), else None."""
    along = abs(float(frame[2, 2]))  # the joint's z axis against the instrument's axis
    if kind == "prismatic":
        return "insertion" if along > 1.0 - tolerance else None
    if along < tolerance:
        return "bend"
    return "roll" if kind == "revolute" and along > 1.0 - tolerance else None


def forward_on_axis(origins: np.ndarray, tolerance: float = STRAIGHT_TOLERANCE) -> bool:
    """Whether the points ``(n, 3)`` lie on the base's z axis, each at or beyond the one before (no link folds
    back along the instrument)."""
    scale = max(1.0, float(np.max(np.abs(origins))))
    return bool(np.max(np.abs(origins[:, :2])) <= tolerance * scale
                and np.all(np.diff(origins[:, 2]) >= -tolerance * scale))


def bending_joints(instrument: Instrument) -> np.ndarray:
    """1.0 for each joint that bends the instrument, 0.0 for the others ``(J,)``: the bends of :func:`rest_axes`
    (an insertion or a roll does not bend it); for a chain not straight at rest, every rotational joint (the
    smooth preference's weights: :func:`service.core.goals.preference_terms`)."""
    axes = rest_axes(instrument)
    if axes is None:
        return np.array([0.0 if kind == "prismatic" else 1.0 for kind in instrument.joint_types])
    return np.array([1.0 if axis == "bend" else 0.0 for axis in axes])
