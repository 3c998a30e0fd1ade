from __future__ import annotations

import numpy as np
import pytest

from service.core.kinematics import Instrument, check_transform, orientation_error_deg, pose_error, position_error_mm
from service.core.rotations import (
    matrix_from_quaternion,
    matrix_from_rotvec,
    quaternion_from_matrix,
    rotvec_from_matrix,
)


def test_fk_matches_every_golden_case_single_and_batched(instrument, golden):
    q, T = golden
    assert len(q) >= 20
    assert np.abs(instrument.fk(q) - T).max() < 1e-6
    for qi, Ti in zip(q, T, strict=True):
        assert instrument.fk(qi).shape == (4, 4)
        assert np.abs(instrument.fk(qi) - Ti).max() < 1e-6


def test_instrument_is_straight_at_zero(instrument):
    T = instrument.fk(np.zeros(5))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 46.5], atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)


def _numeric_jacobian(instrument: Instrument, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    jac = np.zeros((len(q), 6, 5))
    for k in range(5):
        dq = np.zeros(5)
        dq[k] = h
        plus, minus = instrument.fk(q + dq), instrument.fk(q - dq)
        jac[:, :3, k] = (plus[:, :3, 3] - minus[:, :3, 3]) / (2 * h)
        d_rot = plus[:, :3, :3] @ np.swapaxes(minus[:, :3, :3], -1, -2)
        jac[:, 3:, k] = rotvec_from_matrix(d_rot) / (2 * h)
    return jac


def test_jacobian_matches_central_differences_on_1000_configurations(instrument, rng):
    q = instrument.random_q(rng, 1000)
    analytic = instrument.jacobian(q)
    numeric = _numeric_jacobian(instrument, q)
    assert analytic.shape == (1000, 6, 5)
    # relative to the entry's magnitude, floored at 1 so that structural zeros compare absolutely
    rel = np.abs(analytic - numeric) / np.maximum(np.abs(numeric), 1.0)
    assert rel.max() < 1e-6
    np.testing.assert_allclose(instrument.jacobian(q[0]), analytic[0], rtol=0, atol=1e-12)


def test_jacobian_of_insertion_is_the_insertion_axis(instrument, rng):
    q = instrument.random_q(rng)
    J = instrument.jacobian(q)
    tip2base = instrument.fk(q)
    # The prismatic joint comes first: it moves the whole instrument along base z, turning nothing.
    np.testing.assert_allclose(J[:, 0], [0, 0, 1, 0, 0, 0], atol=1e-12)
    # The distal roll turns about the tool's own axis, which passes through the tip.
    np.testing.assert_allclose(J[3:, 4], tip2base[:3, 2], atol=1e-12)
    np.testing.assert_allclose(J[:3, 4], 0.0, atol=1e-12)


@pytest.mark.parametrize(
    ("value", "fragment"),
    [
        (np.zeros(4), "expected shape (5,)"),
        (np.zeros((3, 6)), "got (3, 6)"),
        (np.zeros((2, 3, 5)), "got (2, 3, 5)"),
        ([0.0, 0.0, np.nan, 0.0, 0.0], "finite"),
        ([0.0, np.inf, 0.0, 0.0, 0.0], "finite"),
        ("abcde", "expected numbers"),
        ([[1, 2], [3]], "expected numbers"),
    ],
)
def test_bad_joint_vectors_are_refused_with_what_was_received(instrument, value, fragment):
    with pytest.raises(ValueError, match="q:") as err:
        instrument.fk(value)
    assert fragment in str(err.value)
    with pytest.raises(ValueError, match="q:"):
        instrument.jacobian(value)


def test_pose_error_of_a_known_offset(instrument):
    tip2base = np.eye(4)
    angle = np.radians(30.0)
    target2base = np.eye(4)
    target2base[:3, :3] = matrix_from_rotvec(np.array([0.0, 0.0, angle]))
    target2base[:3, 3] = [3.0, 4.0, 0.0]
    e = pose_error(tip2base, target2base)
    np.testing.assert_allclose(e, [3.0, 4.0, 0.0, 0.0, 0.0, angle], atol=1e-12)
    assert position_error_mm(tip2base, target2base) == pytest.approx(5.0)
    assert orientation_error_deg(tip2base, target2base) == pytest.approx(30.0)


def test_pose_error_is_zero_at_the_target_and_batched(instrument, rng):
    T = instrument.fk(instrument.random_q(rng, 50))
    assert np.abs(pose_error(T, T)).max() < 1e-12
    assert pose_error(T, T[::-1]).shape == (50, 6)


def test_rotation_conversions_round_trip_including_half_turns(rng):
    rotvecs = rng.normal(size=(500, 3))
    rotvecs *= (rng.uniform(0, np.pi, size=500) / np.linalg.norm(rotvecs, axis=1))[:, None]
    rotvecs[0] = [np.pi, 0, 0]
    rotvecs[1] = [0, 1e-14, 0]
    R = matrix_from_rotvec(rotvecs)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    back = rotvec_from_matrix(R)
    np.testing.assert_allclose(matrix_from_rotvec(back), R, atol=1e-9)
    q = quaternion_from_matrix(R)
    assert np.all(q[:, 3] >= 0)
    np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)


def test_limit_helpers(instrument, rng):
    q = instrument.random_q(rng, 100)
    assert np.all(instrument.within_limits(q))
    outside = q.copy()
    outside[:, 1] = 0.9
    assert not np.any(instrument.within_limits(outside))
    assert np.all(instrument.within_limits(instrument.clamp(outside)))
    assert instrument.within_limits(np.full(5, np.nan)) is False
    np.testing.assert_array_equal(instrument.clamp(np.array([-1, -1, 1, 0, 0.0])), [0, -0.88, 0.88, 0, 0])


def test_check_transform_refuses_improper_rotations_and_bad_rows(instrument):
    T = instrument.fk(np.zeros(5))
    assert check_transform(T) is not None
    mirrored = T.copy()
    mirrored[:3, 0] *= -1
    with pytest.raises(ValueError, match="determinant"):
        check_transform(mirrored)
    skewed = T.copy()
    skewed[0, 1] += 0.01
    with pytest.raises(ValueError, match="orthonormal"):
        check_transform(skewed)
    bad_row = T.copy()
    bad_row[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        check_transform(bad_row)
    with pytest.raises(ValueError, match="shape"):
        check_transform(np.eye(3))
