from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from dynarend_data.augment.stage import AugmentConfig
from dynarend_data.errors import GeometryError
from dynarend_data.formats.augment import AugmentTrajectory
from dynarend_data.formats.common import CameraCalibration
from dynarend_data.geometry import se3
from dynarend_data.geometry.orbit import (
    ELEVATION_LIMIT_DEG,
    OrbitTrajectory,
    choose_base_camera,
    orbit_center,
    perturbed_trajectory,
    robust_centroid,
)
from dynarend_data.synthetic.episode import WORKSPACE_TARGET, _fixed_pose

CENTER = np.array([0.1, 0.05, 0.76])
Z = np.array([0.0, 0.0, 1.0])


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors along the last axis, radians (atan2 form: accurate near 0)."""
    a, b = np.broadcast_arrays(a, b)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def _az_el(v: np.ndarray) -> tuple[float, float]:
    return math.degrees(math.atan2(v[1], v[0])), math.degrees(math.asin(v[2] / np.linalg.norm(v)))


def _traj(T: np.ndarray, seed: int = 0, max_angle: float = 30.0, frames: int = 25, center=CENTER) -> OrbitTrajectory:
    return perturbed_trajectory(T, center, rng=np.random.default_rng(seed), max_angle_deg=max_angle, frames=frames)


@pytest.fixture(params=["front", "left_shoulder", "right_shoulder"])
def base_pose(request: pytest.FixtureRequest) -> np.ndarray:
    """A synthetic fixed camera: level, looking at the workspace target (not at CENTER)."""
    return _fixed_pose(request.param)


def test_pose0_is_base_and_constant_radius(base_pose: np.ndarray) -> None:
    for seed in range(5):
        tr = _traj(base_pose, seed)
        assert tr.poses.shape == (25, 4, 4) and tr.poses.dtype == np.float64
        assert np.array_equal(tr.poses[0], base_pose)  # bit for bit
        r = np.linalg.norm(tr.poses[:, :3, 3] - CENTER, axis=1)
        assert tr.radius_m == pytest.approx(float(np.linalg.norm(base_pose[:3, 3] - CENTER)), abs=1e-12)
        np.testing.assert_allclose(r, tr.radius_m, rtol=0, atol=1e-9)
        se3.as_transform(tr.poses, tol=1e-9)  # all rigid
        np.testing.assert_allclose(
            tr.poses[:, :3, :3].transpose(0, 2, 1) @ tr.poses[:, :3, :3], np.eye(3)[None].repeat(25, 0), atol=1e-12
        )


def test_view_angle_to_center_is_the_base_cameras(base_pose: np.ndarray) -> None:
    base_angle = float(_angle(base_pose[:3, 2], CENTER - base_pose[:3, 3]))
    assert base_angle > math.radians(1.0)  # the synthetic cameras look at the workspace target, not at CENTER
    for seed in range(5):
        tr = _traj(base_pose, seed)
        angles = _angle(tr.poses[:, :3, 2], CENTER - tr.poses[:, :3, 3])
        assert np.all(angles <= base_angle + 1e-9)
        np.testing.assert_allclose(angles, base_angle, atol=1e-9)


def test_looks_exactly_at_center_when_the_base_does() -> None:
    base = se3.look_at(np.array([0.9, -0.3, 1.3]), CENTER)
    tr = _traj(base, 3)
    angles = _angle(tr.poses[:, :3, 2], CENTER - tr.poses[:, :3, 3])
    assert np.all(angles < 1e-9)
    np.testing.assert_allclose(tr.poses[1:], se3.look_at(tr.poses[1:, :3, 3], CENTER), atol=1e-12)


@pytest.mark.parametrize("looks_at_center", [True, False])
def test_image_up_stays_level(looks_at_center: bool) -> None:
    eye = np.array([0.95, 0.2, 1.35])
    base = se3.look_at(eye, CENTER if looks_at_center else WORKSPACE_TARGET)
    assert abs(base[:3, 0] @ Z) < 1e-12  # the base is level
    for seed in range(10):
        tr = _traj(base, seed)
        x_dot_z = tr.poses[:, :3, 0] @ Z
        assert np.all(np.abs(x_dot_z) < 1e-9)
        assert np.all(tr.poses[:, :3, 1] @ Z < 0)  # image up (-y) towards world +z: not upside down


def test_roll_of_a_rolled_base_is_kept() -> None:
    level = se3.look_at(np.array([0.95, 0.2, 1.35]), CENTER)
    roll = math.radians(12.0)
    base = level.copy()
    base[:3, :3] = level[:3, :3] @ se3.axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), roll)
    tr = _traj(base, 1)
    for T in tr.poses:
        lev = se3.look_at(T[:3, 3], T[:3, 3] + T[:3, 2])[:3, :3]
        R_roll = lev.T @ T[:3, :3]
        assert math.atan2(R_roll[1, 0], R_roll[0, 0]) == pytest.approx(roll, abs=1e-9)


def test_final_offset_within_max_angle_and_recorded() -> None:
    base = _fixed_pose("front")
    az0, el0 = _az_el(base[:3, 3] - CENTER)
    seen_large = False
    for seed in range(40):
        for max_angle in (5.0, 30.0, 60.0):
            tr = _traj(base, seed, max_angle)
            az1, el1 = _az_el(tr.poses[-1, :3, 3] - CENTER)
            d_az = (az1 - az0 + 180.0) % 360.0 - 180.0
            assert abs(tr.offset_azimuth_deg) <= max_angle
            assert abs(tr.offset_elevation_deg) <= max_angle
            assert d_az == pytest.approx(tr.offset_azimuth_deg, abs=1e-7)
            assert el1 - el0 == pytest.approx(tr.offset_elevation_deg, abs=1e-7)
            assert abs(el1) <= ELEVATION_LIMIT_DEG + 1e-9
            seen_large |= max_angle == 30.0 and abs(tr.offset_azimuth_deg) > 20.0
    assert seen_large  # offsets are spread over the range, not all tiny


def test_elevation_is_clamped_away_from_the_pole() -> None:
    for el0 in (70.0, 85.0, -85.0):
        eye = CENTER + np.array([math.cos(math.radians(el0)), 0.0, math.sin(math.radians(el0))])
        base = se3.look_at(eye, CENTER)
        moved_away = False
        for seed in range(20):
            tr = _traj(base, seed, 60.0)
            _, el = _az_el(tr.poses[-1, :3, 3] - CENTER)
            assert abs(el) <= max(ELEVATION_LIMIT_DEG, abs(el0)) + 1e-9  # never further poleward than both
            assert abs(tr.offset_elevation_deg) <= 60.0
            assert np.all(np.isfinite(tr.poses))
            moved_away |= abs(el) < abs(el0) - 1.0
        assert moved_away


def test_poses_evenly_spaced_on_the_great_circle(base_pose: np.ndarray) -> None:
    tr = _traj(base_pose, 7)
    p = tr.poses[:, :3, 3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    np.testing.assert_allclose(steps, steps.mean(), rtol=1e-9)
    d = (p - CENTER) / tr.radius_m
    step_angles = _angle(d[:-1], d[1:])
    np.testing.assert_allclose(step_angles, step_angles.mean(), rtol=1e-7)
    # One plane through the centre holds every position (a great circle, the slerp of the offset rotation).
    normal = np.cross(d[0], d[-1])
    normal /= np.linalg.norm(normal)
    assert np.all(np.abs(d @ normal) < 1e-9)


def test_seeded_determinism(base_pose: np.ndarray) -> None:
    a = _traj(base_pose, 11)
    b = _traj(base_pose, 11)
    c = _traj(base_pose, 12)
    assert np.array_equal(a.poses, b.poses)
    assert (a.offset_azimuth_deg, a.offset_elevation_deg) == (b.offset_azimuth_deg, b.offset_elevation_deg)
    assert not np.allclose(a.poses[-1], c.poses[-1])
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    names = ["front", "left_shoulder", "wrist"]
    assert [choose_base_camera(names, rng1) for _ in range(10)] == [choose_base_camera(names, rng2) for _ in range(10)]


def test_two_frames_and_unpacking() -> None:
    poses, az, el, radius = _traj(_fixed_pose("front"), 2, frames=2)
    assert poses.shape == (2, 4, 4)
    assert isinstance(az, float) and isinstance(el, float) and radius > 0


def test_camera_behind_or_at_the_center_is_refused() -> None:
    base = se3.look_at(np.array([1.0, 0.0, 1.2]), CENTER)
    behind = base.copy()
    behind[:3, :3] = base[:3, :3] @ se3.axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.pi)  # looks away
    with pytest.raises(GeometryError, match="not in front"):
        _traj(behind, 0)
    sideways = base.copy()
    sideways[:3, :3] = base[:3, :3] @ se3.axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), math.pi / 2)  # 90 deg
    with pytest.raises(GeometryError, match="not in front"):
        _traj(sideways, 0)
    at_center = base.copy()
    at_center[:3, 3] = CENTER
    with pytest.raises(GeometryError, match="at the orbit centre"):
        _traj(at_center, 0)


@pytest.mark.parametrize("bad", [0.0, -5.0, 90.0, 95.0, float("nan"), float("inf")])
def test_max_angle_outside_0_90_is_refused(bad: float) -> None:
    with pytest.raises(GeometryError, match="max_angle_deg"):
        _traj(_fixed_pose("front"), 0, bad)
    with pytest.raises(ValidationError):
        AugmentConfig(max_angle_deg=bad)


def test_bad_inputs_are_refused() -> None:
    base = _fixed_pose("front")
    with pytest.raises(GeometryError, match="frames"):
        _traj(base, 0, frames=1)
    with pytest.raises(GeometryError, match="base camera pose"):
        _traj(np.eye(3), 0)
    skew = base.copy()
    skew[0, 0] += 0.5
    with pytest.raises(GeometryError, match="base camera pose"):
        _traj(skew, 0)
    with pytest.raises(GeometryError, match="orbit centre"):
        _traj(base, 0, center=np.array([np.nan, 0.0, 0.0]))


def test_config_defaults_and_strictness() -> None:
    cfg = AugmentConfig()  # the orbit settings live in the augment stage's config (the one that uses them)
    assert (cfg.frames, cfg.max_angle_deg, cfg.center, cfg.base_camera) == (25, 30.0, "cloud", "random")
    with pytest.raises(ValidationError):
        AugmentConfig(frame=25)  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        AugmentConfig(center="table")  # type: ignore[arg-type]
    with pytest.raises(ValidationError):
        AugmentConfig(frames=1)
    with pytest.raises(ValidationError):
        cfg.frames = 3  # type: ignore[misc]


def test_choose_base_camera() -> None:
    rng = np.random.default_rng(0)
    names = ("front", "left_shoulder")
    assert choose_base_camera(names, rng, "left_shoulder") == "left_shoulder"
    picks = {choose_base_camera(names, rng) for _ in range(50)}
    assert picks == set(names)
    with pytest.raises(GeometryError, match="front, left_shoulder"):
        choose_base_camera(names, rng, "overhead")
    with pytest.raises(GeometryError, match="at least one"):
        choose_base_camera([], rng)


def test_orbit_center_modes() -> None:
    bounds = [[-0.3, -0.5, 0.6], [0.7, 0.5, 1.6]]
    np.testing.assert_allclose(orbit_center("workspace", bounds=bounds), [0.2, 0.0, 1.1])
    np.testing.assert_allclose(orbit_center("workspace", bounds=np.array(bounds).T), [0.2, 0.0, 1.1])
    rng = np.random.default_rng(0)
    pts = rng.normal([0.1, 0.2, 0.8], 0.01, (1001, 3))
    pts[:50] = [100.0, 100.0, 100.0]  # stray points barely move the median
    pts[50] = np.nan
    c = orbit_center("cloud", points=pts)
    np.testing.assert_allclose(c, [0.1, 0.2, 0.8], atol=5e-3)
    np.testing.assert_allclose(c, robust_centroid(pts))
    with pytest.raises(GeometryError, match="empty"):
        robust_centroid(np.full((3, 3), np.nan))
    with pytest.raises(GeometryError, match="bounds"):
        orbit_center("workspace")
    with pytest.raises(GeometryError, match="min <= max"):
        orbit_center("workspace", bounds=[[1, 0, 0], [0, 1, 1]])
    with pytest.raises(GeometryError, match="points"):
        orbit_center("cloud")
    with pytest.raises(GeometryError, match="expected 'workspace' or 'cloud'"):
        orbit_center("table", points=pts)  # type: ignore[arg-type]


def test_result_fits_the_poses_manifest() -> None:
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import make_intrinsics

    K = make_intrinsics(SynthConfig())
    tr = _traj(_fixed_pose("front"), 4)
    manifest = AugmentTrajectory(
        episode="synth_0000",
        keyframe=3,
        trajectory=0,
        seed=4,
        base_camera="front",
        orbit_center=tuple(CENTER.tolist()),
        radius_m=tr.radius_m,
        offset_azimuth_deg=tr.offset_azimuth_deg,
        offset_elevation_deg=tr.offset_elevation_deg,
        calibration=CameraCalibration(width=K.width, height=K.height, K=K.K.tolist()),
        poses=tr.poses.tolist(),
    )
    back = AugmentTrajectory.from_dict(manifest.model_dump(mode="json"))
    assert np.array_equal(np.array(back.poses), tr.poses)


_coord = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    eye=st.tuples(_coord, _coord, st.floats(0.9, 2.5)).map(np.array),
    aim=st.tuples(*[st.floats(-0.15, 0.15)] * 3).map(np.array),
    seed=st.integers(0, 10_000),
    max_angle=st.floats(1.0, 89.0),
)
def test_invariants_hold_for_any_level_base(eye: np.ndarray, aim: np.ndarray, seed: int, max_angle: float) -> None:
    if np.linalg.norm(eye - CENTER) < 0.2 or np.linalg.norm((eye - CENTER)[:2]) < 0.05:
        return  # too close to the centre, or straight above it
    base = se3.look_at(eye, CENTER + aim)
    tr = _traj(base, seed, max_angle)
    assert np.array_equal(tr.poses[0], base)
    np.testing.assert_allclose(np.linalg.norm(tr.poses[:, :3, 3] - CENTER, axis=1), tr.radius_m, atol=1e-9)
    base_angle = float(_angle(base[:3, 2], CENTER - base[:3, 3]))
    np.testing.assert_allclose(_angle(tr.poses[:, :3, 2], CENTER - tr.poses[:, :3, 3]), base_angle, atol=1e-8)
    assert np.all(np.abs(tr.poses[:, :3, 0] @ Z) < 1e-9)
    assert abs(tr.offset_azimuth_deg) <= max_angle and abs(tr.offset_elevation_deg) <= max_angle
