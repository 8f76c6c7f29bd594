from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynarend_data.errors import CalibrationError, GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics, ResizeCrop, max_valid_radius, normalize_distortion_model

W, H = 640, 480
PLUMB_BOB = (-0.28, 0.07, 1e-3, -5e-4, 0.0)
RATIONAL = (-0.28, 0.07, 1e-3, -5e-4, 0.01, 0.05, -0.01, 0.002)
EQUIDISTANT = (0.1, -0.02, 0.003, -0.0005)

CAMERAS = {
    "none": CameraIntrinsics(W, H, 600.0, 605.0, 319.5, 241.2),
    "plumb_bob": CameraIntrinsics(W, H, 600.0, 605.0, 319.5, 241.2, "plumb_bob", PLUMB_BOB),
    "rational_polynomial": CameraIntrinsics(W, H, 600.0, 605.0, 322.0, 238.5, "rational_polynomial", RATIONAL),
    "equidistant": CameraIntrinsics(W, H, 280.0, 282.0, 319.5, 239.5, "equidistant", EQUIDISTANT),
}
DISTORTED = ["plumb_bob", "rational_polynomial", "equidistant"]


def _pixel_grid(cam: CameraIntrinsics, nx: int = 41, ny: int = 31) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(-0.5, cam.width - 0.5, nx), np.linspace(-0.5, cam.height - 0.5, ny))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


def _gaussian(shape: tuple[int, int], u0: float, v0: float, sigma: float) -> np.ndarray:
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float64)
    return np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img: np.ndarray) -> np.ndarray:
    v, u = np.mgrid[0 : img.shape[0], 0 : img.shape[1]].astype(np.float64)
    w = img.astype(np.float64)
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


# ------------------------------------------------------------------------------------------ projection round trip


@pytest.mark.parametrize("model", list(CAMERAS))
def test_project_unproject_round_trip_over_image(model: str) -> None:
    cam = CAMERAS[model]
    uv = _pixel_grid(cam)
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 5.0, len(uv))
    pts = cam.unproject(uv, depth)
    assert pts.shape == (len(uv), 3) and pts.dtype == np.float64
    assert np.all(np.isfinite(pts))
    np.testing.assert_array_equal(pts[:, 2], depth)
    err = np.abs(cam.project(pts) - uv).max()
    assert err < 1e-6, f"{model}: max reprojection error {err} px"


@pytest.mark.parametrize("model", DISTORTED)
def test_unproject_project_round_trip_hypothesis(model: str) -> None:
    cam = CAMERAS[model]
    lim = 1.4 if model == "equidistant" else 0.6

    @settings(max_examples=60, deadline=None)
    @given(st.floats(-lim, lim), st.floats(-lim, lim), st.floats(0.1, 10.0))
    def check(x: float, y: float, z: float) -> None:
        p = np.array([[x * z, y * z, z]])
        uv = cam.project(p)
        np.testing.assert_allclose(cam.unproject(uv, [z]), p, rtol=0, atol=1e-9 * z)

    check()


@pytest.mark.parametrize("model", DISTORTED)
def test_project_matches_opencv(model: str) -> None:
    cam = CAMERAS[model]
    rng = np.random.default_rng(1)
    lim = 1.4 if model == "equidistant" else 0.7
    z = rng.uniform(0.2, 4.0, 500)
    pts = np.stack([rng.uniform(-lim, lim, 500) * z, rng.uniform(-lim, lim, 500) * z, z], axis=-1)
    obj = np.ascontiguousarray(pts.reshape(-1, 1, 3))  # cv2.fisheye.projectPoints misreads strided arrays
    D = np.array(cam.D)
    if model == "equidistant":
        ref, _ = cv2.fisheye.projectPoints(obj, np.zeros((3, 1)), np.zeros((3, 1)), cam.K, D)
    else:
        ref, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), cam.K, D)
    np.testing.assert_allclose(cam.project(pts), ref.reshape(-1, 2), rtol=0, atol=1e-9)


