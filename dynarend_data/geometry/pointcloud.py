"""Fused point clouds: back-project RGB-D views into the base frame, crop, drop flying pixels, voxel-downsample.

The pipeline of :func:`fuse_views`, per view then for the fused cloud:

1. Valid depth: finite, > 0 (0 = no measurement, NaN is treated the same), optionally <= ``max_depth``, a ray that
   the distortion model can invert, and not a depth-edge "flying pixel" (:func:`flying_pixel_mask`, GEN3C's window
   test ``(max - min) / mean > 0.05``).
2. Back-projection through :meth:`CameraIntrinsics.pixel_rays` (z = 1 rays, distortion removed), so a pixel with
   z-depth ``d`` becomes ``T_base_cam @ (ray * d)``; colours come from the registered RGB image.
3. Crop to the :class:`Workspace` (inclusive bounds; PerAct/RVT RLBench bounds by default).
4. Voxel downsampling that averages points and colours per voxel exactly as open3d's
   ``PointCloud.voxel_down_sample`` groups them: voxel index ``floor((p - (min(p) - voxel / 2)) / voxel)`` in float64
   over the cropped cloud (same voxels, same averages), output sorted by voxel index (open3d's order is a hash
   map's, i.e. arbitrary).
5. Optional statistical outlier removal (open3d) and a seeded random cap on the number of points.

Speed: on a CPU the numpy/OpenCV path is used: whole-image ``cv2.multiply`` / ``cv2.transform`` / ``cv2.inRange``
(SIMD, multi-threaded) and one row gather per view, then voxel keys in float64, a dense voxel lookup table (a sort
only for grids above 2**25 cells) and ``np.bincount`` sums (the three colour channels packed into one). It runs
about 2.3-2.8x faster than open3d's ``create_from_rgbd_image`` + ``crop`` + ``voxel_down_sample`` on 4 views of
640x480 (``benchmarks/bench_fusion.py``). torch on 2 CPU threads measured 3-10x slower than numpy for these
scatter/gather steps, so torch serves ``device="cuda"`` (or ``backend="torch"`` explicitly). open3d, cv2 and torch
are imported inside the functions that use them.

Conventions: ``T_base_cam`` maps camera (OpenCV) coordinates into the base frame; depth is z-depth in metres;
points are ``(N, 3) float32`` metres in the base frame, colours ``(N, 3) uint8`` RGB.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from pydantic import ConfigDict, model_validator

from dynarend_data.errors import DynarendError, GeometryError
from dynarend_data.formats.base import Frozen
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.se3 import as_transform

if TYPE_CHECKING:
    import torch

__all__ = [
    "DEFAULT_WORKSPACE",
    "FrameSource",
    "PointCloud",
    "View",
    "Workspace",
    "backproject",
    "flying_pixel_mask",
    "fuse_episode_frame",
    "fuse_views",
    "valid_depth_mask",
    "voxel_downsample",
]

Backend = Literal["auto", "numpy", "torch"]

_DENSE_VOXEL_LIMIT = 1 << 25  # largest voxel-grid size (cells) that the dense lookup table handles
_EXACT_FLOAT_INT = 1 << 53  # integers below this are exact in float64


# ------------------------------------------------------------------------------------------------------ workspace


class Workspace(Frozen):
    """Axis-aligned workspace bounds in the base frame, metres (inclusive).

    The default is the PerAct/RVT RLBench scene bounds x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6]; the synthetic
    generator uses the same base frame.

    Attributes:
        x_min: lower x bound.
        x_max: upper x bound.
        y_min: lower y bound.
        y_max: upper y bound.
        z_min: lower z bound.
        z_max: upper z bound.
    """

    model_config = ConfigDict(allow_inf_nan=False)  # over Frozen's frozen + extra="forbid"

    x_min: float = -0.3
    x_max: float = 0.7
    y_min: float = -0.5
    y_max: float = 0.5
    z_min: float = 0.6
    z_max: float = 1.6

    @model_validator(mode="after")
    def _check(self) -> Workspace:
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min"), getattr(self, f"{axis}_max")
            if not lo < hi:
                raise ValueError(f"{axis}_min must be less than {axis}_max, found {axis}_min={lo}, {axis}_max={hi}")
        return self

    @classmethod
    def from_bounds(cls, lower: Sequence[float], upper: Sequence[float]) -> Workspace:
        """Build a workspace from ``(3,)`` lower and upper corners ``(x, y, z)``."""
        lo, hi = [float(v) for v in lower], [float(v) for v in upper]
        if len(lo) != 3 or len(hi) != 3:
            raise ValueError(f"lower and upper must have 3 values each, found {len(lo)} and {len(hi)}")
        return cls(x_min=lo[0], x_max=hi[0], y_min=lo[1], y_max=hi[1], z_min=lo[2], z_max=hi[2])

    @property
    def lower(self) -> np.ndarray:
        """``(3,) float64`` lower corner."""
        return np.array([self.x_min, self.y_min, self.z_min])

    @property
    def upper(self) -> np.ndarray:
        """``(3,) float64`` upper corner."""
        return np.array([self.x_max, self.y_max, self.z_max])

    @property
    def center(self) -> np.ndarray:
        """``(3,) float64`` centre of the box."""
        return (self.lower + self.upper) / 2.0

    @property
    def size(self) -> np.ndarray:
        """``(3,) float64`` edge lengths."""
        return self.upper - self.lower

    def contains(self, points: Any) -> np.ndarray:
        """Test which points lie inside the bounds (inclusive; NaN is outside).

        Args:
            points: ``(N, 3)`` points in the base frame (any float dtype; compared exactly, without rounding).

        Returns:
            ``(N,) bool``.
        """
        p = np.asarray(points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise GeometryError(f"points: expected shape (N, 3), found {p.shape}")
        out = np.ones(p.shape[0], dtype=bool)
        for k, (lo, hi) in enumerate(zip(self.lower, self.upper)):
            col = p[:, k]
            out &= (col >= lo) & (col <= hi)
        return out

    def describe(self) -> str:
        """Return the bounds as text, e.g. ``x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6] m``."""
        return (
            f"x [{self.x_min:g}, {self.x_max:g}], y [{self.y_min:g}, {self.y_max:g}], "
            f"z [{self.z_min:g}, {self.z_max:g}] m"
        )

    def float32_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """Return float32-representable bounds that select the same float32 points as :meth:`contains`.

        For a float32 ``p``: ``p >= lower`` exactly when ``p >= lo32`` (the smallest float32 not below ``lower``),
        and likewise for the upper bound; so a float32 comparison (e.g. ``cv2.inRange``) crops exactly.

        Returns:
            ``((x, y, z) lower, (x, y, z) upper)`` as Python floats.
        """
        lo32, hi32 = [], []
        for lo, hi in zip(self.lower, self.upper):
            a = np.float32(lo)
            if float(a) < lo:
                a = np.nextafter(a, np.float32(np.inf))
            b = np.float32(hi)
            if float(b) > hi:
                b = np.nextafter(b, np.float32(-np.inf))
            lo32.append(float(a))
            hi32.append(float(b))
        return (lo32[0], lo32[1], lo32[2]), (hi32[0], hi32[1], hi32[2])


DEFAULT_WORKSPACE = Workspace()


# ---------------------------------------------------------------------------------------------------- point cloud


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A coloured point cloud in the base frame.

    Construction checks shapes and converts dtypes (points and normals to float32, integer colours in [0, 255]
    to uint8).

    Attributes:
        points: ``(N, 3) float32`` positions, metres.
        colors: ``(N, 3) uint8`` RGB.
        normals: ``(N, 3) float32`` unit normals, or None.
    """

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.floating):
            raise GeometryError(f"PointCloud.points: expected (N, 3) float, found {pts.shape} {pts.dtype}")
        n = pts.shape[0]
        cols = np.asarray(self.colors)
        if cols.shape != (n, 3):
            raise GeometryError(f"PointCloud.colors: expected shape ({n}, 3), found {cols.shape}")
        if cols.dtype != np.uint8:
            if not np.issubdtype(cols.dtype, np.integer) or (n and (cols.min() < 0 or cols.max() > 255)):
                raise GeometryError(f"PointCloud.colors: expected uint8 RGB (0..255), found {cols.dtype}")
            cols = cols.astype(np.uint8)
        object.__setattr__(self, "points", np.ascontiguousarray(pts, dtype=np.float32))
        object.__setattr__(self, "colors", np.ascontiguousarray(cols))
        if self.normals is not None:
            nrm = np.asarray(self.normals)
            if nrm.shape != (n, 3) or not np.issubdtype(nrm.dtype, np.floating):
                raise GeometryError(f"PointCloud.normals: expected ({n}, 3) float, found {nrm.shape} {nrm.dtype}")
            object.__setattr__(self, "normals", np.ascontiguousarray(nrm, dtype=np.float32))

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __repr__(self) -> str:
        return f"PointCloud({len(self)} points{', with normals' if self.normals is not None else ''})"

    def select(self, index: Any) -> PointCloud:
        """Return the points picked by an index array or a boolean mask (normals follow)."""
        idx = np.asarray(index)
        return PointCloud(self.points[idx], self.colors[idx], None if self.normals is None else self.normals[idx])

    def to_open3d(self) -> Any:
        """Return the cloud as a legacy ``open3d.geometry.PointCloud`` (float64 points, colours in [0, 1])."""
        import open3d as o3d

        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points.astype(np.float64)))
        pcd.colors = o3d.utility.Vector3dVector(self.colors.astype(np.float64) / 255.0)
        if self.normals is not None:
            pcd.normals = o3d.utility.Vector3dVector(self.normals.astype(np.float64))
        return pcd

    def save_ply(self, path: str | Path) -> Path:
        """Write the cloud as a binary PLY (float32 x/y/z, uchar RGB, float32 normals), atomically.

        The file is written under a temporary name beside ``path`` and renamed, so a reader never sees a partial
        file; an existing file is replaced. Both ``open3d.io.read_point_cloud`` and :meth:`load_ply` read it back
        exactly.

        Args:
            path: target ``.ply`` path; its folder is created when missing.

        Returns:
            ``path`` as a Path.

        Raises:
            GeometryError: when the name does not end in ``.ply`` or open3d fails to write.
        """
        import open3d as o3d

        from dynarend_data.io import atomic_output

        path = Path(path)
        if path.suffix.lower() != ".ply":
            raise GeometryError(f"{path}: expected a .ply file name")
        if len(self) == 0:
            raise GeometryError(f"{path}: cannot write an empty point cloud (open3d refuses PLY files without points)")
        pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor.from_numpy(self.points))
        pcd.point.colors = o3d.core.Tensor.from_numpy(self.colors)
        if self.normals is not None:
            pcd.point.normals = o3d.core.Tensor.from_numpy(self.normals)
        with atomic_output(path, overwrite=True) as tmp:
            if not o3d.t.io.write_point_cloud(tmp, pcd, write_ascii=False, compressed=False):
                raise GeometryError(f"{path}: open3d failed to write the point cloud ({len(self)} points)")
        return path

    @classmethod
    def load_ply(cls, path: str | Path) -> PointCloud:
        """Read a PLY point cloud (as :meth:`save_ply` writes it, or any PLY with x/y/z vertices).

        Float colours in [0, 1] are rounded to uint8; a file without colours gets black (0, 0, 0).

        Args:
            path: the ``.ply`` file.

        Returns:
            The cloud (positions converted to float32).

        Raises:
            GeometryError: when the file is missing, not a PLY file, or has no vertex positions.
        """
        import open3d as o3d

        path = Path(path)
        if not path.is_file():
            raise GeometryError(f"{path}: no such PLY file")
        with path.open("rb") as fh:
            if fh.read(3) != b"ply":
                raise GeometryError(f"{path}: not a PLY file (expected the magic 'ply' at its start)")
        pcd = o3d.t.io.read_point_cloud(path)
        if "positions" not in pcd.point:
            raise GeometryError(f"{path}: PLY file has no vertex positions (x, y, z)")
        pts = pcd.point.positions.numpy().astype(np.float32)
        if "colors" in pcd.point:
            c = pcd.point.colors.numpy()
            if np.issubdtype(c.dtype, np.floating):
                c = np.rint(np.clip(c, 0.0, 1.0) * 255.0)
            cols = c.astype(np.uint8)
        else:
            cols = np.zeros((pts.shape[0], 3), np.uint8)
        nrm = pcd.point.normals.numpy() if "normals" in pcd.point else None
        return cls(pts, cols, nrm)


