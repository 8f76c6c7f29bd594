"""Pinhole camera intrinsics with lens distortion: projection, undistortion, resizing and cropping.

Conventions:

* Cameras are OpenCV: x right, y down, z forward. Depth is z-depth (not range along the ray), metres.
* Pixel centres are at integer coordinates: pixel ``(u, v)`` covers ``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``
  (OpenCV's convention), so a ``W x H`` image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``.
* Distortion coefficients are OpenCV's, in normalised image coordinates:

  - ``plumb_bob`` (ROS name; Brown-Conrady): ``(k1, k2, p1, p2, k3)``
  - ``rational_polynomial``: ``(k1, k2, p1, p2, k3, k4, k5, k6)``
  - ``equidistant`` (OpenCV fisheye, Kannala-Brandt): ``(k1, k2, k3, k4)``

  Because they act on normalised coordinates, resizing or cropping an image changes ``K`` only, never ``D``.

cv2 is imported inside the functions that need it, so importing this module is cheap.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, cast, get_args

import numpy as np

from dynarend_data.errors import CalibrationError, GeometryError

__all__ = [
    "DISTORTION_ALIASES",
    "CameraIntrinsics",
    "DistortionModel",
    "Interpolation",
    "ResizeCrop",
    "max_valid_radius",
    "normalize_distortion_model",
]

DistortionModel = Literal["none", "plumb_bob", "rational_polynomial", "equidistant"]
Interpolation = Literal["linear", "nearest", "area", "cubic"]

#: Accepted spellings (after lower-casing and turning spaces/dashes into underscores) -> canonical model name.
DISTORTION_ALIASES: dict[str, DistortionModel] = {
    "": "none",
    "none": "none",
    "pinhole": "none",
    "plumb_bob": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "radtan": "plumb_bob",
    "opencv": "plumb_bob",
    "rational_polynomial": "rational_polynomial",
    "full_opencv": "rational_polynomial",
    "equidistant": "equidistant",
    "fisheye": "equidistant",
    "kannala_brandt": "equidistant",
    "opencv_fisheye": "equidistant",
}

_COEFF_NAMES: dict[DistortionModel, tuple[str, ...]] = {
    "none": (),
    "plumb_bob": ("k1", "k2", "p1", "p2", "k3"),
    "rational_polynomial": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "equidistant": ("k1", "k2", "k3", "k4"),
}
# Shortest accepted D per model; shorter-than-full vectors are zero-padded.
_MIN_COEFFS: dict[DistortionModel, int] = {"none": 0, "plumb_bob": 4, "rational_polynomial": 5, "equidistant": 4}

_UNDISTORT_MAX_ITER = 100
_UNDISTORT_EPS = 1e-12
_UNDISTORT_RESIDUAL_PX = 1e-3  # a pixel whose undistortion leaves a larger reprojection error gives NaN


@functools.lru_cache(maxsize=64)
def max_valid_radius(model: DistortionModel, D: tuple[float, ...]) -> float:
    """Return the largest normalised radius ``sqrt(x^2 + y^2)`` up to which the radial distortion is monotonic.

    Beyond it the distortion polynomial folds back (a larger angle maps to a smaller image radius), so a pixel
    has several preimages and a projected point can land inside the image from outside the field of view.
    :meth:`CameraIntrinsics.project` and :meth:`CameraIntrinsics.undistort_points` give NaN past this radius.
    Tangential terms are ignored (they are small for real lenses).

    Args:
        model: canonical distortion model.
        D: its coefficients (as stored in :class:`CameraIntrinsics`).

    Returns:
        The radius, or ``inf`` when the distortion is monotonic everywhere checked (radius 1e3 or 90 degrees).
    """
    if model == "none" or not any(D):
        return math.inf
    if model == "equidistant":
        k1, k2, k3, k4 = D
        theta = np.linspace(0.0, math.pi / 2, 200_001)[:-1]
        t2 = theta * theta
        theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        ok = np.diff(theta_d) > 0
        if np.all(ok):
            return math.inf
        return float(np.tan(theta[int(np.argmin(ok))]))
    k = D + (0.0,) * (8 - len(D))
    # Geometric grid: fine near the centre where real fields of view are, out to radius 1e3.
    r = np.concatenate([[0.0], np.geomspace(1e-4, 1e3, 200_000)])
    r2 = r * r
    num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]))
    den = 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7]))
    rd = r * num / np.where(den > 0, den, 1.0)
    ok = (np.diff(rd) > 0) & (den[1:] > 0) & (num[1:] > 0)
    if np.all(ok):
        return math.inf
    return float(r[int(np.argmin(ok))])


def normalize_distortion_model(name: str) -> DistortionModel:
    """Map a distortion model name as drivers and tools publish it to the canonical name.

    Matching ignores case, surrounding whitespace, and treats spaces and dashes as underscores, so
    ``"Brown Conrady"``, ``"brown-conrady"`` and ``"plumb_bob"`` all give ``"plumb_bob"``.

    Args:
        name: the published model name (e.g. a ROS ``CameraInfo.distortion_model``).

    Returns:
        One of ``"none"``, ``"plumb_bob"``, ``"rational_polynomial"``, ``"equidistant"``.

    Raises:
        CalibrationError: for an unknown name; the message lists the accepted names.
    """
    if not isinstance(name, str):
        raise CalibrationError(f"distortion_model: expected a string, found {type(name).__name__} {name!r}")
    key = re.sub(r"[\s\-_]+", "_", name.strip().lower())
    if key in DISTORTION_ALIASES:
        return DISTORTION_ALIASES[key]
    accepted = ", ".join(repr(a) for a in DISTORTION_ALIASES if a)
    raise CalibrationError(
        f"distortion_model: expected one of {accepted} (or empty for none; case, spaces and dashes ignored), "
        f"found {name!r}"
    )


def _as_int(value: Any, field: str) -> int:
    """Return ``value`` as a positive int; CalibrationError naming ``field`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise CalibrationError(f"CameraIntrinsics.{field}: expected a positive integer, found {value!r}")
    if not math.isfinite(float(value)) or float(value) != int(value) or int(value) <= 0:
        raise CalibrationError(f"CameraIntrinsics.{field}: expected a positive integer, found {value!r}")
    return int(value)


def _as_float(value: Any, field: str, *, positive: bool) -> float:
    """Return ``value`` as a finite float (positive if asked); CalibrationError naming ``field`` otherwise."""
    what = "a finite positive number" if positive else "a finite number"
    try:
        f = float(value)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"CameraIntrinsics.{field}: expected {what}, found {value!r}") from err
    if isinstance(value, bool) or not math.isfinite(f) or (positive and f <= 0):
        raise CalibrationError(f"CameraIntrinsics.{field}: expected {what}, found {value!r}")
    return f


def _normalize_D(model: DistortionModel, D: Any) -> tuple[float, ...]:
    """Validate and pad/trim the coefficient vector for ``model``; CalibrationError naming ``D`` otherwise."""
    try:
        arr = np.asarray(D if D is not None else (), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise CalibrationError(f"CameraIntrinsics.D: expected a sequence of numbers, found {D!r}") from err
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"CameraIntrinsics.D: expected finite coefficients, found {arr.tolist()}")
    names = _COEFF_NAMES[model]
    n_full, n_min, n = len(names), _MIN_COEFFS[model], arr.size
    if model == "none":
        if np.any(arr != 0):
            raise CalibrationError(
                "CameraIntrinsics.D: expected no (or all-zero) coefficients for distortion model 'none', "
                f"found {arr.tolist()}"
            )
        return ()
    if n > n_full and np.all(arr[n_full:] == 0):
        arr = arr[:n_full]  # e.g. plumb_bob published with 8 coefficients whose last three are zero
    elif n < n_min or n > n_full:
        accepted = f"{n_full}" if n_min == n_full else f"{n_min} to {n_full} (zero-padded)"
        hint = " (use 'rational_polynomial' for 8)" if model == "plumb_bob" and n > n_full else ""
        raise CalibrationError(
            f"CameraIntrinsics.D: expected {accepted} coefficients ({', '.join(names)}) for distortion model "
            f"{model!r}{hint}, found {n}: {arr.tolist()}"
        )
    out = np.zeros(n_full)
    out[: arr.size] = arr
    return tuple(float(x) for x in out)


def _cv2_interpolation(interpolation: str, *, for_resize: bool) -> int:
    """Return the cv2 flag for ``interpolation``; nearest is pixel-centre exact when resizing."""
    import cv2

    flags = {
        "linear": cv2.INTER_LINEAR,
        "nearest": cv2.INTER_NEAREST_EXACT if for_resize else cv2.INTER_NEAREST,
        "area": cv2.INTER_AREA if for_resize else cv2.INTER_LINEAR,
        "cubic": cv2.INTER_CUBIC,
    }
    if interpolation not in flags:
        raise GeometryError(
            f"interpolation: expected one of {', '.join(get_args(Interpolation))}, found {interpolation!r}"
        )
    return int(flags[interpolation])


def _check_image(image: Any, width: int, height: int, name: str = "image") -> np.ndarray:
    """Return ``image`` as an array of shape ``(height, width[, C])``; GeometryError otherwise."""
    img = np.asarray(image)
    if img.ndim not in (2, 3) or img.shape[:2] != (height, width):
        raise GeometryError(f"{name}: expected shape ({height}, {width}) or ({height}, {width}, C), found {img.shape}")
    return img


def _per_channel_groups(img: np.ndarray, fn: Any) -> np.ndarray:
    """Apply a cv2 image function to ``img`` in groups of at most 4 channels (cv2's limit for some calls)."""
    is_bool = img.dtype == np.bool_
    work = img.astype(np.uint8) if is_bool else img
    if work.ndim == 2 or work.shape[2] <= 4:
        out = np.asarray(fn(np.ascontiguousarray(work)))
        if work.ndim == 3 and out.ndim == 2:
            out = out[:, :, None]
    else:
        parts = []
        for c in range(0, work.shape[2], 4):
            part = np.asarray(fn(np.ascontiguousarray(work[:, :, c : c + 4])))
            parts.append(part[:, :, None] if part.ndim == 2 else part)
        out = np.concatenate(parts, axis=2)
    return out.astype(np.bool_) if is_bool else out


@dataclass(frozen=True)
class ResizeCrop:
    """A resize to ``(resize_w, resize_h)`` followed by a ``size x size`` crop at ``(x0, y0)``.

    Made by :meth:`CameraIntrinsics.resize_short_edge_center_crop`; :meth:`apply` does the same operations to an
    image, so the image and its intrinsics stay consistent.

    Attributes:
        resize_w: width after resizing, pixels.
        resize_h: height after resizing, pixels.
        x0: left column of the crop in the resized image.
        y0: top row of the crop in the resized image.
        size: side of the square crop, pixels.
    """

    resize_w: int
    resize_h: int
    x0: int
    y0: int
    size: int

    def apply(self, image: np.ndarray, interpolation: Interpolation = "area") -> np.ndarray:
        """Resize then crop an image as the matching intrinsics were.

        Args:
            image: ``(H, W)`` or ``(H, W, C)`` array of any dtype cv2 resizes (bool masks are handled).
            interpolation: ``"area"`` (default, good for downscaling colour), ``"linear"``, ``"cubic"``, or
                ``"nearest"`` for depth and masks (cv2's pixel-centre exact nearest, ``INTER_NEAREST_EXACT``).

        Returns:
            ``(size, size[, C])`` array of the input dtype.
        """
        import cv2

        img = np.asarray(image)
        if img.ndim not in (2, 3):
            raise GeometryError(f"image: expected shape (H, W) or (H, W, C), found {img.shape}")
        flag = _cv2_interpolation(interpolation, for_resize=True)
        resized = _per_channel_groups(img, lambda a: cv2.resize(a, (self.resize_w, self.resize_h), interpolation=flag))
        return np.ascontiguousarray(resized[self.y0 : self.y0 + self.size, self.x0 : self.x0 + self.size])


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics (no skew) of a ``width x height`` image with an optional distortion model.

    Construction validates every field and normalises ``distortion_model`` (aliases accepted, see
    :func:`normalize_distortion_model`) and ``D`` (zero-padded to the model's full length; ``()`` for ``"none"``).

    Attributes:
        width: image width, pixels.
        height: image height, pixels.
        fx: focal length along x, pixels.
        fy: focal length along y, pixels.
        cx: principal point x, pixels (pixel centres at integers).
        cy: principal point y, pixels.
        distortion_model: ``"none"``, ``"plumb_bob"``, ``"rational_polynomial"`` or ``"equidistant"``.
        D: distortion coefficients in OpenCV order (see the module docstring).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: DistortionModel = "none"
    D: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "width", _as_int(self.width, "width"))
        object.__setattr__(self, "height", _as_int(self.height, "height"))
        object.__setattr__(self, "fx", _as_float(self.fx, "fx", positive=True))
        object.__setattr__(self, "fy", _as_float(self.fy, "fy", positive=True))
        object.__setattr__(self, "cx", _as_float(self.cx, "cx", positive=False))
        object.__setattr__(self, "cy", _as_float(self.cy, "cy", positive=False))
        model = normalize_distortion_model(self.distortion_model)
        object.__setattr__(self, "distortion_model", model)
        object.__setattr__(self, "D", _normalize_D(model, self.D))

    # ------------------------------------------------------------------------------------------- construction

    @classmethod
    def from_K(
        cls,
        K: Any,
        width: int,
        height: int,
        distortion_model: str = "none",
        D: Any = (),
    ) -> CameraIntrinsics:
        """Build intrinsics from a ``(3, 3)`` camera matrix.

        Args:
            K: ``(3, 3)`` upper-triangular matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
            width: image width, pixels.
            height: image height, pixels.
            distortion_model: model name or alias.
            D: distortion coefficients.

        Returns:
            The intrinsics.

        Raises:
            CalibrationError: when ``K`` has the wrong shape, is not upper triangular with ``K[2, 2] = 1``, has
                skew, or any field is invalid.
        """
        try:
            M = np.asarray(K, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise CalibrationError(f"K: expected a (3, 3) numeric matrix, found {K!r}") from err
        if M.shape == (9,):
            M = M.reshape(3, 3)
        if M.shape != (3, 3):
            raise CalibrationError(f"K: expected shape (3, 3), found {M.shape}")
        if not np.all(np.isfinite(M)):
            raise CalibrationError(f"K: expected finite entries, found {M.tolist()}")
        lower = (M[1, 0], M[2, 0], M[2, 1])
        if any(abs(x) > 1e-12 for x in lower) or abs(M[2, 2] - 1.0) > 1e-9:
            raise CalibrationError(
                "K: expected an upper-triangular camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                f"found {M.tolist()}"
            )
        if abs(M[0, 1]) > 1e-9 * max(abs(M[0, 0]), 1.0):
            raise CalibrationError(
                f"K: expected zero skew K[0, 1], found {M[0, 1]!r} (skewed cameras are not supported)"
            )
        return cls(
            width=width,
            height=height,
            fx=float(M[0, 0]),
            fy=float(M[1, 1]),
            cx=float(M[0, 2]),
            cy=float(M[1, 2]),
            distortion_model=cast(DistortionModel, distortion_model),
            D=tuple(np.asarray(D, dtype=np.float64).reshape(-1).tolist()) if D is not None else (),
        )

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CameraIntrinsics:
        """Build intrinsics from the mapping written by :meth:`to_dict`.

        Args:
            data: mapping with keys ``width``, ``height``, ``K`` (3x3 nested list) and optionally
                ``distortion_model`` (default ``"none"``) and ``D`` (default empty).

        Returns:
            The intrinsics.

        Raises:
            CalibrationError: on a missing key or an invalid value.
        """
        if not isinstance(data, Mapping):
            raise CalibrationError(f"camera intrinsics: expected a mapping, found {type(data).__name__}")
        missing = [k for k in ("width", "height", "K") if k not in data]
        if missing:
            raise CalibrationError(
                f"camera intrinsics: expected keys width, height, K, found {sorted(data)} (missing {missing})"
            )
        return cls.from_K(
            data["K"],
            data["width"],
            data["height"],
            distortion_model=data.get("distortion_model") or "none",
            D=() if data.get("D") is None else data["D"],
        )

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dict: ``width``, ``height``, ``K`` (nested list), ``distortion_model``, ``D``."""
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "distortion_model": self.distortion_model,
            "D": list(self.D),
        }

    # ----------------------------------------------------------------------------------------------- accessors

    @property
    def K(self) -> np.ndarray:
        """The ``(3, 3) float64`` camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (a new array)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def is_distorted(self) -> bool:
        """Whether the model is not ``"none"`` and some coefficient is non-zero."""
        return self.distortion_model != "none" and any(c != 0.0 for c in self.D)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels, the order cv2 expects for ``dsize``."""
        return (self.width, self.height)

    def without_distortion(self) -> CameraIntrinsics:
        """Return the same ``K`` and size with distortion model ``"none"`` (what :meth:`undistort_image` gives)."""
        return CameraIntrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    # --------------------------------------------------------------------------------------------- distortion

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply the distortion model to normalised coordinates (OpenCV's formulas)."""
        if not self.is_distorted:
            return x, y
        if self.distortion_model == "equidistant":
            k1, k2, k3, k4 = self.D
            r = np.hypot(x, y)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
            big = r > 1e-8
            cdist = np.where(big, theta_d / np.where(big, r, 1.0), 1.0)
            return x * cdist, y * cdist
        D = self.D + (0.0,) * (8 - len(self.D))
        k1, k2, p1, p2, k3, k4, k5, k6 = D
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xy2 = 2.0 * x * y
        xd = x * radial + p1 * xy2 + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + p2 * xy2
        return xd, yd

    def _refine_undistorted(self, init: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Polish undistorted normalised points with Newton steps; return them and the residual in pixels."""
        p = init.copy()
        bad = ~np.all(np.isfinite(p), axis=-1) | np.any(np.abs(p) > 1e4, axis=-1)
        p[bad] = target[bad]
        scale = np.array([self.fx, self.fy])

        def residual(q: np.ndarray, tgt: np.ndarray) -> np.ndarray:
            xd, yd = self._distort(q[:, 0], q[:, 1])
            return np.asarray((np.stack([xd, yd], axis=-1) - tgt) * scale)

        f = residual(p, target)
        err = np.linalg.norm(f, axis=-1)
        h = 1e-7
        for _ in range(8):
            active = np.flatnonzero(err > 1e-10)
            if active.size == 0:
                break
            pa = p[active]
            cols = []
            for j in range(2):
                step = np.zeros(2)
                step[j] = h
                ta = target[active]
                cols.append((residual(pa + step, ta) - residual(pa - step, ta)) / (2 * h))
            a, c = cols[0][:, 0], cols[0][:, 1]  # d(res_x)/dx, d(res_y)/dx
            b, d = cols[1][:, 0], cols[1][:, 1]  # d(res_x)/dy, d(res_y)/dy
            det = a * d - b * c
            ok = np.abs(det) > 1e-300
            safe = np.where(ok, det, 1.0)
            fa = f[active]
            dx = (d * fa[:, 0] - b * fa[:, 1]) / safe
            dy = (-c * fa[:, 0] + a * fa[:, 1]) / safe
            cand = pa - np.stack([dx, dy], axis=-1)
            fc = residual(cand, target[active])
            ec = np.linalg.norm(fc, axis=-1)
            better = ok & np.isfinite(ec) & (ec < err[active])
            if not np.any(better):
                break
            idx = active[better]
            p[idx] = cand[better]
            f[idx] = fc[better]
            err[idx] = ec[better]
        return p, err

    # -------------------------------------------------------------------------------------------- projection

    def project(self, points_cam: Any) -> np.ndarray:
        """Project camera-frame points to pixel coordinates, distortion applied.

        Matches ``cv2.projectPoints`` (plumb_bob, rational_polynomial) and ``cv2.fisheye.projectPoints``
        (equidistant) with zero rvec/tvec, except that points past :func:`max_valid_radius` (where the distortion
        polynomial folds back and OpenCV returns a meaningless pixel) give NaN.

        Args:
            points_cam: ``(N, 3)`` (or ``(..., 3)``) points in the camera frame, metres.

        Returns:
            ``(N, 2) float64`` pixel coordinates ``(u, v)``; NaN for points with ``z <= 0``, non-finite input, or
            outside the distortion model's valid radius.
        """
        p = np.asarray(points_cam, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 3:
            raise GeometryError(f"points_cam: expected shape (N, 3), found {p.shape}")
        z = p[..., 2]
        valid = np.isfinite(p).all(axis=-1) & (z > 0)
        r_max = max_valid_radius(self.distortion_model, self.D)
        if math.isfinite(r_max):
            with np.errstate(divide="ignore", invalid="ignore"):
                valid &= np.hypot(p[..., 0], p[..., 1]) <= r_max * np.where(valid, z, 0.0)
        zs = np.where(valid, z, 1.0)
        x = np.where(valid, p[..., 0], 0.0) / zs
        y = np.where(valid, p[..., 1], 0.0) / zs
        xd, yd = self._distort(x, y)
        uv = np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=-1)
        uv[~valid] = np.nan
        return uv

    def undistort_points(self, pixels: Any) -> np.ndarray:
        """Remove distortion from pixel coordinates, giving normalised image coordinates ``(x/z, y/z)``.

        Uses OpenCV's iterative undistortion (``cv2.undistortPoints`` with criteria, or
        ``cv2.fisheye.undistortPoints`` for equidistant) with tight termination criteria, then polishes the result
        with Newton steps on this class's own distortion formulas, so that ``project`` inverts it to ~1e-9 px.
        Pixels the model cannot invert (far outside the calibrated field of view, or whose only preimages lie
        past :func:`max_valid_radius`) give NaN.

        Args:
            pixels: ``(N, 2)`` (or ``(..., 2)``) pixel coordinates ``(u, v)``.

        Returns:
            ``(N, 2) float64`` normalised coordinates.
        """
        uv = np.asarray(pixels, dtype=np.float64)
        if uv.ndim < 1 or uv.shape[-1] != 2:
            raise GeometryError(f"pixels: expected shape (N, 2), found {uv.shape}")
        shape = uv.shape
        flat = uv.reshape(-1, 2)
        target = np.stack([(flat[:, 0] - self.cx) / self.fx, (flat[:, 1] - self.cy) / self.fy], axis=-1)
        if not self.is_distorted or flat.shape[0] == 0:
            return target.reshape(shape)
        import cv2

        out = np.full_like(target, np.nan)
        finite = np.all(np.isfinite(flat), axis=-1)
        src = np.ascontiguousarray(flat[finite].reshape(-1, 1, 2))
        if src.shape[0] > 0:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, _UNDISTORT_MAX_ITER, _UNDISTORT_EPS)
            K = self.K
            D = np.asarray(self.D, dtype=np.float64)
            if self.distortion_model == "equidistant":
                init = cv2.fisheye.undistortPoints(src, K, D, R=None, P=None, criteria=criteria)
            elif hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
                init = cv2.undistortPointsIter(src, K, D, None, None, criteria)
            else:  # OpenCV >= 5: undistortPoints takes the criteria
                init = cv2.undistortPoints(src, K, D, R=None, P=None, criteria=criteria)
            refined, err = self._refine_undistorted(np.asarray(init, dtype=np.float64).reshape(-1, 2), target[finite])
            r_max = max_valid_radius(self.distortion_model, self.D)
            refined[~(err <= _UNDISTORT_RESIDUAL_PX) | (np.hypot(refined[:, 0], refined[:, 1]) > r_max)] = np.nan
            out[finite] = refined
        return out.reshape(shape)

    def unproject(self, pixels: Any, depth: Any) -> np.ndarray:
        """Back-project pixels with z-depth to camera-frame points (distortion removed).

        Args:
            pixels: ``(N, 2)`` pixel coordinates ``(u, v)``.
            depth: ``(N,)`` z-depth in metres (or a scalar for all pixels); 0 gives the camera centre, callers
                mask missing depth themselves.

        Returns:
            ``(N, 3) float64`` points with ``z == depth``.
        """
        xy = self.undistort_points(pixels)
        d = np.asarray(depth, dtype=np.float64)
        try:
            d = np.broadcast_to(d, xy.shape[:-1])
        except ValueError as err:
            raise GeometryError(f"depth: expected shape {xy.shape[:-1]} (one per pixel), found {d.shape}") from err
        return np.stack([xy[..., 0] * d, xy[..., 1] * d, d], axis=-1)

    def pixel_rays(self) -> np.ndarray:
        """Return the camera-frame ray through every pixel centre, scaled to ``z = 1``, distortion removed.

        ``pixel_rays()[v, u] * depth[v, u]`` is the camera-frame point seen at pixel ``(u, v)`` with z-depth
        ``depth[v, u]``. The result is cached per intrinsics; each call returns a fresh copy.

        Returns:
            ``(H, W, 3) float64``; NaN rays for pixels the distortion model cannot invert.
        """
        return _pixel_rays_cached(self).copy()

    # ---------------------------------------------------------------------------------------- image operations

    def undistort_image(
        self, image: np.ndarray, *, interpolation: Literal["linear", "nearest"] = "linear"
    ) -> tuple[np.ndarray, CameraIntrinsics]:
        """Remap an image to the same ``K`` without distortion.

        Uses ``cv2.initUndistortRectifyMap`` (``cv2.fisheye.initUndistortRectifyMap`` for equidistant) and
        ``cv2.remap``; pixels that map outside the source image are 0.

        Args:
            image: ``(H, W)`` or ``(H, W, C)`` image of this camera (bool masks are handled).
            interpolation: ``"linear"`` for colour, ``"nearest"`` for depth and masks (no mixing of values).

        Returns:
            ``(undistorted image of the same shape and dtype, intrinsics with model "none")``.
        """
        img = _check_image(image, self.width, self.height)
        new = self.without_distortion()
        if not self.is_distorted:
            return img.copy(), new
        import cv2

        if interpolation not in ("linear", "nearest"):
            raise GeometryError(f"interpolation: expected 'linear' or 'nearest', found {interpolation!r}")
        flag = _cv2_interpolation(interpolation, for_resize=False)
        map1, map2 = self.undistort_maps()
        out = _per_channel_groups(
            img,
            lambda a: cv2.remap(a, map1, map2, interpolation=flag, borderMode=cv2.BORDER_CONSTANT, borderValue=0),
        )
        return out, new

    def undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Return the ``cv2.remap`` maps of :meth:`undistort_image`.

        Returns:
            ``(map_x, map_y)``, each ``(H, W) float32``: the distorted-image pixel that each pixel of the
            undistorted image (same ``K``) samples.
        """
        import cv2

        K = self.K
        D = np.asarray(self.D, dtype=np.float64)
        size = (self.width, self.height)
        if not self.is_distorted:
            u, v = np.meshgrid(np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32))
            return u, v
        if self.distortion_model == "equidistant":
            m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, size, cv2.CV_32FC1)
        else:
            m1, m2 = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
        return np.asarray(m1), np.asarray(m2)

    def resized(self, width: int, height: int) -> CameraIntrinsics:
        """Return the intrinsics of this image resized to ``width x height`` (as ``cv2.resize`` does it).

        With ``s = new / old`` per axis: ``fx' = fx * sx``, ``cx' = (cx + 0.5) * sx - 0.5`` (pixel-centre aligned,
        like cv2.resize with linear, area, cubic and nearest-exact interpolation). Distortion coefficients are
        unchanged.

        Args:
            width: new width, pixels.
            height: new height, pixels.

        Returns:
            The resized intrinsics.
        """
        w = _as_int(width, "width")
        h = _as_int(height, "height")
        sx, sy = w / self.width, h / self.height
        return CameraIntrinsics(
            width=w,
            height=h,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            distortion_model=self.distortion_model,
            D=self.D,
        )

    def cropped(self, x0: int, y0: int, width: int, height: int) -> CameraIntrinsics:
        """Return the intrinsics of the crop ``image[y0:y0 + height, x0:x0 + width]``.

        Args:
            x0: left column of the crop.
            y0: top row of the crop.
            width: crop width, pixels.
            height: crop height, pixels.

        Returns:
            Intrinsics with ``cx - x0``, ``cy - y0`` and the crop size.

        Raises:
            GeometryError: when the crop is not inside the image.
        """
        ints = {"x0": x0, "y0": y0, "width": width, "height": height}
        for k, v in ints.items():
            if isinstance(v, bool) or not isinstance(v, int | np.integer):
                raise GeometryError(f"crop {k}: expected an integer, found {v!r}")
        if x0 < 0 or y0 < 0 or width <= 0 or height <= 0 or x0 + width > self.width or y0 + height > self.height:
            raise GeometryError(
                f"crop: expected a non-empty window inside the {self.width}x{self.height} image, found "
                f"x0={x0}, y0={y0}, width={width}, height={height}"
            )
        return CameraIntrinsics(
            width=int(width),
            height=int(height),
            fx=self.fx,
            fy=self.fy,
            cx=self.cx - int(x0),
            cy=self.cy - int(y0),
            distortion_model=self.distortion_model,
            D=self.D,
        )

    def resize_short_edge_center_crop(self, size: int) -> tuple[CameraIntrinsics, ResizeCrop]:
        """Resize so the short edge is ``size``, then take the centred ``size x size`` crop.

        Sizes follow torchvision's ``Resize(size)`` + ``CenterCrop(size)``: the long edge becomes
        ``int(size * long / short)`` and the crop offset is ``int(round((resized - size) / 2))``. The intrinsics
        use the actual per-axis scale of that resize (``resize_w / width``, ``resize_h / height``), which is
        what the image undergoes. 1280x720 -> 455x256 -> crop at x0 = 100 -> 256x256.

        Args:
            size: short edge after resizing and side of the square crop, pixels.

        Returns:
            ``(intrinsics of the result, ResizeCrop to apply to images)``.
        """
        s = _as_int(size, "size")
        short, long_ = min(self.width, self.height), max(self.width, self.height)
        new_long = int(s * long_ / short)
        resize_w, resize_h = (s, new_long) if self.width <= self.height else (new_long, s)
        x0 = round((resize_w - s) / 2.0)
        y0 = round((resize_h - s) / 2.0)
        op = ResizeCrop(resize_w=resize_w, resize_h=resize_h, x0=x0, y0=y0, size=s)
        return self.resized(resize_w, resize_h).cropped(x0, y0, s, s), op


@functools.lru_cache(maxsize=4)
def _pixel_rays_cached(cam: CameraIntrinsics) -> np.ndarray:
    """Compute (and cache, read-only) the ``(H, W, 3)`` z=1 rays of every pixel centre."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    xy = cam.undistort_points(np.stack([u, v], axis=-1).reshape(-1, 2)).reshape(cam.height, cam.width, 2)
    rays = np.concatenate([xy, np.ones((cam.height, cam.width, 1))], axis=-1)
    rays.setflags(write=False)
    return rays