def test_project_pinhole_formula_and_invalid_points() -> None:
    cam = CAMERAS["none"]
    pts = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 0.0], [1.0, 1.0, -1.0], [np.nan, 0.0, 1.0]])
    uv = cam.project(pts)
    np.testing.assert_allclose(uv[0], [600.0 * 0.05 + 319.5, 605.0 * -0.1 + 241.2])
    assert np.all(np.isnan(uv[1:]))
    assert np.all(np.isnan(CAMERAS["plumb_bob"].project(pts[1:])))
    np.testing.assert_allclose(cam.undistort_points(uv[:1]), [[0.05, -0.1]])
    with pytest.raises(GeometryError, match=r"points_cam: expected shape \(N, 3\)"):
        cam.project(np.zeros((4, 2)))


@pytest.mark.parametrize("model", list(CAMERAS))
def test_pixel_rays_times_depth_equals_unproject(model: str) -> None:
    cam = CAMERAS[model]
    rays = cam.pixel_rays()
    assert rays.shape == (H, W, 3) and rays.dtype == np.float64
    np.testing.assert_array_equal(rays[..., 2], 1.0)
    assert np.all(np.isfinite(rays))
    rays[0, 0] = 0.0  # a copy: the cache is not affected
    rays = cam.pixel_rays()
    rng = np.random.default_rng(2)
    us = rng.integers(0, W, 50)
    vs = rng.integers(0, H, 50)
    d = rng.uniform(0.3, 3.0, 50)
    ref = cam.unproject(np.stack([us, vs], axis=-1).astype(float), d)
    np.testing.assert_allclose(rays[vs, us] * d[:, None], ref, rtol=0, atol=1e-12)
    # Every ray projects back onto its pixel centre.
    back = cam.project(rays.reshape(-1, 3)).reshape(H, W, 2)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    assert np.abs(back - np.stack([u, v], axis=-1)).max() < 1e-6


def test_fold_over_of_the_distortion_polynomial_gives_nan() -> None:
    for model in DISTORTED:
        assert max_valid_radius(model, CAMERAS[model].D) == np.inf
    # r_d = r (1 - 0.6 r^2 + 0.1 r^4) rises to r = 0.8285, falls, then rises again past r = 1.71.
    cam = CameraIntrinsics(W, H, 300.0, 300.0, 319.5, 239.5, "plumb_bob", (-0.6, 0.1, 0.0, 0.0, 0.0))
    r_max = max_valid_radius(cam.distortion_model, cam.D)
    assert r_max == pytest.approx(np.sqrt(1.8 - np.sqrt(1.8**2 - 2.0)), rel=1e-4)
    far = np.array([[1.9 * 0.8, 1.9 * 0.6, 1.0]])  # r = 1.9: OpenCV projects it inside the image, wrongly
    ref, _ = cv2.projectPoints(far, np.zeros(3), np.zeros(3), cam.K, np.array(cam.D))
    assert 0 <= ref[0, 0, 0] < W and 0 <= ref[0, 0, 1] < H
    assert np.all(np.isnan(cam.project(far)))
    # That pixel's physical preimage is the one on the first (monotonic) branch, not the far point.
    xy = cam.undistort_points(ref.reshape(1, 2))[0]
    assert np.hypot(*xy) < r_max
    np.testing.assert_allclose(cam.project(np.array([[xy[0], xy[1], 1.0]])), ref.reshape(1, 2), atol=1e-6)
    near = np.array([[0.5 * 0.8, 0.5 * 0.6, 1.0]])
    np.testing.assert_allclose(cam.unproject(cam.project(near), [1.0]), near, atol=1e-9)
    rays = cam.pixel_rays()
    assert np.isnan(rays[0, 0, 0]) and np.all(np.isfinite(rays[200:280, 280:360]))


# ------------------------------------------------------------------------------------------- resize and crop


@pytest.mark.parametrize("model", ["none", "plumb_bob", "equidistant"])
def test_resized_projection_follows_pixel_centres(model: str) -> None:
    cam = CAMERAS[model]
    small = cam.resized(200, 150)
    assert small.D == cam.D and small.distortion_model == cam.distortion_model
    pts = cam.unproject(_pixel_grid(cam, 9, 7), 1.5)
    sx, sy = 200 / W, 150 / H
    expected = (cam.project(pts) + 0.5) * np.array([sx, sy]) - 0.5
    np.testing.assert_allclose(small.project(pts), expected, rtol=0, atol=1e-9)