# ------------------------------------------------------------------------------------------------------ the views


@dataclass(frozen=True, eq=False)
class View:
    """One registered RGB-D view with its calibration.

    Attributes:
        depth_m: ``(H, W)`` float z-depth in metres; 0 or NaN = no measurement.
        rgb: ``(H, W, 3) uint8`` RGB registered to the depth (same pixels, same intrinsics).
        intrinsics: the camera's intrinsics (``width x height`` must be ``W x H``).
        T_base_cam: ``(4, 4)`` camera pose in the base frame.
        name: camera name used in error messages (default ``view <index>``).
    """

    depth_m: np.ndarray
    rgb: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray
    name: str = ""


ViewLike = View | tuple[Any, Any, CameraIntrinsics, Any]


class FrameSource(Protocol):
    """What :func:`fuse_episode_frame` reads (``dynarend_data.dataset.episodes.EpisodeReader`` provides it)."""

    @property
    def cameras(self) -> Sequence[str]:
        """Camera names."""
        ...

    def intrinsics(self, cam: str) -> CameraIntrinsics:
        """Intrinsics of camera ``cam``."""
        ...

    def T_base_cam(self, cam: str, i: int) -> np.ndarray:
        """``(4, 4)`` pose of ``cam`` at frame ``i``."""
        ...

    def rgb(self, cam: str, i: int) -> np.ndarray:
        """``(H, W, 3) uint8`` colour of ``cam`` at frame ``i``."""
        ...

    def depth_m(self, cam: str, i: int) -> np.ndarray:
        """``(H, W) float32`` depth of ``cam`` at frame ``i`` (KeyError when the camera has no depth)."""
        ...


