"""What a request asks of the tip: its goal, and the residual of each component of a pose.

A full 6-DOF pose is six constraints; a five-joint instrument meets them only on its five-dimensional set
of reachable poses. Three goals:

=================== ====================================================================================
``pose``            position and orientation together (the default): reached when both are within the
                    tolerance; a best effort trades them by the model's measure
``position``        the position alone (a target without an orientation): reached when the position is;
                    the remaining freedom keeps the joints close to where they start
``position_priority`` a full pose, the position first: within its tolerance, then the orientation as close
                    as the instrument allows at that position (``"priority": "position"`` on the wire)
=================== ====================================================================================

The orientation error splits, in the tool frame, into the **pointing** error (the angle between the tip's
and the target's tool axes, z) and the **roll** about the tool axis that remains once the axes are aligned
(the swing-twist decomposition): the distal roll turns the tool about its own axis, so a pose goal may be
limited by one and not the other.
"""

from __future__ import annotations

import math

import numpy as np

from service.core import libm
from service.core.types import Array, Goal

GOALS: tuple[Goal, ...] = ("pose", "position", "position_priority")
DEGREES = 180.0 / math.pi  # degrees per radian (the pointing and roll parts, both twins)


def orientation_parts_deg(tip2base: Array, target2base: Array) -> tuple[float, float]:
    """``(pointing, roll)`` in degrees of the target's orientation relative to the tip's (both ``(4, 4)``).

    With ``R = R_tipᵀ·R_target`` (the target in the tool frame): pointing ``= atan2(‖(R_xz, R_yz)‖, R_zz)``, the
    angle between the two tool axes (``acos(R_zz)``, precise near 0); roll ``= |atan2(R_yx − R_xy, R_xx + R_yy)|``,
    the twist of ``R`` about the tool axis (``2·atan2(q_z, q_w)`` of its quaternion). ``atan2`` and ``hypot`` are the
    C library's (:mod:`service.core.libm`), as in the compiled twin the handler calls
    (:func:`service.core.kernels.kinematics.orientation_parts_deg`).
    """
    R = np.asarray(tip2base)[:3, :3].T @ np.asarray(target2base)[:3, :3]
    pointing = float(libm.atan2(libm.hypot(R[0, 2], R[1, 2]), R[2, 2])) * DEGREES
    roll = abs(float(libm.atan2(R[1, 0] - R[0, 1], R[0, 0] + R[1, 1]))) * DEGREES
    return pointing, roll


def goal_met(goal: Goal, position_mm: float, orientation_deg: float, tol_position_mm: float,
             tol_orientation_deg: float) -> bool:
    """Whether errors (mm, deg) meet ``goal`` at the tolerance: both for a pose; the position for the others
    (position priority's orientation has no target to be within: it is as close as the instrument allows)."""
    if goal == "pose":
        return position_mm <= tol_position_mm and orientation_deg <= tol_orientation_deg
    return position_mm <= tol_position_mm


def limited_by(goal: Goal, position_mm: float, orientation_deg: float, tol_position_mm: float,
               tol_orientation_deg: float) -> str | None:
    """Which component keeps an answer from its goal: ``position``, ``orientation`` or ``None`` (met).

    For a pose, the one farther past its tolerance (relative to it); for position priority, the position if
    it is not within its tolerance, else the orientation when it is not within the tolerance either (the
    instrument cannot turn closer at that position); for a position goal, the position or nothing.
    """
    position_ok = position_mm <= tol_position_mm
    orientation_ok = orientation_deg <= tol_orientation_deg
    if goal == "position":
        return None if position_ok else "position"
    if goal == "position_priority":
        if not position_ok:
            return "position"
        return None if orientation_ok else "orientation"
    if position_ok and orientation_ok:
        return None
    return "position" if position_mm / tol_position_mm >= orientation_deg / tol_orientation_deg else "orientation"


def joint_motion(q: Array, q_start: Array, lower: Array, upper: Array) -> Array | float:
    """How far ``q`` is from ``q_start``, joints scaled by their range (``upper − lower``): the Euclidean norm
    over the last axis, the position goal's measure of motion (a float for one ``(J,)``, ``(N,)`` for rows)."""
    motion = np.linalg.norm((np.asarray(q) - q_start) / (upper - lower), axis=-1)
    return float(motion) if np.ndim(motion) == 0 else motion
