"""Rotation conversions, vectorized over leading batch dimensions.

Conventions, stated once: quaternions are scalar-last ``[qx, qy, qz, qw]`` (the wire order, as in
ROS and Foxglove); rotation vectors ("Euler vectors" in the paper) are axis times angle in rad;
rotation matrices act on column vectors, ``R @ v``.
"""

from __future__ import annotations

import numpy as np

from service.core import libm
from service.core.types import Array


def quaternion_from_matrix(R: Array) -> Array:
    """Unit quaternions ``(..., 4)`` scalar-last with ``qw >= 0`` from rotation matrices ``(..., 3, 3)``.

    Shepperd's method in matrix form: for a rotation, ``K = 4·q·qᵀ`` below, so the row of ``K`` with
    the largest diagonal entry is ``q`` times a large factor; it is accurate for every rotation,
    half turns included.
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    K = np.stack([
        np.stack([1 + m00 - m11 - m22, m01 + m10, m02 + m20, m21 - m12], axis=-1),
        np.stack([m01 + m10, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], axis=-1),
        np.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], axis=-1),
        np.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], axis=-1),
    ], axis=-2)
    pick = np.argmax(np.diagonal(K, axis1=-2, axis2=-1), axis=-1)
    q = np.take_along_axis(K, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0.0, -q, q)


def rotation_rows(x: float, y: float, z: float, w: float) -> list[list[float]]:
    """The rotation matrix of one unit quaternion ``[x, y, z, w]`` (scalar last) as three rows of Python floats:
    :func:`matrix_from_quaternion`'s formulas, for a caller that builds its own array."""
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]


def matrix_from_quaternion(quat: Array) -> Array:
    """Rotation matrices ``(..., 3, 3)`` from unit quaternions ``(..., 4)`` scalar-last.

    The caller checks the norm (the wire validator does, to 1e-6); this function does not renormalize.
    """
    quat = np.asarray(quat, dtype=np.float64)
    if quat.ndim == 1:  # one quaternion (every request): the same formulas on floats, 8 times faster
        x, y, z, w = (float(v) for v in quat)
        return np.array(rotation_rows(x, y, z, w))
    x, y, z, w = np.moveaxis(quat, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def rotvec_from_matrix(R: Array) -> Array:
    """Rotation vectors ``(..., 3)`` (axis × angle, rad, angle in [0, π]) of rotation matrices ``(..., 3, 3)``."""
    q = quaternion_from_matrix(R)
    vec = q[..., :3]
    sin_half = np.linalg.norm(vec, axis=-1)
    angle = 2.0 * libm.atan2(sin_half, q[..., 3])
    # angle / sin(angle/2) → 2 as the angle → 0: the limit keeps tiny errors exact.
    scale = np.where(sin_half > 1e-12, angle / np.maximum(sin_half, 1e-300), 2.0)
    return vec * scale[..., None]


def matrix_from_rotvec(rotvec: Array) -> Array:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.linalg.norm(rotvec, axis=-1)
    half = 0.5 * angle
    # sin(θ/2)/θ → 1/2 as θ → 0.
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    quat = np.concatenate([rotvec * k[..., None], np.cos(half)[..., None]], axis=-1)
    return matrix_from_quaternion(quat)