@dataclass(frozen=True)
class _Rays:
    """Cached rays of one camera: interleaved float32 (zeros where invalid), flat float64, validity."""

    xyz32: np.ndarray  # (H, W, 3) float32, z = 1
    xyz64: np.ndarray  # (H * W, 3) float64
    ok: np.ndarray | None  # (H, W) bool, None when every ray is finite


@functools.lru_cache(maxsize=16)
def _rays(intrinsics: CameraIntrinsics) -> _Rays:
    rays = intrinsics.pixel_rays()
    finite = np.isfinite(rays).all(axis=-1)
    ok = None if finite.all() else finite
    r64 = np.where(finite[..., None], rays, 0.0)
    xyz32 = np.ascontiguousarray(r64, dtype=np.float32)
    xyz64 = np.ascontiguousarray(r64.reshape(-1, 3))
    for a in (xyz32, xyz64):
        a.setflags(write=False)
    if ok is not None:
        ok.setflags(write=False)
    return _Rays(xyz32, xyz64, ok)


@dataclass(frozen=True)
class _Prepared:
    depth: np.ndarray  # (H, W) float32, C-contiguous
    rgb: np.ndarray  # (H, W, 3) uint8
    intrinsics: CameraIntrinsics
    T: np.ndarray  # (4, 4) float64
    name: str


def _prepare(view: ViewLike, index: int) -> _Prepared:
    """Check one view's arrays against its intrinsics; GeometryError naming the view otherwise."""
    if isinstance(view, View):
        depth_in, rgb_in, intr, T_in, name = view.depth_m, view.rgb, view.intrinsics, view.T_base_cam, view.name
    else:
        try:
            depth_in, rgb_in, intr, T_in = view
        except (TypeError, ValueError) as err:
            raise GeometryError(
                f"view {index}: expected a View or a (depth_m, rgb, intrinsics, T_base_cam) tuple, found "
                f"{type(view).__name__}"
            ) from err
        name = ""
    name = name or f"view {index}"
    if not isinstance(intr, CameraIntrinsics):
        raise GeometryError(f"{name}: intrinsics: expected CameraIntrinsics, found {type(intr).__name__}")
    depth = np.asarray(depth_in)
    shape = (intr.height, intr.width)
    if depth.size == 0:
        raise GeometryError(f"{name}: depth is empty (shape {depth.shape}), expected shape {shape}")
    if depth.shape != shape:
        raise GeometryError(f"{name}: depth: expected shape {shape} (the intrinsics' size), found {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise GeometryError(
            f"{name}: depth: expected float metres, found {depth.dtype} (convert stored units with depth_scale)"
        )
    rgb = np.asarray(rgb_in)
    if rgb.shape != (*shape, 3) or rgb.dtype != np.uint8:
        raise GeometryError(f"{name}: rgb: expected {(*shape, 3)} uint8, found {rgb.shape} {rgb.dtype}")
    try:
        T = as_transform(T_in, name=f"{name}: T_base_cam")
    except DynarendError as err:
        raise GeometryError(str(err)) from err
    return _Prepared(np.ascontiguousarray(depth, dtype=np.float32), rgb, intr, T, name)


