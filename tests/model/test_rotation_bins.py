"""The rotation maths of the action head: Euler bins, their decoding, the geodesic error, augmented labels."""

from __future__ import annotations

import numpy as np
import pytest

from dynarend_data.geometry.se3 import (
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    random_rotation,
    rotation_distance,
)
from dynarend_data.model.action import bins_to_quat_xyzw, quat_to_bins, rotation_error_deg

BIN = 5.0


def _wrapped(deg: np.ndarray) -> np.ndarray:
    """Angles in degrees wrapped to [-180, 180)."""
    return (deg + 180.0) % 360.0 - 180.0


def test_encode_decode_within_half_a_bin_per_axis_and_the_geodesic_bound() -> None:
    rng = np.random.default_rng(0)
    R = random_rotation(rng, 2000)
    q = matrix_to_quat_xyzw(R)
    bins = quat_to_bins(q, BIN)
    assert bins.shape == (2000, 3) and bins.min() >= 0 and bins.max() < 72
    dec = bins_to_quat_xyzw(bins, BIN)
    e_true = np.degrees(matrix_to_euler_xyz(R))
    e_dec = np.degrees(matrix_to_euler_xyz(quat_xyzw_to_matrix(dec)))
    away = np.abs(e_true[:, 1]) < 85.0  # Euler angles are defined per axis away from gimbal lock (|pitch| = 90)
    per_axis = np.abs(_wrapped(e_dec - e_true))[away]
    assert per_axis.max() <= BIN / 2 + 1e-9
    geo = rotation_error_deg(bins, q, BIN)
    # R = Rz(c) Ry(b) Rx(a): the triangle inequality bounds the geodesic error by the sum of the three axis errors
    assert geo.max() <= 3 * BIN / 2 + 1e-9
    assert 2.0 < float(np.mean(geo)) < 3.5  # uniform per-axis errors in [-2.5, 2.5]: ~2.6 deg on average


def test_quaternion_sign_and_euler_wrap_give_the_same_bins() -> None:
    # the synthetic robot's pose: fingers down (roll 180 deg, at the wrap of (-180, 180]) and a yaw
    for yaw in (-89.0, -15.9, 0.0, 15.9, 44.0, 179.0):
        R = euler_xyz_to_matrix(np.radians([180.0, 0.0, yaw]))
        q = matrix_to_quat_xyzw(R)
        b = quat_to_bins(q, BIN)
        assert np.array_equal(b, quat_to_bins(-q, BIN))  # q and -q are one rotation
        R_neg = euler_xyz_to_matrix(np.radians([-180.0, 0.0, yaw]))  # roll -180 is roll +180
        assert np.array_equal(b, quat_to_bins(matrix_to_quat_xyzw(R_neg), BIN))
        # and the same roll a hair either side of the wrap lands in bin 0 (bins 71 / 1 are 5 degrees away)
        for eps in (-1e-7, 1e-7):
            R_eps = euler_xyz_to_matrix(np.radians([180.0 + eps, 0.0, yaw]))
            assert quat_to_bins(matrix_to_quat_xyzw(R_eps), BIN)[0] == 0
        # only the yaw is off a bin centre: the error is its distance to the nearest multiple of 5 degrees
        assert float(rotation_error_deg(b, q, BIN)) == pytest.approx(abs(yaw - 5.0 * round(yaw / 5.0)), abs=1e-6)


def test_rotation_error_of_equal_rotations_is_zero_and_of_a_known_offset_is_that() -> None:
    rng = np.random.default_rng(1)
    bins = np.stack([rng.integers(0, 72, 50), rng.integers(20, 52, 50), rng.integers(0, 72, 50)], axis=1)
    q = bins_to_quat_xyzw(bins, BIN)
    np.testing.assert_allclose(rotation_error_deg(bins, q, BIN), 0.0, atol=1e-5)
    # an offset of k bins about the extrinsic z axis (the last Euler angle) is a rotation of 5 k degrees about z
    for k in (1, 3, 9, 36):
        off = bins.copy()
        off[:, 2] = (off[:, 2] + k) % 72
        np.testing.assert_allclose(rotation_error_deg(off, q, BIN), min(5.0 * k, 360.0 - 5.0 * k), atol=1e-5)
    # a known rotation about an arbitrary axis applied to a bin centre: the geodesic error is its angle
    for ang in (7.0, 23.0, 90.0, 170.0):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        th = np.radians(ang)
        D = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
        R = quat_xyzw_to_matrix(q[0]) @ D
        assert float(rotation_error_deg(bins[0], matrix_to_quat_xyzw(R), BIN)) == pytest.approx(ang, abs=1e-5)
        assert float(np.degrees(rotation_distance(R, quat_xyzw_to_matrix(q[0])))) == pytest.approx(ang, abs=1e-5)
