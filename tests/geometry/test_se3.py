from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynarend_data.errors import GeometryError
from dynarend_data.geometry import se3

SETTINGS = settings(max_examples=60, deadline=None)

_unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = st.tuples(_unit, _unit, _unit, _unit).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1)
vec3 = st.tuples(*[st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False)] * 3).map(np.array)


def _transform(q: np.ndarray, t: np.ndarray) -> np.ndarray:
    return se3.make_transform(se3.quat_xyzw_to_matrix(q), t)


def _quat_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Rotation angle between two unit quaternions."""
    d = abs(float(np.dot(q0, q1)))
    return 2.0 * math.acos(min(1.0, d))


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ------------------------------------------------------------------------------------------------- quaternions


@SETTINGS
@given(quats)
def test_quat_matrix_quat_round_trip(q: np.ndarray) -> None:
    R = se3.quat_xyzw_to_matrix(q)
    assert R.shape == (3, 3) and R.dtype == np.float64
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    q2 = se3.matrix_to_quat_xyzw(R)
    qn = q / np.linalg.norm(q)
    assert q2[3] >= 0.0
    assert min(np.abs(q2 - qn).max(), np.abs(q2 + qn).max()) < 1e-9
    np.testing.assert_allclose(se3.quat_xyzw_to_matrix(q2), R, atol=1e-12)


def test_quat_conventions_and_half_turns() -> None:
    # 90 degrees about z, xyzw order: (0, 0, sin 45, cos 45).
    q = np.array([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(se3.quat_xyzw_to_matrix(q), _rz(math.pi / 2), atol=1e-15)
    # Half turns (w = 0) about each axis and an oblique axis: Shepperd's method keeps full accuracy.
    rng = np.random.default_rng(3)
    axes = [np.eye(3)[i] for i in range(3)] + [rng.standard_normal(3) for _ in range(20)]
    for axis in axes:
        R = se3.axis_angle_to_matrix(axis, math.pi)
        q = se3.matrix_to_quat_xyzw(R)
        assert abs(q[3]) < 1e-12
        np.testing.assert_allclose(se3.quat_xyzw_to_matrix(q), R, atol=1e-12)
    # Batches.
    Rs = se3.random_rotation(rng, (4, 5))
    qs = se3.matrix_to_quat_xyzw(Rs)
    assert qs.shape == (4, 5, 4) and np.all(qs[..., 3] >= 0)
    np.testing.assert_allclose(se3.quat_xyzw_to_matrix(qs), Rs, atol=1e-12)


@pytest.mark.parametrize("bad", [[0, 0, 0, 0], [np.nan, 0, 0, 1], [0, 0, 1]])
def test_quat_rejects_zero_nonfinite_and_bad_shape(bad: list[float]) -> None:
    with pytest.raises(GeometryError, match="quat_xyzw"):
        se3.quat_xyzw_to_matrix(bad)


# --------------------------------------------------------------------------------------------------- transforms


@SETTINGS
@given(quats, vec3, quats, vec3)
def test_invert_compose_identity(q0: np.ndarray, t0: np.ndarray, q1: np.ndarray, t1: np.ndarray) -> None:
    A = _transform(q0, t0)
    B = _transform(q1, t1)
    np.testing.assert_allclose(se3.compose(A, se3.invert(A)), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(se3.compose(se3.invert(A), A), np.eye(4), atol=1e-9)
    np.testing.assert_allclose(se3.invert(se3.compose(A, B)), se3.compose(se3.invert(B), se3.invert(A)), atol=1e-9)
    np.testing.assert_allclose(se3.invert(A), np.linalg.inv(A), atol=1e-9)
    # compose is left to right: points of frame c through T_a_b @ T_b_c.
    p = np.array([[0.1, -2.0, 3.0], [4.0, 0.5, -1.0]])
    np.testing.assert_allclose(
        se3.transform_points(se3.compose(A, B), p), se3.transform_points(A, se3.transform_points(B, p)), atol=1e-9
    )


def test_transform_points_and_directions_shapes() -> None:
    rng = np.random.default_rng(0)
    T = se3.make_transform(se3.random_rotation(rng), [1.0, 2.0, 3.0])
    pts = rng.standard_normal((7, 3))
    out = se3.transform_points(T, pts)
    np.testing.assert_allclose(out, (T[:3, :3] @ pts.T).T + T[:3, 3], atol=1e-12)
    np.testing.assert_allclose(se3.transform_points(T, pts[0]), out[0], atol=1e-12)
    dirs = se3.transform_directions(T, pts)
    np.testing.assert_allclose(dirs, (T[:3, :3] @ pts.T).T, atol=1e-12)
    np.testing.assert_allclose(se3.transform_directions(T[:3, :3], pts), dirs, atol=1e-12)
    # Batched transforms with batched points.
    Ts = se3.make_transform(se3.random_rotation(rng, 3), rng.standard_normal((3, 3)))
    P = rng.standard_normal((3, 5, 3))
    outb = se3.transform_points(Ts, P)
    for i in range(3):
        np.testing.assert_allclose(outb[i], se3.transform_points(Ts[i], P[i]), atol=1e-12)
    np.testing.assert_allclose(se3.invert(Ts) @ Ts, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-12)
    with pytest.raises(GeometryError, match="points_b"):
        se3.transform_points(T, np.zeros((4, 2)))
    with pytest.raises(GeometryError, match="at least one"):
        se3.compose()


@SETTINGS
@given(quats, vec3)
def test_pose7_round_trip(q: np.ndarray, t: np.ndarray) -> None:
    T = _transform(q, t)
    p = se3.matrix_to_pose7(T)
    assert p.shape == (7,) and p[6] >= 0
    np.testing.assert_allclose(p[:3], t, atol=1e-12)
    np.testing.assert_allclose(se3.pose7_to_matrix(p), T, atol=1e-12)
    # An unnormalised, sign-flipped quaternion gives the same transform.
    p2 = np.concatenate([t, -3.0 * q])
    np.testing.assert_allclose(se3.pose7_to_matrix(p2), T, atol=1e-12)


def test_as_rotation_repairs_and_rejects() -> None:
    rng = np.random.default_rng(1)
    R = se3.random_rotation(rng)
    noisy = R + 1e-6 * rng.standard_normal((3, 3))
    fixed = se3.as_rotation(noisy)
    np.testing.assert_allclose(fixed.T @ fixed, np.eye(3), atol=1e-14)
    assert np.linalg.det(fixed) == pytest.approx(1.0, abs=1e-14)
    assert np.abs(fixed - R).max() < 1e-5
    # Batch.
    Rs = se3.random_rotation(rng, 6)
    np.testing.assert_allclose(se3.as_rotation(Rs + 1e-7), Rs, atol=1e-5)

    reflection = R @ np.diag([1.0, 1.0, -1.0])
    with pytest.raises(GeometryError, match="det") as exc:
        se3.as_rotation(reflection, name="T_base_cam rotation")
    msg = str(exc.value)
    assert "T_base_cam rotation" in msg and "orthonormal, det +1" in msg and "det = -1" in msg
    with pytest.raises(GeometryError, match="det") as exc:
        se3.as_rotation(1.2 * R, name="R_wrist")
    assert "R_wrist" in str(exc.value) and "max |R^T R - I| = 0.44" in str(exc.value)
    with pytest.raises(GeometryError, match=r"\(3, 4\)"):
        se3.as_rotation(np.zeros((3, 4)))
    with pytest.raises(GeometryError, match="finite"):
        se3.as_rotation(np.full((3, 3), np.nan))


def test_as_transform() -> None:
    rng = np.random.default_rng(2)
    T = se3.make_transform(se3.random_rotation(rng), [1.0, -2.0, 0.5])
    np.testing.assert_allclose(se3.as_transform(T), T, atol=1e-12)
    bad_row = T.copy()
    bad_row[3, 0] = 0.3
    with pytest.raises(GeometryError, match=r"T_base_cam: expected last row \[0, 0, 0, 1\]"):
        se3.as_transform(bad_row, name="T_base_cam")
    refl = T.copy()
    refl[:3, :3] = -refl[:3, :3]
    with pytest.raises(GeometryError, match=r"T_base_cam rotation.*det"):
        se3.as_transform(refl, name="T_base_cam")
    with pytest.raises(GeometryError, match=r"\(3, 3\)"):
        se3.as_transform(np.eye(3))


# ------------------------------------------------------------------------------------------------ interpolation


@SETTINGS
@given(quats, quats)
def test_slerp_endpoints_midpoint_constant_speed(qa: np.ndarray, qb: np.ndarray) -> None:
    q0 = qa / np.linalg.norm(qa)
    q1 = qb / np.linalg.norm(qb)
    np.testing.assert_allclose(se3.slerp(q0, q1, 0.0), q0, atol=1e-12)
    end = se3.slerp(q0, q1, 1.0)
    assert min(np.abs(end - q1).max(), np.abs(end + q1).max()) < 1e-9
    total = _quat_angle(q0, q1)  # shortest-path angle, in [0, pi]
    mid = se3.slerp(q0, q1, 0.5)
    assert _quat_angle(q0, mid) == pytest.approx(total / 2, abs=1e-7)
    assert _quat_angle(mid, q1) == pytest.approx(total / 2, abs=1e-7)
    ts = np.linspace(0.0, 1.0, 11)
    qs = se3.slerp(q0, q1, ts)
    assert qs.shape == (11, 4)
    np.testing.assert_allclose(np.linalg.norm(qs, axis=-1), 1.0, atol=1e-12)
    steps = [_quat_angle(qs[i], qs[i + 1]) for i in range(10)]
    np.testing.assert_allclose(steps, total / 10, atol=1e-7)
    # Shortest path: the other sign of q1 gives the same rotations.
    qs_neg = se3.slerp(q0, -q1, ts)
    np.testing.assert_allclose(se3.quat_xyzw_to_matrix(qs_neg), se3.quat_xyzw_to_matrix(qs), atol=1e-9)


def test_slerp_nearly_equal_and_known_value() -> None:
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = np.array([0.0, 0.0, 1e-12, 1.0])
    out = se3.slerp(q0, q1, np.array([0.0, 0.3, 1.0]))
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), 1.0)
    # 0 -> 90 degrees about z at t = 1/3 is 30 degrees about z.
    qz90 = se3.matrix_to_quat_xyzw(_rz(math.pi / 2))
    np.testing.assert_allclose(se3.quat_xyzw_to_matrix(se3.slerp(q0, qz90, 1 / 3)), _rz(math.pi / 6), atol=1e-12)


def test_interpolate_transforms() -> None:
    T0 = se3.make_transform(np.eye(3), [0.0, 0.0, 0.0])
    T1 = se3.make_transform(_rz(math.pi / 2), [1.0, 2.0, 3.0])
    Ts = se3.interpolate_transforms(T0, T1, np.linspace(0, 1, 5))
    assert Ts.shape == (5, 4, 4)
    np.testing.assert_allclose(Ts[0], T0, atol=1e-12)
    np.testing.assert_allclose(Ts[-1], T1, atol=1e-12)
    np.testing.assert_allclose(Ts[2], se3.make_transform(_rz(math.pi / 4), [0.5, 1.0, 1.5]), atol=1e-12)
    np.testing.assert_allclose(se3.rotation_angle(Ts[:, :3, :3]), np.linspace(0, math.pi / 2, 5), atol=1e-12)


# ----------------------------------------------------------------------------------------- axis-angle, angles


@SETTINGS
@given(vec3.filter(lambda v: np.linalg.norm(v) > 1e-3), st.floats(1e-6, math.pi - 1e-6))
def test_axis_angle_round_trip(axis: np.ndarray, angle: float) -> None:
    R = se3.axis_angle_to_matrix(axis, angle)
    a2, th2 = se3.matrix_to_axis_angle(R)
    assert float(th2) == pytest.approx(angle, abs=1e-9)
    np.testing.assert_allclose(a2, axis / np.linalg.norm(axis), atol=1e-6)
    assert float(se3.rotation_angle(R)) == pytest.approx(angle, abs=1e-9)
    np.testing.assert_allclose(R @ axis, axis, atol=1e-9)  # the axis is fixed


def test_rotation_angle_is_accurate_at_small_and_half_turns() -> None:
    for angle in (0.0, 1e-9, 1e-6, 0.5, math.pi - 1e-7, math.pi):
        R = se3.axis_angle_to_matrix([0.3, -0.2, 0.9], angle)
        assert float(se3.rotation_angle(R)) == pytest.approx(angle, abs=1e-12 + 1e-9 * angle)
    R0 = _rz(0.2)
    R1 = _rz(0.2) @ _rx(0.7)
    assert float(se3.rotation_distance(R0, R1)) == pytest.approx(0.7, abs=1e-12)
    assert float(se3.rotation_distance(R1, R0)) == pytest.approx(0.7, abs=1e-12)
    axis0, angle0 = se3.matrix_to_axis_angle(np.eye(3))
    assert float(angle0) == 0.0 and np.linalg.norm(axis0) == pytest.approx(1.0)
    with pytest.raises(GeometryError, match="axis"):
        se3.axis_angle_to_matrix([0.0, 0.0, 0.0], 1.0)


# --------------------------------------------------------------------------------------------------------- euler


def test_euler_convention_is_extrinsic_xyz() -> None:
    a, b, c = 0.3, -0.5, 1.1
    np.testing.assert_allclose(se3.euler_xyz_to_matrix([a, b, c]), _rz(c) @ _ry(b) @ _rx(a), atol=1e-15)
    np.testing.assert_allclose(se3.euler_xyz_to_matrix([a, 0, 0]), _rx(a), atol=1e-15)
    np.testing.assert_allclose(se3.euler_xyz_to_matrix([0, b, 0]), _ry(b), atol=1e-15)
    np.testing.assert_allclose(se3.euler_xyz_to_matrix([0, 0, c]), _rz(c), atol=1e-15)
    # Known value from scipy: Rotation.from_euler("xyz", [90, 0, 90], degrees=True).as_quat() = [.5, .5, .5, .5]
    R = se3.euler_xyz_to_matrix(np.radians([90.0, 0.0, 90.0]))
    np.testing.assert_allclose(se3.matrix_to_quat_xyzw(R), [0.5, 0.5, 0.5, 0.5], atol=1e-12)


@SETTINGS
@given(
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
    st.floats(-math.pi / 2 + 1e-2, math.pi / 2 - 1e-2),
    st.floats(-math.pi + 1e-3, math.pi - 1e-3),
)
def test_euler_round_trip(a: float, b: float, c: float) -> None:
    ang = np.array([a, b, c])
    R = se3.euler_xyz_to_matrix(ang)
    np.testing.assert_allclose(se3.matrix_to_euler_xyz(R), ang, atol=1e-9)


def test_euler_gimbal_lock_and_batch() -> None:
    for b in (math.pi / 2, -math.pi / 2):
        R = se3.euler_xyz_to_matrix([0.4, b, -0.9])
        ang = se3.matrix_to_euler_xyz(R)
        assert ang[0] == 0.0 and ang[1] == pytest.approx(b)
        np.testing.assert_allclose(se3.euler_xyz_to_matrix(ang), R, atol=1e-9)
    rng = np.random.default_rng(5)
    Rs = se3.random_rotation(rng, 50)
    np.testing.assert_allclose(se3.euler_xyz_to_matrix(se3.matrix_to_euler_xyz(Rs)), Rs, atol=1e-12)


# -------------------------------------------------------------------------------------------------------- look_at


@SETTINGS
@given(vec3, vec3)
def test_look_at_points_at_target_with_image_up(eye: np.ndarray, target: np.ndarray) -> None:
    view = target - eye
    up = np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(view)
    if n < 1e-3 or np.linalg.norm(np.cross(view / n, up)) < 1e-3:
        return
    T = se3.look_at(eye, target)
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(T[:3, 3], eye)
    np.testing.assert_allclose(R[:, 2], view / n, atol=1e-12)  # camera z towards the target
    target_cam = se3.transform_points(se3.invert(T), target)
    np.testing.assert_allclose(target_cam[:2], 0.0, atol=1e-9)
    assert target_cam[2] == pytest.approx(n)
    # Image up is -y in OpenCV: a point above the target appears above the image centre (smaller v, y < 0).
    above = se3.transform_points(se3.invert(T), target + 0.1 * up)
    assert above[1] < 0
    assert float(-R[:, 1] @ up) > 0  # -y_cam agrees with up
    assert abs(float(R[:, 0] @ up)) < 1e-12  # x_cam is horizontal


def test_look_at_known_pose_and_errors() -> None:
    T = se3.look_at([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    # Looking along +x with z up: right is -y, down is -z.
    np.testing.assert_allclose(T[:3, :3], np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]), atol=1e-15)
    with pytest.raises(GeometryError, match="eye != target"):
        se3.look_at([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    with pytest.raises(GeometryError, match="parallel to up"):
        se3.look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0])
    Ts = se3.look_at(np.array([[1.0, 0, 1], [0, 1, 1]]), np.zeros(3))
    assert Ts.shape == (2, 4, 4)


def test_random_rotation() -> None:
    rng = np.random.default_rng(7)
    Rs = se3.random_rotation(rng, 1000)
    np.testing.assert_allclose(np.swapaxes(Rs, -1, -2) @ Rs, np.broadcast_to(np.eye(3), Rs.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
    # Uniform on SO(3): the mean rotation matrix is ~0.
    assert np.abs(Rs.mean(axis=0)).max() < 0.1