# -------------------------------------------------------------------------------------------------- depth masks


def _check_window(window: int, threshold: float) -> None:
    if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1 or window % 2 == 0:
        raise GeometryError(f"flying-pixel window: expected an odd positive integer, found {window!r}")
    if not (isinstance(threshold, int | float) and math.isfinite(threshold) and threshold > 0):
        raise GeometryError(f"flying-pixel threshold: expected a positive number, found {threshold!r}")


def _measured(depth: np.ndarray, max_depth: float | None) -> np.ndarray:
    """``(H, W) bool``: finite depth > 0 (and <= max_depth)."""
    upper = np.inf if max_depth is None else max_depth
    with np.errstate(invalid="ignore"):
        if max_depth is None:
            return (depth > 0) & (depth < upper)
        return (depth > 0) & (depth <= upper)


def _flying(depth32: np.ndarray, valid: np.ndarray, window: int, threshold: float) -> np.ndarray:
    """Flying pixels among ``valid`` ones: window ``max - min > threshold * mean`` over valid neighbours."""
    import cv2

    if window == 1:
        return np.zeros_like(valid)
    d0 = np.where(valid, depth32, np.float32(0.0))
    kernel = np.ones((window, window), np.uint8)
    hi = cv2.dilate(d0, kernel)  # invalid pixels are 0, below any valid depth
    lo = cv2.erode(np.where(valid, depth32, np.float32(np.inf)), kernel)
    ksize = (window, window)
    s = cv2.boxFilter(d0, -1, ksize, normalize=False, borderType=cv2.BORDER_CONSTANT)
    n = cv2.boxFilter(valid.astype(np.float32), -1, ksize, normalize=False, borderType=cv2.BORDER_CONSTANT)
    mean = s / np.maximum(n, np.float32(1.0))
    return valid & ((hi - lo) > np.float32(threshold) * mean)


