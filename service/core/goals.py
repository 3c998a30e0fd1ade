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

Where a goal leaves the instrument freedom (:func:`freedom`: a pose on a chain of more than six joints, a
position on one of more than three, position priority once its orientation is met on more than six), many
configurations meet it; a request's **preference** says which one is the answer:

=========== ============================================================================================
``nearest`` the least motion from the start, each joint scaled by its range (a stream's and teleoperation's
            default: no joint flips between neighbouring targets)
``smooth``  the least bending, ``Σ qⱼ²`` over the joints that bend at rest (the paper's angle cost: rolls
            and the insertion do not bend the instrument)
``any``     whichever the solve reaches (no choice made: the fastest)
=========== ============================================================================================

Both are costs :func:`preference_cost` of one form, ``Σ (wⱼ·(qⱼ − refⱼ))²`` (:func:`preference_terms`), that the
null-space finish (:func:`service.core.kernels.goals.prefer`) lowers with the goal held.
"""

from __future__ import annotations

import math

import numpy as np

from service.core import libm
from service.core.types import Array, Goal, Prefer

GOALS: tuple[Goal, ...] = ("pose", "position", "position_priority")
PREFERENCES: tuple[Prefer, ...] = ("nearest", "smooth", "any")
GOAL_ROWS: dict[Goal, int] = {"pose": 6, "position": 3, "position_priority": 6}  # constraints of a goal met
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


def freedom(goal: Goal, dof: int) -> int:
    """The dimension of the configurations that meet ``goal`` on a chain of ``dof`` joints, away from singularities
    (0: the answer is isolated, a preference has nothing to choose): ``dof`` less the goal's constraints (a pose
    and a met position priority six, a position three)."""
    return max(dof - GOAL_ROWS[goal], 0)


def preference_terms(prefer: Prefer, q_start: Array, lower: Array, upper: Array, bends: Array,
                     inverse_range: Array | None = None) -> tuple[Array, Array]:
    """``(ref, w)`` of a preference's cost ``Σ (wⱼ·(qⱼ − refⱼ))²`` (:func:`preference_cost`): ``nearest``, the
    start and one over each joint's range (``upper − lower``; ``inverse_range``, when given, is that, made once by a
    caller that asks for many); ``smooth``, straight (0) and 1 for each joint that bends at rest (``bends``, 1.0 or
    0.0 per joint), 0 for the others.

    :raises ValueError: for ``any`` (no cost) or another name.
    """
    if prefer == "nearest":
        w = 1.0 / (np.asarray(upper) - np.asarray(lower)) if inverse_range is None else inverse_range.copy()
        return np.array(q_start, dtype=np.float64), w
    if prefer == "smooth":
        return np.zeros(len(bends)), np.asarray(bends, dtype=np.float64).copy()
    raise ValueError(f"prefer: {prefer!r} has no cost (expected nearest or smooth)")


LIMIT_MARGIN = 0.25  # the share of each joint's range at either end that a preference keeps out of, softly
MARGIN_WEIGHT = 3.0  # the margin's weight per range: 1 % of the range past a soft bound costs as 3 % of motion


def margin_bounds(lower: Array, upper: Array) -> Array:
    """``(3, J)``: :func:`limit_margin` of a start inside every joint's margin (its ratchet not engaged), made once
    per instrument by a caller that asks for many."""
    lower, upper = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    span = upper - lower
    return np.stack([lower + LIMIT_MARGIN * span, upper - LIMIT_MARGIN * span, MARGIN_WEIGHT / span])


def limit_margin(q_start: Array, lower: Array, upper: Array, bounds: Array | None = None) -> Array:
    """``(3, J)``: the soft bounds a preference keeps the joints within, and their weights: the outer
    :data:`LIMIT_MARGIN` of each joint's range at either end, or the start's own value where it is deeper there (a
    ratchet: it never pulls a joint out, so a held target does not move the instrument; it only makes going deeper
    cost); going past costs ``(MARGIN_WEIGHT · excess / range)²``. Without it the least motion slides a redundant
    chain along its limits until the pose needs a far solution (a 1 kHz stream on a held-out 7-joint chain jumped
    0.9 of a joint's range once in 10,000 samples, 2,372 times the path's own step); the margin and its weight were
    chosen on the streams of ``experiments/prefer_eval.py``'s chains (seed 2000) and checked on others (seeds
    2001-2003): see its results for what they do and do not remove (a chain slid to its limits all the same).
    ``bounds``: :func:`margin_bounds` of ``lower`` and ``upper``, when the caller made them."""
    soft = margin_bounds(lower, upper) if bounds is None else bounds.copy()
    q0 = np.asarray(q_start, dtype=np.float64)
    np.minimum(soft[0], q0, out=soft[0])
    np.maximum(soft[1], q0, out=soft[1])
    return soft


def margin_cost(q: Array, soft: Array) -> float:
    """``Σ (sⱼ·eⱼ)²`` of ``q`` (J,) past the soft bounds of :func:`limit_margin` (``soft``): what the compiled
    finish adds to the preference's cost (its twin)."""
    q = np.asarray(q, dtype=np.float64)
    past = np.maximum(soft[0] - q, 0.0) + np.maximum(q - soft[1], 0.0)
    return float(np.sum((soft[2] * past) ** 2))


def preference_cost(q: Array, ref: Array, w: Array) -> float:
    """``Σ (wⱼ·(qⱼ − refⱼ))²`` of ``q`` (J,): what a preference asks (the compiled kernel lowers it with the
    :func:`limit_margin` beside)."""
    d = np.asarray(w) * (np.asarray(q) - ref)
    return float(d @ d)