@pytest.mark.parametrize("interp", [cv2.INTER_AREA, cv2.INTER_LINEAR])
def test_cv2_resize_of_a_blob_lands_where_the_resized_intrinsics_say(interp: int) -> None:
    cam = CameraIntrinsics(160, 120, 150.0, 150.0, 79.5, 59.5)
    p = cam.unproject(np.array([[57.3, 41.7]]), 1.0)
    img = _gaussian((120, 160), 57.3, 41.7, sigma=3.0)
    for w, h in [(100, 75), (64, 48), (240, 180)]:
        resized = cv2.resize(img, (w, h), interpolation=interp)
        got = _centroid(resized)
        want = cam.resized(w, h).project(p)[0]
        assert np.abs(got - want).max() < 0.03, (w, h, got, want)


def test_nearest_resize_agrees_with_intrinsics_within_half_a_pixel() -> None:
    cam = CameraIntrinsics(1280, 720, 600.0, 600.0, 639.5, 359.5)
    intr, op = cam.resize_short_edge_center_crop(256)
    cols = np.broadcast_to(np.arange(1280, dtype=np.float32), (720, 1280))
    out = op.apply(cols, "nearest")
    assert out.shape == (256, 256)
    # Source column that each output column should sample, from the two intrinsics.
    src_u = (np.arange(256) - intr.cx) / intr.fx * cam.fx + cam.cx
    assert np.abs(out[0] - src_u).max() <= 0.5 + 1e-6


def test_crop_shifts_by_offset_and_rejects_outside() -> None:
    cam = CAMERAS["plumb_bob"]
    crop = cam.cropped(100, 50, 300, 200)
    assert (crop.width, crop.height) == (300, 200)
    assert (crop.cx, crop.cy) == (cam.cx - 100, cam.cy - 50)
    pts = cam.unproject(_pixel_grid(cam, 5, 5), 2.0)
    np.testing.assert_allclose(crop.project(pts), cam.project(pts) - [100, 50], atol=1e-12)
    img = _gaussian((H, W), 210.4, 130.6, 2.0)
    got = _centroid(img[50:250, 100:400])
    p = cam.unproject(np.array([[210.4, 130.6]]), 1.0)
    np.testing.assert_allclose(got, crop.project(p)[0], atol=1e-3)
    for args in [(-1, 0, 10, 10), (0, 0, 641, 10), (600, 0, 50, 10), (0, 470, 10, 11), (0, 0, 0, 10)]:
        with pytest.raises(GeometryError, match="inside the 640x480 image"):
            cam.cropped(*args)