def flying_pixel_mask(depth: Any, window: int = 3, threshold: float = 0.05) -> np.ndarray:
    """Mark depth-edge "flying pixels" with GEN3C's window test.

    A valid pixel is flying when, over the ``window x window`` neighbourhood, ``(max - min) / mean > threshold``,
    the statistics taken over valid pixels only (invalid = 0, NaN, inf; they never count and are never marked).
    Pixels on a smooth surface pass; the mixed foreground/background values that sensors produce across depth
    discontinuities (and the pixels on both sides of the step) are marked.

    Args:
        depth: ``(H, W)`` z-depth, metres.
        window: odd window side, pixels (1 marks nothing).
        threshold: relative depth range above which a pixel is flying.

    Returns:
        ``(H, W) bool``, True for flying pixels.
    """
    d = np.asarray(depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise GeometryError(f"depth: expected (H, W) float metres, found {d.shape} {d.dtype}")
    _check_window(window, threshold)
    d32 = np.ascontiguousarray(d, dtype=np.float32)
    return _flying(d32, _measured(d32, None), int(window), float(threshold))


def valid_depth_mask(
    depth: Any,
    *,
    drop_flying: bool = True,
    flying_window: int = 3,
    flying_threshold: float = 0.05,
    max_depth: float | None = None,
) -> np.ndarray:
    """Mark the pixels that :func:`backproject` turns into points.

    Args:
        depth: ``(H, W)`` z-depth, metres; 0, NaN and inf are no measurement.
        drop_flying: also drop :func:`flying_pixel_mask` pixels.
        flying_window: window side of the flying-pixel test.
        flying_threshold: threshold of the flying-pixel test.
        max_depth: drop depth beyond this many metres (None: keep all).

    Returns:
        ``(H, W) bool``; points come out in row-major order of its True pixels.
    """
    d = np.asarray(depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
        raise GeometryError(f"depth: expected (H, W) float metres, found {d.shape} {d.dtype}")
    _check_window(flying_window, flying_threshold)
    d32 = np.ascontiguousarray(d, dtype=np.float32)
    valid = _measured(d32, max_depth)
    if drop_flying:
        valid &= ~_flying(d32, valid, int(flying_window), float(flying_threshold))
    return valid


def _view_mask(v: _Prepared, opts: _Options) -> np.ndarray:
    """Valid pixels of a prepared view (rays included); GeometryError when there is none."""
    valid = _measured(v.depth, opts.max_depth)
    rays_ok = _rays(v.intrinsics).ok
    if rays_ok is not None:
        valid &= rays_ok
    n_measured = int(np.count_nonzero(valid))
    if n_measured == 0:
        beyond = f" or beyond max_depth {opts.max_depth:g} m" if opts.max_depth is not None else ""
        raise GeometryError(f"{v.name}: depth has no valid pixel: all {v.depth.size} pixels are 0, NaN or inf{beyond}")
    if opts.drop_flying:
        valid &= ~_flying(v.depth, valid, opts.flying_window, opts.flying_threshold)
        if not valid.any():
            raise GeometryError(
                f"{v.name}: depth has no valid pixel: all {n_measured} measured pixels are flying pixels"
            )
    return valid


@dataclass(frozen=True)
class _Options:
    drop_flying: bool = True
    flying_window: int = 3
    flying_threshold: float = 0.05
    max_depth: float | None = None


def _options(drop_flying: bool, flying_window: int, flying_threshold: float, max_depth: float | None) -> _Options:
    _check_window(flying_window, flying_threshold)
    if max_depth is not None and not (isinstance(max_depth, int | float) and max_depth > 0):
        raise GeometryError(f"max_depth: expected a positive number of metres or None, found {max_depth!r}")
    return _Options(
        bool(drop_flying), int(flying_window), float(flying_threshold), None if max_depth is None else float(max_depth)
    )


# ------------------------------------------------------------------------------------------------ back-projection


def _points_image32(v: _Prepared) -> np.ndarray:
    """``(H, W, 3) float32`` base-frame point of every pixel (garbage where the depth is invalid)."""
    import cv2

    d = v.depth  # NaN/inf give NaN points; callers select valid pixels only
    p_cam = cv2.multiply(_rays(v.intrinsics).xyz32, cv2.merge([d, d, d]))
    return np.asarray(cv2.transform(p_cam, v.T[:3, :4]))


def backproject(
    depth_m: Any,
    rgb: Any,
    intrinsics: CameraIntrinsics,
    T_base_cam: Any = None,
    *,
    drop_flying: bool = True,
    flying_window: int = 3,
    flying_threshold: float = 0.05,
    max_depth: float | None = None,
    dtype: type[np.float32] | type[np.float64] = np.float32,
    name: str = "view",
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one RGB-D view into the base frame (no cropping).

    Each valid pixel ``(u, v)`` (see :func:`valid_depth_mask`) becomes ``T_base_cam @ (ray(u, v) * depth)`` with
    the z = 1 ray of :meth:`CameraIntrinsics.pixel_rays`, so distortion is respected and the camera-frame z of a
    point equals the stored depth exactly.

    Args:
        depth_m: ``(H, W)`` float z-depth in metres; 0 or NaN = no measurement.
        rgb: ``(H, W, 3) uint8`` registered colour.
        intrinsics: the camera's intrinsics (``W x H``).
        T_base_cam: ``(4, 4)`` camera pose in the base frame; None gives camera-frame points.
        drop_flying: drop depth-edge flying pixels first.
        flying_window: window side of the flying-pixel test.
        flying_threshold: threshold of the flying-pixel test.
        max_depth: ignore depth beyond this many metres.
        dtype: ``np.float32`` (fast, OpenCV) or ``np.float64`` (full precision) for the computation and result.
        name: what to call the view in error messages.

    Returns:
        ``(points (N, 3) dtype, colors (N, 3) uint8)`` in row-major order of the valid pixels.

    Raises:
        GeometryError: on empty depth, mismatched shapes, a non-rigid pose, or when no pixel is valid.
    """
    if dtype not in (np.float32, np.float64):
        raise GeometryError(f"dtype: expected np.float32 or np.float64, found {dtype!r}")
    v = _prepare(View(depth_m, rgb, intrinsics, np.eye(4) if T_base_cam is None else T_base_cam, name), 0)
    opts = _options(drop_flying, flying_window, flying_threshold, max_depth)
    sel = np.flatnonzero(_view_mask(v, opts))
    colors = np.take(v.rgb.reshape(-1, 3), sel, axis=0)
    if dtype == np.float32:
        return np.take(_points_image32(v).reshape(-1, 3), sel, axis=0), colors
    depth64 = np.asarray(depth_m, dtype=np.float64).reshape(-1)[sel]  # the given depth, not its float32 copy
    p_cam = _rays(v.intrinsics).xyz64[sel] * depth64[:, None]
    return p_cam @ v.T[:3, :3].T + v.T[:3, 3], colors


# ---------------------------------------------------------------------------------------------- voxel averaging


def _voxel_groups(points: np.ndarray, voxel_size: float) -> tuple[np.ndarray, int, list[np.ndarray]]:
    """Group ``(N, 3)`` points into open3d's voxels.

    Returns:
        ``(inverse (N,) intp index into the voxels sorted by (x, y, z) cell, voxel count, the three coordinate
        columns as contiguous float64)``.
    """
    coords = [points[:, k].astype(np.float64) for k in range(3)]
    # open3d: voxel_min_bound = GetMinBound() - voxel_size * 0.5; cell = floor((p - voxel_min_bound) / voxel_size)
    origin = [float(c.min()) - voxel_size * 0.5 for c in coords]
    # floor((p - o) / s) is monotonic in p, so the largest cell is that of the largest coordinate
    dims = [math.floor((float(c.max()) - o) / voxel_size) + 1 for c, o in zip(coords, origin)]
    n_cells = dims[0] * dims[1] * dims[2]
    n = points.shape[0]
    if n_cells >= _EXACT_FLOAT_INT:  # absurdly fine voxels: group the integer cells directly
        ijk = np.stack([np.floor((c - o) / voxel_size).astype(np.int64) for c, o in zip(coords, origin)], axis=1)
        uniq, inv = np.unique(ijk, axis=0, return_inverse=True)
        return inv.reshape(-1).astype(np.intp), int(uniq.shape[0]), coords
    key_f = np.empty(n, dtype=np.float64)
    tmp = np.empty(n, dtype=np.float64)
    strides = (dims[1] * dims[2], dims[2], 1)
    for k in range(3):
        out = key_f if k == 0 else tmp
        np.subtract(coords[k], origin[k], out=out)
        out /= voxel_size
        np.floor(out, out=out)
        if strides[k] != 1:
            out *= strides[k]  # exact: integers below 2**53
        if k:
            key_f += tmp
    del tmp
    key = key_f.astype(np.intp)
    del key_f
    if n_cells > _DENSE_VOXEL_LIMIT:
        uniq, inv = np.unique(key, return_inverse=True)
        return inv.reshape(-1).astype(np.intp), int(uniq.shape[0]), coords
    occupied = np.zeros(n_cells, dtype=np.bool_)
    occupied[key] = True
    ids = np.flatnonzero(occupied)
    lut = np.empty(n_cells, dtype=np.intp)  # intp: np.bincount converts any other index type on every call
    lut[ids] = np.arange(ids.size, dtype=np.intp)
    return np.take(lut, key), int(ids.size), coords


_PACK_SHIFT = 2.0**17  # colour channels packed 17 bits apart: exact in float64 while 255 * count < 2**17
_PACK_MAX_COUNT = (2**17 - 1) // 255


def _voxel_mean(points: np.ndarray, colors: np.ndarray, voxel_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Average ``(N, 3)`` points and colours per voxel: ``(points (M, 3) float32, colors (M, 3) uint8)``."""
    inv, m, coords = _voxel_groups(points, voxel_size)
    count_i = np.bincount(inv, minlength=m)
    count = count_i.astype(np.float64)
    out_points = np.empty((m, 3), dtype=np.float32)
    for k in range(3):
        out_points[:, k] = np.bincount(inv, weights=coords[k], minlength=m) / count
    del coords
    if int(count_i.max()) <= _PACK_MAX_COUNT:  # one bincount for the three channels
        packed = colors[:, 0].astype(np.float64)
        packed *= _PACK_SHIFT
        packed += colors[:, 1]
        packed *= _PACK_SHIFT
        packed += colors[:, 2]
        total = np.bincount(inv, weights=packed, minlength=m)
        sums = np.empty((m, 3), dtype=np.float64)
        sums[:, 0] = np.floor(total / _PACK_SHIFT**2)
        rest = total - sums[:, 0] * _PACK_SHIFT**2
        sums[:, 1] = np.floor(rest / _PACK_SHIFT)
        sums[:, 2] = rest - sums[:, 1] * _PACK_SHIFT
    else:
        sums = np.stack([np.bincount(inv, weights=colors[:, k], minlength=m) for k in range(3)], axis=1)
    out_colors = np.rint(sums / count[:, None]).astype(np.uint8)
    return out_points, out_colors


def _check_voxel_size(voxel_size: float) -> float:
    if isinstance(voxel_size, bool) or not isinstance(voxel_size, int | float | np.floating):
        raise GeometryError(f"voxel_size: expected a positive number of metres, found {voxel_size!r}")
    if not (math.isfinite(float(voxel_size)) and voxel_size > 0):
        raise GeometryError(f"voxel_size: expected a positive number of metres, found {voxel_size!r}")
    return float(voxel_size)


def voxel_downsample(cloud: PointCloud, voxel_size: float) -> PointCloud:
    """Average points, colours (and normals) per voxel, grouped exactly as open3d's ``voxel_down_sample``.

    The voxel of a point ``p`` is ``floor((p - (min(p) - voxel_size / 2)) / voxel_size)`` per axis, computed in
    float64 as open3d does; each voxel gives the mean of its points and of their colours (rounded to uint8) and,
    when present, the renormalised mean normal. Output is sorted by voxel index (x, then y, then z).

    Args:
        cloud: the cloud.
        voxel_size: voxel edge, metres.

    Returns:
        The downsampled cloud (the input itself when empty).
    """
    vs = _check_voxel_size(voxel_size)
    if len(cloud) == 0:
        return cloud
    if not np.isfinite(cloud.points).all():
        raise GeometryError("voxel_downsample: the cloud has NaN or infinite points")
    points, colors = _voxel_mean(cloud.points, cloud.colors, vs)
    normals = None
    if cloud.normals is not None:
        inv, m, _ = _voxel_groups(cloud.points, vs)
        nsum = np.stack([np.bincount(inv, weights=cloud.normals[:, k], minlength=m) for k in range(3)], axis=1)
        norm = np.linalg.norm(nsum, axis=1, keepdims=True)
        normals = np.where(norm > 0, nsum / np.where(norm > 0, norm, 1.0), 0.0)
    return PointCloud(points, colors, normals)


# ---------------------------------------------------------------------------------------------------------- fusion


def _check_outlier(outlier_removal: tuple[int, float] | None) -> tuple[int, float] | None:
    if outlier_removal is None:
        return None
    try:
        nb, ratio = outlier_removal
    except (TypeError, ValueError) as err:
        raise GeometryError(
            f"outlier_removal: expected None or (nb_neighbors, std_ratio), found {outlier_removal!r}"
        ) from err
    if isinstance(nb, bool) or not isinstance(nb, int | np.integer) or nb < 1:
        raise GeometryError(f"outlier_removal nb_neighbors: expected a positive integer, found {nb!r}")
    if not (isinstance(ratio, int | float) and math.isfinite(ratio) and ratio > 0):
        raise GeometryError(f"outlier_removal std_ratio: expected a positive number, found {ratio!r}")
    return int(nb), float(ratio)


def _empty_cloud(workspace: Workspace | None, views: Sequence[_Prepared], n_valid: int) -> GeometryError:
    names = ", ".join(v.name for v in views)
    if workspace is None:
        return GeometryError(f"fused cloud is empty: {len(views)} view(s) ({names}) gave no valid point")
    return GeometryError(
        f"fused cloud is empty after cropping to the workspace {workspace.describe()}: none of the {n_valid} "
        f"valid points of {len(views)} view(s) ({names}) lies inside"
    )


def _fuse_numpy(
    views: Sequence[_Prepared], opts: _Options, workspace: Workspace | None, voxel_size: float | None
) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    bounds = workspace.float32_bounds() if workspace is not None else None
    images, selections = [], []
    n_valid = 0
    for v in views:
        valid = _view_mask(v, opts)
        n_valid += int(np.count_nonzero(valid))
        pts = _points_image32(v)
        if bounds is not None:
            inside = cv2.inRange(pts, bounds[0], bounds[1])  # inclusive, float32 bounds: exact crop
            sel = np.flatnonzero(cv2.bitwise_and(inside, valid.view(np.uint8)))
        else:
            sel = np.flatnonzero(valid)
        images.append(pts)
        selections.append(sel)
    n = sum(s.size for s in selections)
    if n == 0:
        raise _empty_cloud(workspace, views, n_valid)
    points = np.empty((n, 3), dtype=np.float32)
    colors = np.empty((n, 3), dtype=np.uint8)
    start = 0
    for v, pts, sel in zip(views, images, selections):
        stop = start + sel.size
        np.take(pts.reshape(-1, 3), sel, axis=0, out=points[start:stop])
        np.take(v.rgb.reshape(-1, 3), sel, axis=0, out=colors[start:stop])
        start = stop
    if voxel_size is not None:
        return _voxel_mean(points, colors, voxel_size)
    return points, colors


def _torch_device(device: str) -> torch.device:
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise GeometryError(f"device: expected 'cpu', 'cuda' or 'cuda:N', found {device!r}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GeometryError(f"device {device!r}: CUDA is not available (torch {torch.__version__})")
    return dev


_TORCH_RAYS: dict[tuple[CameraIntrinsics, str], Any] = {}


def _torch_rays(intrinsics: CameraIntrinsics, dev: torch.device) -> torch.Tensor:
    import torch

    key = (intrinsics, str(dev))
    if key not in _TORCH_RAYS:
        if len(_TORCH_RAYS) >= 16:
            _TORCH_RAYS.clear()
        _TORCH_RAYS[key] = torch.from_numpy(np.array(_rays(intrinsics).xyz32.reshape(-1, 3))).to(dev)
    ray: torch.Tensor = _TORCH_RAYS[key]
    return ray


def _flying_torch(d: torch.Tensor, valid: torch.Tensor, window: int, threshold: float) -> torch.Tensor:
    import torch
    import torch.nn.functional as nnf

    if window == 1:
        return torch.zeros_like(valid)
    x, v, pad = d[None, None], valid[None, None], window // 2
    zero = torch.zeros((), dtype=d.dtype, device=d.device)
    d0 = torch.where(v, x, zero)
    hi = nnf.max_pool2d(d0, window, 1, pad)
    lo = -nnf.max_pool2d(torch.where(v, -x, torch.full_like(x, -math.inf)), window, 1, pad)
    s = nnf.avg_pool2d(d0, window, 1, pad, count_include_pad=True, divisor_override=1)
    n = nnf.avg_pool2d(v.to(d.dtype), window, 1, pad, count_include_pad=True, divisor_override=1)
    flying = (hi - lo) > threshold * (s / n.clamp_min(1.0))
    return valid & flying[0, 0]


def _fuse_torch(
    views: Sequence[_Prepared],
    opts: _Options,
    workspace: Workspace | None,
    voxel_size: float | None,
    dev: torch.device,
) -> tuple[np.ndarray, np.ndarray]:
    import torch

    pts_parts, col_parts = [], []
    n_valid = 0
    bounds = workspace.float32_bounds() if workspace is not None else None
    for v in views:
        d = torch.from_numpy(v.depth).to(dev)
        upper = math.inf if opts.max_depth is None else opts.max_depth
        valid = (d > 0) & ((d < upper) if opts.max_depth is None else (d <= upper))
        rays_ok = _rays(v.intrinsics).ok
        if rays_ok is not None:
            valid &= torch.from_numpy(rays_ok.copy()).to(dev)
        n_measured = int(valid.sum())
        if n_measured == 0:
            _view_mask(v, opts)  # raises the same message as the numpy path
        if opts.drop_flying:
            valid &= ~_flying_torch(d, valid, opts.flying_window, opts.flying_threshold)
            if not bool(valid.any()):
                _view_mask(v, opts)
        n_valid += int(valid.sum())
        R = torch.from_numpy(v.T[:3, :3].astype(np.float32)).to(dev)
        t = torch.from_numpy(v.T[:3, 3].astype(np.float32)).to(dev)
        p = (_torch_rays(v.intrinsics, dev) * torch.nan_to_num(d, nan=0.0).reshape(-1, 1)) @ R.T + t
        sel = valid.reshape(-1)
        if bounds is not None:
            lo = torch.tensor(bounds[0], dtype=torch.float32, device=dev)
            hi = torch.tensor(bounds[1], dtype=torch.float32, device=dev)
            sel = sel & ((p >= lo) & (p <= hi)).all(dim=1)
        pts_parts.append(p[sel])
        col_parts.append(torch.from_numpy(v.rgb).to(dev).reshape(-1, 3)[sel])
    P, C = torch.cat(pts_parts), torch.cat(col_parts)
    if P.shape[0] == 0:
        raise _empty_cloud(workspace, views, n_valid)
    if voxel_size is None:
        return P.cpu().numpy(), C.cpu().numpy()
    P64 = P.double()
    cells = torch.floor((P64 - (P64.min(dim=0).values - voxel_size * 0.5)) / voxel_size).long()
    dims = cells.max(dim=0).values + 1
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inv = torch.unique(key, sorted=True, return_inverse=True)
    m = int(inv.max()) + 1
    count = torch.bincount(inv, minlength=m).double()[:, None]
    psum = torch.zeros((m, 3), dtype=torch.float64, device=dev).index_add_(0, inv, P64)
    csum = torch.zeros((m, 3), dtype=torch.float64, device=dev).index_add_(0, inv, C.double())
    points = (psum / count).float().cpu().numpy()
    colors = torch.round(csum / count).to(torch.uint8).cpu().numpy()
    return points, colors


def fuse_views(
    views: Sequence[ViewLike],
    *,
    workspace: Workspace | None = DEFAULT_WORKSPACE,
    voxel_size: float | None = 0.005,
    drop_flying: bool = True,
    flying_window: int = 3,
    flying_threshold: float = 0.05,
    max_depth: float | None = None,
    outlier_removal: tuple[int, float] | None = None,
    max_points: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    backend: Backend = "auto",
) -> PointCloud:
    """Fuse RGB-D views into one coloured point cloud in the base frame.

    Steps (module docstring): valid depth without flying pixels, back-projection with each view's
    ``T_base_cam``, crop to ``workspace``, voxel averaging (open3d's voxels), statistical outlier removal, cap.

    Args:
        views: :class:`View` objects or ``(depth_m, rgb, intrinsics, T_base_cam)`` tuples; at least one.
        workspace: crop bounds (inclusive); None keeps every point.
        voxel_size: voxel edge in metres for averaging; None keeps every back-projected point (in view order, then
            row-major pixel order).
        drop_flying: drop depth-edge flying pixels before fusing.
        flying_window: window side of the flying-pixel test.
        flying_threshold: threshold of the flying-pixel test.
        max_depth: ignore depth beyond this many metres.
        outlier_removal: ``(nb_neighbors, std_ratio)`` for open3d's ``remove_statistical_outlier`` (applied after
            voxel averaging), or None.
        max_points: keep at most this many points, a seeded uniform random subset in the original order.
        seed: seed of that subset.
        device: ``"cpu"`` or a CUDA device (``"cuda"``, ``"cuda:1"``) for the torch backend.
        backend: ``"auto"`` (numpy on CPU, torch otherwise), ``"numpy"`` or ``"torch"``.

    Returns:
        The fused cloud (no normals).

    Raises:
        GeometryError: when there is no view, a view's depth is empty or has no valid pixel, shapes disagree, a
            pose is not rigid, an option is invalid, or the cloud is empty after cropping (the message names the
            workspace and the views).
    """
    views = list(views)
    if not views:
        raise GeometryError("views: expected at least one RGB-D view, found none")
    opts = _options(drop_flying, flying_window, flying_threshold, max_depth)
    vs = None if voxel_size is None else _check_voxel_size(voxel_size)
    outlier = _check_outlier(outlier_removal)
    if max_points is not None and (isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 1):
        raise GeometryError(f"max_points: expected a positive integer or None, found {max_points!r}")
    if workspace is not None and not isinstance(workspace, Workspace):
        raise GeometryError(f"workspace: expected a Workspace or None, found {type(workspace).__name__}")
    if backend not in ("auto", "numpy", "torch"):
        raise GeometryError(f"backend: expected 'auto', 'numpy' or 'torch', found {backend!r}")
    on_cpu = str(device).split(":")[0] == "cpu"
    use_torch = backend == "torch" or (backend == "auto" and not on_cpu)
    if backend == "numpy" and not on_cpu:
        raise GeometryError(f"backend 'numpy' runs on the CPU only, found device {device!r}")
    prepared = [_prepare(v, i) for i, v in enumerate(views)]
    if use_torch:
        points, colors = _fuse_torch(prepared, opts, workspace, vs, _torch_device(str(device)))
    else:
        points, colors = _fuse_numpy(prepared, opts, workspace, vs)
    cloud = PointCloud(points, colors)
    if outlier is not None:
        _, kept = cloud.to_open3d().remove_statistical_outlier(nb_neighbors=outlier[0], std_ratio=outlier[1])
        cloud = cloud.select(np.asarray(kept, dtype=np.int64))
        if len(cloud) == 0:
            raise GeometryError(f"fused cloud is empty after statistical outlier removal {outlier}")
    if max_points is not None and len(cloud) > max_points:
        rng = np.random.default_rng(seed)
        cloud = cloud.select(np.sort(rng.choice(len(cloud), size=max_points, replace=False)))
    return cloud


def fuse_episode_frame(reader: FrameSource, i: int, cameras: Sequence[str] | None = None, **kwargs: Any) -> PointCloud:
    """Fuse the RGB-D views of frame ``i`` of a stored episode (e.g. an ``EpisodeReader``).

    Args:
        reader: the episode.
        i: frame index.
        cameras: cameras to fuse; None takes every camera that has depth.
        **kwargs: options of :func:`fuse_views` (``workspace``, ``voxel_size``, ...).

    Returns:
        The fused cloud.

    Raises:
        GeometryError: for an unknown camera, a named camera without depth, no camera with depth, or any
            :func:`fuse_views` error.
    """
    names = list(reader.cameras) if cameras is None else list(cameras)
    views = []
    for cam in names:
        try:
            depth = reader.depth_m(cam, i)
        except KeyError as err:
            if cameras is None:
                continue  # a colour-only camera
            raise GeometryError(str(err.args[0]) if err.args else f"camera {cam!r}: no depth") from err
        views.append(View(depth, reader.rgb(cam, i), reader.intrinsics(cam), reader.T_base_cam(cam, i), cam))
    if not views:
        raise GeometryError(f"frame {i}: no camera with depth among {names}")
    return fuse_views(views, **kwargs)
