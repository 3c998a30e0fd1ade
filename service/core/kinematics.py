"""Forward kinematics, geometric Jacobian, pose error and joint limits of the instrument.

Pure numpy, no I/O (the description is read by :mod:`service.core.description`). Units: mm and rad.
Frames: a transform ``A2B`` maps coordinates in frame A into frame B (pytransform3d's convention), so
``tip2base`` is the 4×4 homogeneous pose of the tool tip in the instrument's base frame and ``target2base``
a requested pose; the model and its reference data are stated in ``docs/kinematics.md``.

Each joint is ``Rx(α)·Tx(a)`` (constant) followed by a joint part that is always of the form
``[Rz(φ) | t]``:

=========== ================ ==========================================
type        φ                t
=========== ================ ==========================================
prismatic   θ                (0, 0, d + q)
revolute    θ + q            (0, 0, d)
rolling     θ + q + θ_off    (2r·cos(θ + q/2), 2r·sin(θ + q/2), d)
=========== ================ ==========================================

The rolling row is ``Rz(θ + q/2)·Tx(2r)·Rz(q/2 + θ_off)·Tz(d)`` multiplied out (``docs/kinematics.md``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from service.core.description import InstrumentDescription, load_description
from service.core.rotations import rotvec_from_matrix
from service.core.types import Array


class FieldError(ValueError):
    """A value a check refused, naming it: ``str()`` is ``"<field>: <problem>"``.

    Callers that must say which input was wrong (the wire decoder) read the attributes, not the text.

    :param field: the value's name as the caller gave it, with an index where one part is wrong (``matrix[3]``).
    :param problem: what is wrong, with what was received and what was expected.
    """

    def __init__(self, field: str, problem: str) -> None:
        super().__init__(f"{field}: {problem}")
        self.field, self.problem = field, problem


def check_finite_array(value: object, name: str, shape_tail: tuple[int, ...], batch: bool = True) -> Array:
    """``value`` as a float64 array of shape ``shape_tail`` or ``(N, *shape_tail)``, all finite.

    :raises FieldError: (a ValueError) named ``name``, saying what was received and what was expected.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FieldError(name, f"expected numbers of shape {shape_tail}, got {value!r} ({exc})") from None
    ok_shape = arr.shape == shape_tail or (batch and arr.ndim == len(shape_tail) + 1 and arr.shape[1:] == shape_tail)
    if not ok_shape:
        expected = f"{shape_tail} or (N, {', '.join(map(str, shape_tail))})" if batch else f"{shape_tail}"
        raise FieldError(name, f"expected shape {expected}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0].tolist()
        raise FieldError(name, f"expected finite values, got {arr[tuple(bad)]} at index {bad}")
    return arr


@dataclass(frozen=True)
class _Chain:
    """The description as arrays, one entry per joint, for the vectorized kernels."""

    constant: Array  # (J, 4, 4) Rx(α)·Tx(a)
    theta: Array  # (J,)
    d: Array  # (J,)
    two_r: Array  # (J,) 2·rolling radius (0 for other joints)
    theta_off: Array  # (J,)
    prismatic: NDArray[np.bool_]  # (J,)
    rolling: NDArray[np.bool_]  # (J,)
    tool: Array  # (4, 4) Tz(tool_length)


def _constant_part(alpha: float, a: float) -> Array:
    ca, sa = np.cos(alpha), np.sin(alpha)
    return np.array([[1.0, 0.0, 0.0, a], [0.0, ca, -sa, 0.0], [0.0, sa, ca, 0.0], [0.0, 0.0, 0.0, 1.0]])


class Instrument:
    """The kinematic model of one instrument.

    :param description: the joint table; :meth:`default` loads the shipped one (Table I).
    """

    def __init__(self, description: InstrumentDescription) -> None:
        self.description = description
        joints = description.joints
        self.dof = len(joints)
        self.lower: Array = np.array([j.lower for j in joints])
        self.upper: Array = np.array([j.upper for j in joints])
        self.joint_types: tuple[str, ...] = tuple(j.type for j in joints)
        tool = np.eye(4)
        tool[2, 3] = description.tool_length
        self._chain = _Chain(
            constant=np.stack([_constant_part(j.alpha, j.a) for j in joints]),
            theta=np.array([j.theta for j in joints]),
            d=np.array([j.d for j in joints]),
            two_r=np.array([2.0 * j.rolling_radius if j.type == "rolling" else 0.0 for j in joints]),
            theta_off=np.array([j.theta_off if j.type == "rolling" else 0.0 for j in joints]),
            prismatic=np.array([j.type == "prismatic" for j in joints]),
            rolling=np.array([j.type == "rolling" for j in joints]),
            tool=tool,
        )

    @classmethod
    def default(cls) -> Instrument:
        """The instrument of the paper's Table I, from the shipped description file."""
        return cls(load_description())

    @classmethod
    def from_file(cls, path: str | Path) -> Instrument:
        return cls(load_description(path))

    @property
    def chain(self) -> _Chain:
        """The description as per-joint arrays ``(J,)`` (mm, rad), the numbers every kinematics here uses;
        read, never written (:func:`service.core.kernels.layout.chain_array` copies them for the compiled kernels)."""
        return self._chain

    # -- kinematics ---------------------------------------------------------------------------------

    def _joint_parts(self, q: Array) -> tuple[Array, Array]:
        """Per-joint ``φ`` ``(N, J)`` and ``t`` ``(N, J, 3)`` of the joint part ``[Rz(φ) | t]``."""
        c = self._chain
        q_rot = np.where(c.prismatic, 0.0, q)
        phi = c.theta + q_rot + c.theta_off
        half = c.theta + 0.5 * q
        t = np.empty((*q.shape, 3))
        t[..., 0] = c.two_r * np.cos(half)
        t[..., 1] = c.two_r * np.sin(half)
        t[..., 2] = c.d + np.where(c.prismatic, q, 0.0)
        return phi, t

    def _part_matrices(self, q: Array) -> Array:
        """The joint parts ``[Rz(φ) | t]`` as matrices ``(N, J, 4, 4)`` for ``q`` ``(N, J)``."""
        phi, t = self._joint_parts(q)
        cp, sp = np.cos(phi), np.sin(phi)
        parts = np.zeros((q.shape[0], self.dof, 4, 4))
        parts[..., 0, 0] = cp
        parts[..., 0, 1] = -sp
        parts[..., 1, 0] = sp
        parts[..., 1, 1] = cp
        parts[..., 2, 2] = 1.0
        parts[..., :3, 3] = t
        parts[..., 3, 3] = 1.0
        return parts

    def _frames(self, q: Array) -> tuple[Array, Array]:
        """Frames before each joint part ``(N, J, 4, 4)`` and the tip ``(N, 4, 4)`` for ``q`` ``(N, J)``."""
        c = self._chain
        n = q.shape[0]
        parts = self._part_matrices(q)
        before = np.empty((n, self.dof, 4, 4))
        current = np.broadcast_to(np.eye(4), (n, 4, 4))
        for j in range(self.dof):
            before[:, j] = current @ c.constant[j]
            current = before[:, j] @ parts[:, j]
        return before, current @ c.tool

    def fk(self, q: Array) -> Array:
        """Tip pose ``tip2base``: ``(J,) -> (4, 4)``, batched ``(N, J) -> (N, 4, 4)``.

        :raises ValueError: on a wrong shape or a non-finite value.
        """
        q = check_finite_array(q, "q", (self.dof,))
        tips = self.fk_batch(np.atleast_2d(q))
        return tips[0] if q.ndim == 1 else tips

    def link_frames(self, q: Array) -> Array:
        """Frame of every link after its joint, then the tip: ``(J,) -> (J + 1, 4, 4)``, ``link_j2base``.

        For viewers (Foxglove's 3D panel draws the chain from these).
        """
        q = check_finite_array(q, "q", (self.dof,), batch=False)
        before, tip = self._frames(q[None])
        after = before[0] @ self._part_matrices(q[None])[0]
        return np.concatenate([after, tip])

    def fk_batch(self, q: Array) -> Array:
        """Tip poses ``(N, 4, 4)`` of ``q`` ``(N, 5)`` that the caller has checked (hot loops)."""
        return self._frames(q)[1]

    def jacobian(self, q: Array) -> Array:
        """Geometric Jacobian of the tip in the base frame: ``(J,) -> (6, J)``, ``(N, J) -> (N, 6, J)``.

        Rows 0-2 are the tip's linear velocity (mm per unit of q: mm/mm or mm/rad), rows 3-5 its
        angular velocity (rad per unit of q). A rolling joint turns about the same axis at two
        centres, half its rate at each: the joint origin and the contact centre 2r further along x.
        """
        q = check_finite_array(q, "q", (self.dof,))
        jac = self.fk_and_jacobian(np.atleast_2d(q))[1]
        return jac[0] if q.ndim == 1 else jac

    def fk_and_jacobian(self, q: Array) -> tuple[Array, Array]:
        """Tip poses ``(N, 4, 4)`` and Jacobians ``(N, 6, 5)`` of ``q`` ``(N, 5)`` in one pass.

        For solvers that need both each iteration; the caller has checked ``q`` (see :meth:`jacobian`).
        """
        before, tip = self._frames(q)
        c = self._chain
        z = before[..., :3, 2]  # (N, J, 3) joint axes in base
        origin = before[..., :3, 3]  # (N, J, 3)
        p_tip = tip[:, None, :3, 3]
        _, t = self._joint_parts(q)
        # Contact centre of a rolling joint: origin + R_before · (2r cos, 2r sin, 0).
        t[..., 2] = 0.0
        centre = origin + np.einsum("njab,njb->nja", before[..., :3, :3], t)
        lever = np.where(c.rolling[:, None], 0.5 * ((p_tip - origin) + (p_tip - centre)), p_tip - origin)
        linear = np.where(c.prismatic[:, None], z, np.cross(z, lever))
        angular = np.where(c.prismatic[:, None], 0.0, z)
        return tip, np.concatenate([linear, angular], axis=-1).transpose(0, 2, 1)

    # -- joint limits -------------------------------------------------------------------------------

    def clamp(self, q: Array) -> Array:
        """``q`` bounded to the joint limits, elementwise, any leading shape."""
        return np.clip(q, self.lower, self.upper)

    def within_limits(self, q: Array, tolerance: float = 0.0) -> NDArray[np.bool_] | bool:
        """Whether every joint of ``q`` ``(..., 5)`` is inside ``[lower - tol, upper + tol]``; finite only."""
        q = np.asarray(q, dtype=np.float64)
        ok = np.isfinite(q) & (q >= self.lower - tolerance) & (q <= self.upper + tolerance)
        result = np.all(ok, axis=-1)
        return bool(result) if result.ndim == 0 else result

    def random_q(self, rng: np.random.Generator, n: int | None = None) -> Array:
        """Uniform joint vectors inside the limits: ``(J,)`` or ``(n, J)``."""
        size = (self.dof,) if n is None else (n, self.dof)
        return rng.uniform(self.lower, self.upper, size=size)


# -- pose error --------------------------------------------------------------------------------------


def pose_error(tip2base: Array, target2base: Array) -> Array:
    """Error from the current pose to the target, ``(..., 4, 4) -> (..., 6)``.

    Elements 0-2: ``p_target - p_tip`` in mm (base frame); elements 3-5: rotation vector of
    ``R_target·R_tipᵀ`` in rad (base frame), the rotation that takes the tip onto the target.
    """
    dp = target2base[..., :3, 3] - tip2base[..., :3, 3]
    dR = target2base[..., :3, :3] @ np.swapaxes(tip2base[..., :3, :3], -1, -2)
    return np.concatenate([dp, rotvec_from_matrix(dR)], axis=-1)


def position_error_mm(tip2base: Array, target2base: Array) -> Array:
    """Euclidean distance between tip and target positions, mm, ``(..., 4, 4) -> (...)``."""
    return np.asarray(np.linalg.norm(target2base[..., :3, 3] - tip2base[..., :3, 3], axis=-1))


def orientation_error_deg(tip2base: Array, target2base: Array) -> Array:
    """Angle of ``R_target·R_tipᵀ`` in degrees, ``(..., 4, 4) -> (...)``."""
    dR = target2base[..., :3, :3] @ np.swapaxes(tip2base[..., :3, :3], -1, -2)
    return np.degrees(np.linalg.norm(rotvec_from_matrix(dR), axis=-1))


def check_transform(value: object, name: str = "T", batch: bool = True, atol: float = 1e-6) -> Array:
    """``value`` as a homogeneous transform ``(4, 4)`` (or ``(N, 4, 4)``): finite, rotation proper.

    :raises FieldError: (a ValueError) named ``name`` (``name[3]`` for the last row) on a wrong shape, a
        non-finite value, a rotation that is not orthonormal with determinant +1 (within ``atol``), or a
        last row other than ``0 0 0 1``.
    """
    T = check_finite_array(value, name, (4, 4), batch=batch)
    R = T[..., :3, :3]
    ortho = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max()
    if ortho > atol:
        raise FieldError(name, f"rotation part is not orthonormal (max |R·Rᵀ - I| = {ortho:.3g} > {atol})")
    det = np.linalg.det(R)
    if np.any(np.abs(det - 1.0) > atol):
        raise FieldError(name, f"rotation part has determinant {np.min(det):.6g}, expected +1")
    if np.abs(T[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max() > 0.0:
        raise FieldError(f"{name}[3]", f"last row must be [0, 0, 0, 1], got {T[..., 3, :].tolist()}")
    return T