def test_resize_short_edge_center_crop_1280x720_to_256() -> None:
    cam = CameraIntrinsics(1280, 720, 605.2, 604.8, 641.3, 362.7, "rational_polynomial", RATIONAL)
    intr, op = cam.resize_short_edge_center_crop(256)
    assert op == ResizeCrop(resize_w=455, resize_h=256, x0=100, y0=0, size=256)
    sx, sy = 455 / 1280, 256 / 720
    expected_K = np.array(
        [
            [605.2 * sx, 0.0, (641.3 + 0.5) * sx - 0.5 - 100],
            [0.0, 604.8 * sy, (362.7 + 0.5) * sy - 0.5 - 0],
            [0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(intr.K, expected_K, rtol=0, atol=1e-12)
    assert (intr.width, intr.height, intr.D) == (256, 256, cam.D)
    # The x scale is the real 455/1280, within 0.03% of the nominal 256/720.
    assert intr.fx == pytest.approx(605.2 * 256 / 720, rel=3e-4)
    # A blob in the 1280x720 image lands where the new intrinsics project it.
    u0, v0 = 700.3, 402.6
    p = cam.unproject(np.array([[u0, v0]]), 1.0)
    img = _gaussian((720, 1280), u0, v0, sigma=9.0)
    out = op.apply(img, "area")
    assert out.shape == (256, 256)
    np.testing.assert_allclose(_centroid(out), intr.project(p)[0], atol=0.03)
    rgb = np.zeros((720, 1280, 3), np.uint8)
    assert op.apply(rgb, "linear").shape == (256, 256, 3)
    mask = np.ones((720, 1280), bool)
    m = op.apply(mask, "nearest")
    assert m.dtype == np.bool_ and m.all()
    # Portrait images: the width is the short edge.
    portrait, op_p = cam.resized(720, 1280).resize_short_edge_center_crop(256)
    assert op_p == ResizeCrop(resize_w=256, resize_h=455, x0=0, y0=100, size=256)
    assert (portrait.width, portrait.height) == (256, 256)


# -------------------------------------------------------------------------------------------- undistort image


@pytest.mark.parametrize("model", DISTORTED)
def test_undistort_image_moves_a_point_to_its_undistorted_projection(model: str) -> None:
    cam = CAMERAS[model]
    pinhole = cam.without_distortion()
    p = np.array([[0.9, 0.55, 2.0]]) if model != "equidistant" else np.array([[1.6, 1.0, 2.0]])
    uv_dist = cam.project(p)[0]
    uv_ideal = pinhole.project(p)[0]
    assert np.linalg.norm(uv_dist - uv_ideal) > 5.0  # the distortion matters here
    # Render the distorted image exactly: each pixel sees the blob at its ideal (undistorted) coordinates.
    rays = cam.pixel_rays()
    ideal_u = pinhole.fx * rays[..., 0] + pinhole.cx
    ideal_v = pinhole.fy * rays[..., 1] + pinhole.cy
    sigma = 3.0
    img = np.exp(-((ideal_u - uv_ideal[0]) ** 2 + (ideal_v - uv_ideal[1]) ** 2) / (2 * sigma**2)).astype(np.float32)
    assert np.linalg.norm(np.unravel_index(np.argmax(img), img.shape)[::-1] - uv_dist) < 1.5
    out, new = cam.undistort_image(img)
    assert new == pinhole and new.distortion_model == "none" and not new.is_distorted
    assert out.shape == img.shape and out.dtype == img.dtype
    np.testing.assert_allclose(_centroid(out), uv_ideal, atol=0.5)
    assert np.linalg.norm(_centroid(out) - uv_ideal) < 0.05
    # Depth with nearest: no new values appear.
    depth = (1000 + (np.arange(H * W) % 7)).astype(np.uint16).reshape(H, W)
    dout, _ = cam.undistort_image(depth, interpolation="nearest")
    assert dout.dtype == np.uint16
    assert set(np.unique(dout)) <= set(np.unique(depth)) | {0}


def test_undistort_image_without_distortion_is_a_copy() -> None:
    cam = CameraIntrinsics(W, H, 600.0, 600.0, 320.0, 240.0, "plumb_bob", (0.0, 0.0, 0.0, 0.0, 0.0))
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out, new = cam.undistort_image(img)
    np.testing.assert_array_equal(out, img)
    assert out is not img and new.distortion_model == "none"
    with pytest.raises(GeometryError, match=r"image: expected shape \(480, 640\)"):
        cam.undistort_image(np.zeros((10, 10)))


# ----------------------------------------------------------------------------------------- names, validation


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("", "none"),
        ("Pinhole", "none"),
        ("none", "none"),
        ("plumb_bob", "plumb_bob"),
        ("Brown Conrady", "plumb_bob"),
        ("brown-conrady", "plumb_bob"),
        ("RADTAN", "plumb_bob"),
        ("opencv", "plumb_bob"),
        ("rational_polynomial", "rational_polynomial"),
        ("Full OpenCV", "rational_polynomial"),
        ("equidistant", "equidistant"),
        ("fisheye", "equidistant"),
        ("Kannala-Brandt", "equidistant"),
        (" opencv_fisheye ", "equidistant"),
    ],
)
def test_distortion_model_aliases(name: str, expected: str) -> None:
    assert normalize_distortion_model(name) == expected


def test_unknown_distortion_model() -> None:
    with pytest.raises(CalibrationError) as exc:
        normalize_distortion_model("Inverse Brown Conrady")
    msg = str(exc.value)
    assert "'Inverse Brown Conrady'" in msg
    for accepted in ("plumb_bob", "brown_conrady", "rational_polynomial", "equidistant", "fisheye", "pinhole"):
        assert accepted in msg
    with pytest.raises(CalibrationError, match="'ftheta'"):
        CameraIntrinsics(W, H, 600.0, 600.0, 320.0, 240.0, "ftheta", (0.1,))  # type: ignore[arg-type]


def test_alias_normalised_in_constructor_and_D_padding() -> None:
    cam = CameraIntrinsics(W, H, 600, 600, 320, 240, "Brown Conrady", [0.1, -0.01, 0.0, 0.0])  # type: ignore[arg-type]
    assert cam.distortion_model == "plumb_bob"
    assert cam.D == (0.1, -0.01, 0.0, 0.0, 0.0) and isinstance(cam.D, tuple)
    assert isinstance(cam.fx, float) and cam.is_distorted
    r = CameraIntrinsics(W, H, 600, 600, 320, 240, "rational_polynomial", (0.1, 0.2, 0.0, 0.0, 0.3))
    assert r.D == (0.1, 0.2, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0)
    pb8 = CameraIntrinsics(W, H, 600, 600, 320, 240, "plumb_bob", (0.1, 0.2, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0))
    assert len(pb8.D) == 5
    n = CameraIntrinsics(W, H, 600, 600, 320, 240, "none", (0.0,) * 5)
    assert n.D == () and not n.is_distorted
    z = CameraIntrinsics(W, H, 600, 600, 320, 240, "plumb_bob", (0.0,) * 5)
    assert not z.is_distorted


@pytest.mark.parametrize(
    ("model", "D"),
    [
        ("plumb_bob", (0.1, 0.2, 0.3)),
        ("plumb_bob", (0.1, 0.2, 0.0, 0.0, 0.3, 0.4)),
        ("rational_polynomial", (0.1, 0.2, 0.3, 0.4)),
        ("equidistant", (0.1, 0.2, 0.3)),
        ("equidistant", (0.1, 0.2, 0.3, 0.4, 0.5)),
        ("none", (0.1,)),
        ("plumb_bob", (0.1, np.nan, 0.0, 0.0, 0.0)),
    ],
)
def test_bad_D_raises_naming_D(model: str, D: tuple[float, ...]) -> None:
    with pytest.raises(CalibrationError, match=r"CameraIntrinsics\.D: expected") as exc:
        CameraIntrinsics(W, H, 600, 600, 320, 240, model, D)  # type: ignore[arg-type]
    assert "found" in str(exc.value)


@pytest.mark.parametrize(
    ("field", "value"),
    [("width", 0), ("height", -3), ("width", 10.5), ("fx", 0.0), ("fy", -1.0), ("fx", np.inf), ("cx", np.nan)],
)
def test_bad_fields_raise_naming_the_field(field: str, value: float) -> None:
    kwargs = {"width": W, "height": H, "fx": 600.0, "fy": 600.0, "cx": 320.0, "cy": 240.0, field: value}
    with pytest.raises(CalibrationError, match=rf"CameraIntrinsics\.{field}: expected .* found"):
        CameraIntrinsics(**kwargs)  # type: ignore[arg-type]


def test_from_K_to_dict_round_trip_and_rejections() -> None:
    cam = CAMERAS["rational_polynomial"]
    d = cam.to_dict()
    assert set(d) == {"width", "height", "K", "distortion_model", "D"}
    back = CameraIntrinsics.from_dict(json.loads(json.dumps(d)))
    assert back == cam
    assert CameraIntrinsics.from_K(cam.K, W, H, "rational_polynomial", np.array(RATIONAL)) == cam
    assert CameraIntrinsics.from_dict({"width": 4, "height": 3, "K": np.eye(3).tolist()}).distortion_model == "none"
    skew = cam.K
    skew[0, 1] = 0.5
    with pytest.raises(CalibrationError, match="skew"):
        CameraIntrinsics.from_K(skew, W, H)
    lower = cam.K
    lower[2, 0] = 1e-3
    with pytest.raises(CalibrationError, match="upper-triangular"):
        CameraIntrinsics.from_K(lower, W, H)
    with pytest.raises(CalibrationError, match=r"K: expected shape \(3, 3\)"):
        CameraIntrinsics.from_K(np.eye(4), W, H)
    with pytest.raises(CalibrationError, match="missing"):
        CameraIntrinsics.from_dict({"width": 4, "K": np.eye(3).tolist()})
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.fx = 1.0  # type: ignore[misc]
