"""Z-buffer point renderer: a coloured point cloud into F camera poses, with footprint splatting.

Conventions (as everywhere in the package): poses are ``T_base_cam`` (camera -> base), cameras are OpenCV
(x right, y down, z forward), pixel centres are at integer coordinates (pixel ``(u, v)`` covers
``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)``), depth is z-depth in metres with 0 = nothing rendered. Projection is
pinhole: the intrinsics must have no distortion (render into ``intrinsics.without_distortion()`` or a resized /
cropped pinhole camera; warped views are undistorted images).

Everything is batched over the F poses and written in torch, so the same code runs on CPU and on CUDA.

**Pass 1, z-buffer.** Every point is projected into every pose and lands in the pixel containing its projection.
With ``splat_radius=0`` each pixel keeps its nearest point: its depth (float32 bits, which order like integers for
positive floats) and its index are packed into one int64 key ``depth_bits << 32 | index`` and
``scatter_reduce(amin)`` keeps the smallest (the 64-bit atomicMin of RVT-2). That is the whole render, and the
same rule as open3d's ``PointCloud.project_to_rgbd_image`` (the benchmark checks they agree). When splatting, the
key is ``layer << 49 | distance^2 << 32 | index`` instead, ``layer`` the top bits of the float32 depth (log-spaced
layers about 1 % thick): each pixel keeps, of its points in the nearest layer, the one projecting closest to the
pixel centre (the best colour sample of the front surface, not a random one).

**Pass 2, footprint splatting** (``splat_radius > 0`` or ``"auto"``). Each pixel's point is a disc of world radius
``r`` facing the camera; it covers the pixel centres within ``r * f / z`` pixels of its exact projection, so a cloud
seen closer than it was captured has no holes. Per pixel, over the discs covering it:

* the front surface depth ``z_front`` is the nearest covering disc's (a z-buffer over the footprints: background
  points never show through the gaps of a nearer surface);
* a pixel whose own point is on that front surface (within the same-surface tolerance ``max(4 r, 1 % z)``) keeps
  it;
* any other covered pixel (a hole, or background showing through a gap) is closed, not dilated: it takes the front
  surface only if every neighbour within the front disc's reach is covered by it (or by something nearer), so holes
  inside a surface are filled while a silhouette does not grow by the splat radius over what lies behind it; it
  then shows the covering disc of the chosen layer (the front surface, or else what lies behind it) whose centre is
  closest to the pixel centre (nearest-point rendering: no colour smeared from a far disc);
* with ``blend`` (default), a pixel on the front surface takes the Gaussian-weighted mean colour (sigma 0.5 px) of
  the front-surface discs covering it: a soft z-buffer within the surface, never across a depth edge. Depth and
  mask are those of the shown disc either way.

Pass 2 works on the image grid (the pixels' pass-1 points and their neighbourhoods up to the largest reach; the
last step on the undecided pixels only), so its cost does not grow with the number of points. Finally, with
splatting, the pixels either side of every outline are dropped (``trim_boundary``): a rendered pixel with a
4-neighbour that is unrendered or on another surface. An outline is only known to about half a point spacing (a
point inside a pixel whose centre ray misses the surface; a fused cloud has usually also lost the depth-edge pixels
of its views to a flying-pixel filter), and a wrong pixel there (foreground colour on the background or the
reverse) costs far more than a missing one.

``splat_radius="auto"`` gives each point a radius from the cloud's local spacing (:func:`point_radii`):
``AUTO_RADIUS_SCALE`` times the distance to its ``AUTO_RADIUS_NEIGHBOURS``-th nearest neighbour. On a square grid
of spacing ``h`` the 8th neighbour is a diagonal one (``1.41 h``), so the radius is about ``1.3 h``; a k-th-neighbour
distance (not a mean) also covers the sparse direction of rows sampled at a grazing angle, and it adapts to clouds
whose density varies (a close wrist camera beside far fixed ones, voxel-downsampled regions).

``method="pullpush"`` replaces pass 2 by :mod:`dynarend_data.geometry.pullpush`: a depth-aware pull-push pyramid
over the z-buffer, whose fill reach and surface tolerance come from the same per-point radii, then the outline trim
and a 3 x 3 colour blend weighted by the samples' exact positions. It costs a few passes over the image pyramid
instead of the footprints' neighbourhood loops (several times faster than the footprint splat on 300k points into 25
poses). On the synthetic truth (tests/geometry/test_splat_pullpush.py) its PSNR is within 0.05 dB of the
footprint's (34.32 vs 34.36 dB, 9 poses of a 30-degree trajectory) with more coverage, and a close-up from the front
camera has fewer holes (0.0007 vs 0.0089), but a close-up from the left shoulder has 1.8x the footprint's (0.020 vs
0.011, along outlines seen at a grazing angle). ``render_points`` keeps ``"footprint"`` as its default (the API's
first behaviour); the augment stage defaults to ``"pullpush"`` (``AugmentConfig.splat_method``), 7x faster end to
end on the CPU with the C kernel below.

On the CPU, ``method="pullpush"`` runs the C extension ``dynarend_data.geometry._pullpush_c`` when it is built (by
``pip install -e .``): the same algorithm ported operation by operation (identical masks and depths, colours within one
level: tests/geometry/test_pullpush_c.py), one pose at a time per thread, ``torch.get_num_threads()`` threads, 4-5x
faster than the torch code on 300k points into 25 poses (benchmarks/bench_splat.py). ``RENDER_KERNEL_ENV``
(``DYNAREND_RENDER_KERNEL=torch``) selects the torch code, which stays the reference and the CUDA path.

The mask is True exactly where the output shows a point; ``rgb`` and ``depth`` are 0 elsewhere.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics

if TYPE_CHECKING:
    import torch

__all__ = [
    "AUTO_RADIUS_NEIGHBOURS",
    "AUTO_RADIUS_SCALE",
    "SplatResult",
    "point_radii",
    "render_points",
]

#: ``splat_radius="auto"``: a point's radius is this times the distance to its k-th nearest neighbour.
AUTO_RADIUS_SCALE = 0.9
#: ``splat_radius="auto"``: k, the nearest neighbour (besides the point itself) whose distance sets the radius.
AUTO_RADIUS_NEIGHBOURS = 8
#: Discs within this many radii (or 1 % of the depth, if larger) behind the front one are the same surface.
SURFACE_TOLERANCE_RADII = 4.0
SURFACE_TOLERANCE_REL = 0.01
#: The largest splat reach considered per chunk is this quantile of the pixels' radii (larger discs are clamped).
_RADIUS_QUANTILE = 0.98

_EMPTY_KEY = (1 << 63) - 1  # int64 max: no point in this pixel
_INDEX_MASK = (1 << 32) - 1
_CHUNK_PIXELS = {"cpu": 1 << 17, "cuda": 1 << 23}  # pixels of the poses rendered together
_CHUNK_POINTS = {"cpu": 1 << 23, "cuda": 1 << 27}  # point projections of the poses rendered together
#: Environment variable choosing the CPU kernel of ``method="pullpush"``: ``auto`` (default: the C extension
#: ``dynarend_data.geometry._pullpush_c`` when it imports, else torch), ``c`` (the C kernel, an error if it is not
#: built) or ``torch`` (the torch reference, as on CUDA).
RENDER_KERNEL_ENV = "DYNAREND_RENDER_KERNEL"
_C_MAX_LEVELS = 14  # the C kernel's pyramid depth limit (max_radius_px up to 8192); deeper pyramids run in torch


@dataclass(frozen=True)
class SplatResult:
    """Rendered views of a point cloud.

    Attributes:
        rgb: ``(F, H, W, 3) uint8``; 0 where ``mask`` is False.
        depth: ``(F, H, W) float32`` z-depth in metres of the point shown; 0 where ``mask`` is False.
        mask: ``(F, H, W) bool``; True where a point (or its splat) is shown.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class _Ctx:
    """Per-call constants of a render."""

    K: CameraIntrinsics
    near: float
    depth_tolerance: float | None
    max_radius_px: float
    blend: bool = True
    blend_sigma_px: float = 0.5


# ------------------------------------------------------------------------------------------------------ inputs


def _resolve_device(device: str | None) -> torch.device:
    """Return the torch device: ``None`` picks CUDA when available, else CPU."""
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise GeometryError(f"device: expected 'cpu', 'cuda' or None, found {device!r}") from err
    if dev.type not in ("cpu", "cuda"):
        raise GeometryError(f"device: expected 'cpu', 'cuda' or None, found {device!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise GeometryError("device: 'cuda' requested, but torch finds no CUDA device")
    return dev


def _host(a: Any) -> Any:
    """Return a torch tensor as a numpy array (other inputs unchanged)."""
    return a.detach().cpu().numpy() if hasattr(a, "detach") else a


def _check_points(points: Any, colors: Any) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(points (N, 3) float32, colors (N, 3) uint8)`` or raise GeometryError naming the problem."""
    p = np.asarray(_host(points))
    c = np.asarray(_host(colors))
    if (
        p.ndim != 2
        or p.shape[1] != 3
        or not (np.issubdtype(p.dtype, np.floating) or np.issubdtype(p.dtype, np.integer))
    ):
        raise GeometryError(f"points: expected a numeric array of shape (N, 3), found {p.dtype} {p.shape}")
    if c.shape != p.shape:
        raise GeometryError(f"colors: expected shape {p.shape} (one RGB per point), found {c.shape}")
    if c.dtype != np.uint8:
        raise GeometryError(f"colors: expected uint8 RGB, found {c.dtype}")
    if p.shape[0] >= 1 << 31:
        raise GeometryError(f"points: at most {(1 << 31) - 1} points can be rendered at once, found {p.shape[0]}")
    return np.ascontiguousarray(p, dtype=np.float32), np.ascontiguousarray(c)


def _check_poses(poses: Any) -> np.ndarray:
    """Return ``(F, 4, 4) float64`` validated rigid transforms or raise GeometryError."""
    from dynarend_data.geometry.se3 import as_transform

    try:
        arr = np.asarray(_host(poses), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise GeometryError(f"poses: expected a numeric (F, 4, 4) array, found {type(poses).__name__}") from err
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] == 0:
        raise GeometryError(f"poses: expected T_base_cam transforms of shape (F, 4, 4) with F >= 1, found {arr.shape}")
    try:
        return as_transform(arr, name="poses")
    except GeometryError as err:
        raise GeometryError(f"poses: {err}") from err


def point_radii(
    points: Any, *, neighbours: int = AUTO_RADIUS_NEIGHBOURS, scale: float = AUTO_RADIUS_SCALE
) -> np.ndarray:
    """Estimate each point's splat radius in metres from the local spacing of the cloud.

    The radius is ``scale`` times the distance to the point's ``neighbours``-th nearest other point (open3d's
    nearest-neighbour search, about 0.5 s for 300k points on 2 cores). Compute it once per cloud and pass it as
    ``splat_radius`` to every :func:`render_points` call of that cloud; ``splat_radius="auto"`` computes it on each
    call.

    Args:
        points: ``(N, 3)`` points in metres; non-finite points get radius 0 and are ignored as neighbours.
        neighbours: which nearest neighbour's distance is used (>= 1; fewer points than that: the farthest).
        scale: factor on that distance (>= 0).

    Returns:
        ``(N,) float32`` radii in metres (all 0 for a cloud of fewer than 2 finite points).

    Raises:
        GeometryError: on a wrong shape, ``neighbours < 1`` or a negative ``scale``.
    """
    p = np.asarray(_host(points), dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"points: expected shape (N, 3), found {p.shape}")
    if isinstance(neighbours, bool) or int(neighbours) != neighbours or neighbours < 1:
        raise GeometryError(f"point_radii neighbours: expected an integer >= 1, found {neighbours!r}")
    if not (math.isfinite(scale) and scale >= 0):
        raise GeometryError(f"point_radii scale: expected a finite number >= 0, found {scale!r}")
    out = np.zeros(p.shape[0], dtype=np.float32)
    finite = np.isfinite(p).all(axis=1)
    q = np.ascontiguousarray(p[finite])
    if q.shape[0] < 2:
        return out
    import open3d as o3d

    k = min(int(neighbours) + 1, q.shape[0])
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor.from_numpy(q))
    nns.knn_index()
    _, dist2 = nns.knn_search(o3d.core.Tensor.from_numpy(q), k)
    out[finite] = (scale * np.sqrt(np.maximum(dist2.numpy()[:, k - 1], 0.0))).astype(np.float32)
    return out


def _resolve_radii(splat_radius: Any, points: np.ndarray) -> np.ndarray | float:
    """Return the world radius per point (array) or of every point (float) from ``splat_radius``."""
    if isinstance(splat_radius, str):
        if splat_radius != "auto":
            raise GeometryError(
                f"splat_radius: expected 'auto', a radius in metres or (N,) radii, found {splat_radius!r}"
            )
        return point_radii(points)
    try:
        r = np.asarray(_host(splat_radius), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise GeometryError(
            f"splat_radius: expected 'auto', a radius in metres or (N,) radii, found {splat_radius!r}"
        ) from err
    if r.ndim == 0:
        if not math.isfinite(float(r)) or float(r) < 0:
            raise GeometryError(f"splat_radius: expected a finite radius >= 0 metres, found {float(r)!r}")
        return float(r)
    if r.shape != (points.shape[0],):
        raise GeometryError(f"splat_radius: expected one radius per point, shape ({points.shape[0]},), found {r.shape}")
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise GeometryError("splat_radius: expected finite per-point radii >= 0, found negative or non-finite values")
    return r.astype(np.float32)


# ------------------------------------------------------------------------------------------------------ render


def render_points(
    points: Any,
    colors: Any,
    intrinsics: CameraIntrinsics,
    poses: Any,
    *,
    splat_radius: float | Literal["auto"] | np.ndarray = "auto",
    device: str | None = None,
    near: float = 1e-3,
    depth_tolerance: float | None = None,
    max_radius_px: float = 8.0,
    trim_boundary: bool = True,
    blend: bool = True,
    edge_filter: float | None = None,
    method: Literal["footprint", "pullpush"] = "footprint",
) -> SplatResult:
    """Render a coloured point cloud into F poses with a z-buffer and (optionally) footprint splats.

    See the module docstring for the method. ``splat_radius=0`` is a pure z-buffer (one pixel per point, nearest
    wins), the output of open3d's ``PointCloud.project_to_rgbd_image``.

    Args:
        points: ``(N, 3)`` points in the base frame, metres (numpy or torch); non-finite points are skipped.
        colors: ``(N, 3) uint8`` RGB per point.
        intrinsics: pinhole intrinsics (no distortion) of the ``W x H`` images rendered.
        poses: ``(F, 4, 4)`` (or one ``(4, 4)``) camera poses ``T_base_cam``.
        splat_radius: world radius of every point's disc in metres (0: no splatting), ``(N,)`` per-point radii
            (e.g. :func:`point_radii`, computed once per cloud), or ``"auto"``: :func:`point_radii` of this cloud.
        device: ``"cpu"``, ``"cuda"`` (``"cuda:1"``, ...) or ``None``: CUDA when torch has it, else CPU.
        near: points at camera z-depth at or below this (metres) are not rendered.
        depth_tolerance: when splatting, how far (metres) behind the front disc a covering disc is still the same
            surface; ``None``: ``max(4 r, 0.01 z)`` with ``r`` the front disc's radius and ``z`` its depth.
        max_radius_px: largest splat radius in pixels (discs of points very close to the camera are clamped).
        trim_boundary: when splatting, drop the pixels either side of every outline: rendered pixels with a
            4-neighbour (in the image) that is unrendered or on another surface (beyond the same-surface tolerance).
            An outline is only known to about half a point spacing (and a fused cloud usually lost its depth-edge
            pixels to a flying-pixel filter), and a wrong pixel there costs more than a missing one. No effect
            without splatting.
        blend: when splatting, colour each pixel with the Gaussian-weighted mean (sigma 0.5 px) of the colours of
            the front-surface discs covering it, not only the nearest one's: interpolation between samples, never
            across a depth edge (depth and mask are the same either way). About +1 dB PSNR on synthetic views.
        edge_filter: if set, also drop rendered pixels whose 3x3 rendered neighbourhood spans more than this
            fraction of their depth (GEN3C's flying-pixel test, on the output: both sides of every silhouette).
        method: pass 2 when splatting: ``"footprint"`` (default; the discs above) or ``"pullpush"``
            (:mod:`dynarend_data.geometry.pullpush`: a depth-aware pull-push pyramid over the z-buffer, several
            times faster; the radii bound its fill reach and widen its surface tolerance). Measured on the synthetic
            truth (tests/geometry/test_splat_pullpush.py) it matches the footprint's PSNR (-0.05 dB) but leaves more
            holes in a close-up from the side. The augment stage's default.

    Returns:
        The rendered ``rgb``, ``depth`` and ``mask``, numpy on the host.

    Raises:
        GeometryError: on a wrong shape or dtype, distorted intrinsics, invalid poses or options, or an unusable
            device.
    """
    import torch

    if not isinstance(intrinsics, CameraIntrinsics):
        raise GeometryError(f"intrinsics: expected CameraIntrinsics, found {type(intrinsics).__name__}")
    if intrinsics.is_distorted:
        raise GeometryError(
            f"intrinsics: expected a pinhole camera without distortion, found model {intrinsics.distortion_model!r} "
            f"with D={list(intrinsics.D)} (render into intrinsics.without_distortion())"
        )
    for name, value, low_ok in (("near", near, False), ("max_radius_px", max_radius_px, True)):
        if not (math.isfinite(value) and (value >= 0 if low_ok else value > 0)):
            raise GeometryError(f"{name}: expected a finite number {'>=' if low_ok else '>'} 0, found {value!r}")
    if depth_tolerance is not None and not (math.isfinite(depth_tolerance) and depth_tolerance >= 0):
        raise GeometryError(
            f"depth_tolerance: expected a finite distance >= 0 metres or None, found {depth_tolerance!r}"
        )
    if edge_filter is not None and not (math.isfinite(edge_filter) and edge_filter > 0):
        raise GeometryError(f"edge_filter: expected a fraction > 0 or None, found {edge_filter!r}")
    if sys.byteorder != "little":  # pragma: no cover - the int64 keys are assembled from int32 words
        raise GeometryError("render_points: needs a little-endian machine")
    if method not in ("footprint", "pullpush"):
        raise GeometryError(f"method: expected 'footprint' or 'pullpush', found {method!r}")
    pts, cols = _check_points(points, colors)
    T = _check_poses(poses)
    pullpush = method == "pullpush"
    radii: np.ndarray | float | None = _resolve_radii(splat_radius, pts)
    dev = _resolve_device(device)
    F, H, W = T.shape[0], intrinsics.height, intrinsics.width

    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts, cols = pts[finite], cols[finite]
        if isinstance(radii, np.ndarray):
            radii = radii[finite]
    N = pts.shape[0]
    kernel = _c_kernel() if _c_kernel_wanted(radii, pullpush, dev, max_radius_px) else None
    if kernel is not None:
        res = _render_pullpush_c(
            kernel, pts, cols, radii, intrinsics, T, near, depth_tolerance, max_radius_px, trim_boundary, blend
        )
        if edge_filter is not None:
            z_t, m_t = torch.from_numpy(res.depth), torch.from_numpy(res.mask)
            keep = (m_t & ~_depth_edges(z_t, m_t, edge_filter)).numpy()
            res = SplatResult(res.rgb * keep[..., None], res.depth * keep, keep)
        return res
    rgba = torch.zeros((F, H, W), dtype=torch.int32, device=dev)
    depth = torch.zeros((F, H, W), dtype=torch.float32, device=dev)
    mask = torch.zeros((F, H, W), dtype=torch.bool, device=dev)
    splat = radii is None or isinstance(radii, np.ndarray) or radii > 0
    if N > 0:
        PT = torch.from_numpy(np.ascontiguousarray(pts.T)).to(dev)
        # Colours packed as one int32 per point (RGB + a pad byte): one gather per pixel.
        C = torch.from_numpy(np.pad(cols, ((0, 0), (0, 1))).view(np.int32)[:, 0].copy()).to(dev)
        r_pts = (
            None
            if radii is None
            else torch.from_numpy(radii).to(dev)
            if isinstance(radii, np.ndarray)
            else torch.full((N,), float(radii), device=dev)
        )
        A_np, b_np = _projection(intrinsics, T)
        A = torch.from_numpy(A_np).to(dev, torch.float32)
        b = torch.from_numpy(b_np).to(dev, torch.float32)
        ctx = _Ctx(intrinsics, near, depth_tolerance, max_radius_px, blend)
        kind = "cuda" if dev.type == "cuda" else "cpu"
        chunk = max(1, min(F, _CHUNK_PIXELS[kind] // (H * W), _CHUNK_POINTS[kind] // N))
        keys32 = torch.empty((chunk, N, 2), dtype=torch.int32, device=dev)
        keys32[..., 0] = torch.arange(N, device=dev, dtype=torch.int32)
        for f0 in range(0, F, chunk):
            f1 = min(F, f0 + chunk)
            hit, idx, z, du, dv = _zbuffer(PT, A[f0:f1], b[f0:f1], keys32, ctx, centred=splat, offsets=splat)
            blended = None
            if splat and pullpush:
                hit, z, blended = _pullpush(hit, idx, z, r_pts, C, ctx, trim_boundary, du, dv)
                idx = idx.clamp_min(0)
            elif splat:
                assert r_pts is not None
                hit, idx, z, blended = _splat(hit, idx, z, du, dv, r_pts[idx.clamp_min(0)], C, ctx)
                if trim_boundary:
                    if depth_tolerance is not None:
                        tol = torch.full_like(z, depth_tolerance)
                    else:
                        tol = torch.maximum(
                            SURFACE_TOLERANCE_RADII * r_pts[idx.clamp_min(0)], SURFACE_TOLERANCE_REL * z
                        )
                    hit = hit & ~_outline(hit, z, tol)
            if edge_filter is not None:
                hit = hit & ~_depth_edges(z, hit, edge_filter)
            rgba[f0:f1] = torch.where(hit, C[idx.clamp_min(0)] if blended is None else blended, 0)
            depth[f0:f1] = torch.where(hit, z, torch.zeros((), device=dev))
            mask[f0:f1] = hit
    rgb = np.ascontiguousarray(rgba.cpu().numpy().view(np.uint8).reshape(F, H, W, 4)[..., :3])
    return SplatResult(rgb, depth.cpu().numpy(), mask.cpu().numpy())


def _projection(K: CameraIntrinsics, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-from-base projection ``(A (F, 3, 3), b (F, 3, 1))`` float64 per pose ``T_base_cam``.

    ``A = K' R_cam_base``, ``b = K' t_cam_base``; the principal point of ``K'`` carries +0.5 (rounding to the
    nearest pixel centre is a floor) and +1 (the one-pixel border of pass 1). Both kernels cast it to float32.
    """
    Kh = np.array([[K.fx, 0.0, K.cx + 1.5], [0.0, K.fy, K.cy + 1.5], [0, 0, 1]])
    R_cb = np.swapaxes(T[:, :3, :3], 1, 2)
    t_cb = -(R_cb @ T[:, :3, 3:])
    return Kh @ R_cb, Kh @ t_cb


def _c_kernel_wanted(radii: np.ndarray | float | None, pullpush: bool, dev: torch.device, max_radius_px: float) -> bool:
    """Whether a render may use the C kernel: ``method="pullpush"`` with splatting, on the CPU, at most 14 levels."""
    from dynarend_data.geometry.pullpush import pullpush_levels

    splat = radii is None or isinstance(radii, np.ndarray) or radii > 0
    return pullpush and splat and dev.type == "cpu" and pullpush_levels(max_radius_px) <= _C_MAX_LEVELS


def _c_kernel() -> Any:
    """Return the C pull-push module as ``RENDER_KERNEL_ENV`` selects it, or None for the torch path."""
    choice = os.environ.get(RENDER_KERNEL_ENV, "auto").strip().lower() or "auto"
    if choice not in ("auto", "c", "torch"):
        raise GeometryError(f"{RENDER_KERNEL_ENV}: expected 'auto', 'c' or 'torch', found {choice!r}")
    if choice == "torch":
        return None
    try:
        from dynarend_data.geometry import _pullpush_c  # type: ignore[attr-defined]
    except ImportError as err:
        if choice == "c":
            raise GeometryError(
                f"{RENDER_KERNEL_ENV}=c: the C extension dynarend_data.geometry._pullpush_c is not built ({err}); "
                "reinstall with `pip install -e .` (needs a C compiler)"
            ) from err
        return None
    return _pullpush_c


def _render_pullpush_c(
    kernel: Any,
    pts: np.ndarray,
    cols: np.ndarray,
    radii: np.ndarray | float | None,
    K: CameraIntrinsics,
    T: np.ndarray,
    near: float,
    depth_tolerance: float | None,
    max_radius_px: float,
    trim_boundary: bool,
    blend: bool,
) -> SplatResult:
    """``method="pullpush"`` on the CPU with the C kernel: the torch path's render (pass 1, fill, trim, blend).

    The poses are split into ``torch.get_num_threads()`` contiguous shares, each rendered by one thread with the GIL
    released (no OpenMP in the extension: torch ships its own runtime).
    """
    import torch

    from dynarend_data.geometry.pullpush import pullpush_levels

    F, H, W, N = T.shape[0], K.height, K.width, pts.shape[0]
    rgb = np.zeros((F, H, W, 3), np.uint8)
    depth = np.zeros((F, H, W), np.float32)
    mask = np.zeros((F, H, W), np.bool_)
    if N == 0:
        return SplatResult(rgb, depth, mask)
    if radii is None:
        raise GeometryError("render_points: the C pull-push kernel needs point radii")  # pragma: no cover
    xyz = np.ascontiguousarray(pts.T)
    r = np.full(N, radii, np.float32) if isinstance(radii, float) else np.ascontiguousarray(radii, np.float32)
    # per point x, y, z, radius, RGB bytes, pads: the gather of each pixel's point, 32-byte records aligned to cache
    # lines (a record straddling two lines costs two misses); filled by the extension
    buf = np.empty(N * 8 + 16, np.float32)
    off = (-buf.ctypes.data % 64) // 4
    rec = buf[off : off + N * 8].reshape(N, 8)
    # The projection of the torch path (_zbuffer), as float32 [A | b] per pose.
    A, b = _projection(K, T)
    mats = np.ascontiguousarray(np.concatenate([A.astype(np.float32), b.astype(np.float32)], axis=2))
    args = (
        xyz[0], xyz[1], xyz[2], rec, mats, rgb, depth, mask, W, H, math.sqrt(K.fx * K.fy), near,
        -1.0 if depth_tolerance is None else depth_tolerance, max_radius_px, pullpush_levels(max_radius_px),
        int(trim_boundary), int(blend),
    )  # fmt: skip
    workers = max(1, min(F, torch.get_num_threads()))
    if workers == 1:
        kernel.records(xyz[0], xyz[1], xyz[2], r, cols, rec, 0, N)
        kernel.render(*args, 0, F)
    else:
        import itertools
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            shares = [N * k // workers for k in range(workers + 1)]
            jobs = [pool.submit(kernel.records, *xyz, r, cols, rec, a, b) for a, b in itertools.pairwise(shares)]
            for job in jobs:
                job.result()
            bounds = [F * k // workers for k in range(workers + 1)]
            for job in [pool.submit(kernel.render, *args, a, b) for a, b in itertools.pairwise(bounds)]:
                job.result()
    return SplatResult(rgb, depth, mask)


def _pullpush(
    hit: torch.Tensor,
    idx: torch.Tensor,
    z: torch.Tensor,
    r_pts: torch.Tensor | None,
    colors: torch.Tensor,
    ctx: _Ctx,
    trim_boundary: bool,
    du: torch.Tensor,
    dv: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pass 2 of ``method="pullpush"`` for a chunk of poses: pyramid hole filling, then the outline trim.

    Returns:
        ``(mask, z, rgb)``, ``rgb`` the ``(Fc, H, W) int32`` packed colour.
    """
    import torch

    from dynarend_data.geometry.pullpush import (
        PULLPUSH_SURFACE_REL,
        PULLPUSH_TRIM_RADII,
        blend_samples,
        pullpush_fill,
        pullpush_levels,
    )

    f = math.sqrt(ctx.K.fx * ctx.K.fy)
    safe = idx.clamp_min(0)
    packed = colors[safe]
    rgb = packed.view(torch.uint8).view(*packed.shape, 4)[..., :3].permute(0, 3, 1, 2).float()
    zsafe = torch.where(hit, z, torch.ones((), device=z.device))
    r_px = None if r_pts is None else (r_pts[safe] * f / zsafe).clamp_(max=ctx.max_radius_px)
    filled, mask, z, rgb, r_px = pullpush_fill(
        hit, z, rgb, r_px, levels=pullpush_levels(ctx.max_radius_px), depth_tolerance=ctx.depth_tolerance, focal_px=f
    )
    if trim_boundary:
        if ctx.depth_tolerance is not None:
            tol = torch.full_like(z, ctx.depth_tolerance)
        else:
            tol = max(SURFACE_TOLERANCE_REL, 1.5 * PULLPUSH_SURFACE_REL) * z
            if r_px is not None:  # or within PULLPUSH_TRIM_RADII point radii (slanted surfaces)
                tol = torch.maximum(tol, r_px * z * (PULLPUSH_TRIM_RADII / f))
        mask = mask & ~_outline(mask, z, tol)
    if ctx.blend:
        own = mask & ~filled  # samples at their point's exact projection; filled ones at the pixel centre
        zero = torch.zeros((), device=z.device)
        rgb = blend_samples(rgb, mask, torch.where(own, du, zero), torch.where(own, dv, zero))
    out = rgb.round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    packed = torch.nn.functional.pad(out, (0, 1)).contiguous().view(torch.int32)[..., 0]
    return mask, torch.where(mask, z, torch.zeros((), device=z.device)), packed


def _zbuffer(
    PT: torch.Tensor,
    A: torch.Tensor,
    b: torch.Tensor,
    keys32: torch.Tensor,
    ctx: _Ctx,
    *,
    centred: bool,
    offsets: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pass 1 for a chunk of poses: one point per pixel.

    Not ``centred``: each pixel keeps its nearest point (a pure z-buffer). ``centred``: each pixel keeps, among its
    points in the nearest depth layer (the top 15 bits of the float32 depth: log-spaced layers 0.8-1.6 % of the
    depth thick), the one projecting closest to the pixel centre; the key packs layer (14 bits), squared distance
    (17 bits) and index (32 bits).

    Points are scattered into images with a one-pixel border: a point outside the image is clamped into the border
    (discarded with it), and a point at or before ``near`` gets the largest key (depth +inf, or the last layer), so
    no per-point validity mask is needed.

    Args:
        PT: ``(3, N) float32`` points, transposed.
        A: ``(Fc, 3, 3)`` ``K' @ R_cam_base`` per pose (``K'`` with principal point ``c + 1.5``: rounding and border).
        b: ``(Fc, 3, 1)`` ``K' @ t_cam_base`` per pose.
        keys32: ``(>= Fc, N, 2) int32`` work space whose ``[..., 0]`` holds the point indices.
        ctx: the render's constants.
        centred: pick the most central point of the front layer instead of the nearest point.
        offsets: with ``centred``, also return the offsets (zeros otherwise: pull-push does not use them).

    Returns:
        ``(hit, idx, z, du, dv)``, each ``(Fc, H, W)``: whether a point landed in the pixel, its index (-1 for
        none), its z-depth (0 for none), and the offset of its exact projection from the pixel centre in pixels
        (``[-0.5, 0.5)``; zeros when not ``centred``).
    """
    import torch

    H, W = ctx.K.height, ctx.K.width
    Hp, Wp = H + 2, W + 2
    Fc, N = A.shape[0], PT.shape[1]
    dev = PT.device
    h = torch.baddbmm(b, A, PT.expand(Fc, 3, N))  # (Fc, 3, N): (u + 1.5) z, (v + 1.5) z, z
    z = h[:, 2]
    inv_z = z.clamp(min=ctx.near).reciprocal_()
    uf = (h[:, 0] * inv_z).clamp_(0.0, float(Wp - 1))  # u + 1.5: the bordered column is floor(uf)
    vf = (h[:, 1] * inv_z).clamp_(0.0, float(Hp - 1))
    ui = uf.floor()
    vi = vf.floor()
    frame = torch.arange(0, Fc * Hp * Wp, Hp * Wp, device=dev, dtype=torch.float32)[:, None]  # exact below 2**24
    pix = torch.addcmul(ui, vi, torch.full((), float(Wp), device=dev)).add_(frame).long()
    # The int64 keys are built in place as pairs of int32 words (little-endian: index low, key high); the index
    # words were filled once per render.
    keys = keys32[:Fc]
    high = keys[..., 1]
    front = z > ctx.near
    inf = torch.full((), math.inf, device=dev)
    if not centred:
        torch.where(front, z, inf, out=high.view(torch.float32))  # depth bits << 32 | index
        limit = int(np.array(np.inf, np.float32).view(np.int32)) << 32  # keys from here on: nothing in front
    else:
        # Depth layer first: the top 15 bits of the float32 depth (sign, exponent, 6 mantissa bits), log-spaced
        # layers 0.8-1.6 % of the depth thick; then the squared distance to the pixel centre; then the index.
        layer = torch.where(front, z, inf).view(torch.int32) >> 17
        d2 = (uf - ui - 0.5).square_().add_((vf - vi - 0.5).square_())  # < 0.5, so < 2**17 once scaled by 2**18
        torch.add(d2.mul_(float(1 << 18)).int(), layer, alpha=1 << 17, out=high)
        limit = (int(np.array(np.inf, np.float32).view(np.int32)) >> 17) << 49
    key = keys.view(torch.int64)[..., 0]
    buf = torch.full((Fc * Hp * Wp,), _EMPTY_KEY, dtype=torch.int64, device=dev)
    buf.scatter_reduce_(0, pix.view(-1), key.view(-1), reduce="amin", include_self=True)
    buf = buf.view(Fc, Hp, Wp)[:, 1:-1, 1:-1]
    hit = buf < limit
    idx = torch.where(hit, buf & _INDEX_MASK, -1)
    zero = torch.zeros((), device=dev)
    if not centred:
        zbuf = torch.where(hit, (buf >> 32).int().view(torch.float32), zero)
        return hit, idx, zbuf, torch.zeros_like(zbuf), torch.zeros_like(zbuf)
    flat = (torch.arange(Fc, device=dev, dtype=torch.int64).view(Fc, 1, 1) * N + idx.clamp_min(0)).view(-1)
    zbuf = torch.where(hit, z.reshape(-1)[flat].view(Fc, H, W), zero)
    if not offsets:
        return hit, idx, zbuf, torch.zeros_like(zbuf), torch.zeros_like(zbuf)
    cols = torch.arange(W, device=dev, dtype=torch.float32) + 1.5
    rows = torch.arange(H, device=dev, dtype=torch.float32)[:, None] + 1.5
    du = torch.where(hit, uf.reshape(-1)[flat].view(Fc, H, W) - cols, zero)
    dv = torch.where(hit, vf.reshape(-1)[flat].view(Fc, H, W) - rows, zero)
    return hit, idx, zbuf, du, dv


def _splat(
    hit: torch.Tensor,
    idx: torch.Tensor,
    z: torch.Tensor,
    du: torch.Tensor,
    dv: torch.Tensor,
    r_world: torch.Tensor,
    colors: torch.Tensor,
    ctx: _Ctx,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Pass 2 for a chunk of poses: footprint splatting with closing (see the module docstring).

    Args:
        hit: ``(Fc, H, W) bool`` pixels with a point after pass 1.
        idx: ``(Fc, H, W) int64`` index of that point (-1 for none).
        z: ``(Fc, H, W) float32`` its depth.
        du: ``(Fc, H, W) float32`` its projection's x offset from the pixel centre, pixels.
        dv: ``(Fc, H, W) float32`` its projection's y offset.
        r_world: ``(Fc, H, W) float32`` its radius in metres.
        colors: ``(N,) int32`` packed RGB of the points.
        ctx: the render's constants.

    Returns:
        ``(hit, idx, z, rgb)`` after splatting; ``rgb`` is the ``(Fc, H, W) int32`` packed blended colour when
        ``ctx.blend`` (None otherwise, or when nothing is splatted: then the colour is the shown point's).
    """
    import torch
    import torch.nn.functional as tnf

    dev = z.device
    H, W = z.shape[1:]
    if not bool(hit.any()):
        return hit, idx, z, None
    inf = torch.full((), math.inf, device=dev)
    zero = torch.zeros((), device=dev)
    one = torch.ones((), device=dev)
    f = math.sqrt(ctx.K.fx * ctx.K.fy)
    r_px = torch.where(hit, r_world * f / torch.where(hit, z, one), -1.0)
    # The largest reach considered: a high quantile of the radii, so that a few isolated points with huge radii
    # do not make every pixel look far (their discs are clamped to it), and at most max_radius_px.
    # Per pose, so that a pose renders the same alone or in a batch.
    caps = []
    for fi in range(hit.shape[0]):
        r_hit = r_px[fi][hit[fi]]
        if r_hit.numel() == 0:
            caps.append(0.0)
            continue
        q = max(1, math.ceil(_RADIUS_QUANTILE * r_hit.numel()))
        caps.append(min(float(torch.kthvalue(r_hit, q).values), ctx.max_radius_px))
    r_cap = max(caps)
    # A disc at offset d (|d_x|, |d_y| <= 0.5) from its pixel centre reaches the neighbour at offset o when
    # |o - d| <= r: possible for (|o_x| - 0.5)^2 + (|o_y| - 0.5)^2 <= r^2.
    K = math.floor(r_cap + 0.5) if r_cap > 0 else 0
    offsets = [
        (ox, oy)
        for oy in range(-K, K + 1)
        for ox in range(-K, K + 1)
        if (ox, oy) != (0, 0) and (max(abs(ox) - 0.5, 0.0) ** 2 + max(abs(oy) - 0.5, 0.0) ** 2) <= r_cap**2
    ]
    if not offsets:
        return hit, idx, z, None
    cap = torch.tensor(caps, device=dev, dtype=torch.float32).view(-1, 1, 1)
    r_px = torch.minimum(r_px, cap)
    zi = torch.where(hit, z, inf)
    rw = torch.where(hit, r_world, zero)
    pad = (K, K, K, K)
    zp = tnf.pad(zi, pad, value=math.inf)
    dup = tnf.pad(du, pad)
    dvp = tnf.pad(dv, pad)
    r2p = tnf.pad(r_px * r_px.abs(), pad, value=-1.0)  # signed square: -1 where there is no point
    rwp = tnf.pad(rw, pad)
    idxp = tnf.pad(idx, pad, value=-1)

    def window(a: torch.Tensor, ox: int, oy: int) -> torch.Tensor:
        """The ``(Fc, H, W)`` view of padded ``a`` holding, at each pixel p, the value at p + (ox, oy)."""
        return a[:, K + oy : K + oy + H, K + ox : K + ox + W]

    # 2a. The front surface: the nearest disc covering the pixel (a z-buffer over the footprints).
    z_front = zi.clone()
    r_front = rw.clone()
    for ox, oy in offsets:
        # The neighbour q = p + o has its point at q + d_q, so at p + (o + d_q).
        d2 = (window(dup, ox, oy) + ox).square_().add_((window(dvp, ox, oy) + oy).square_())
        cand = torch.where(d2 <= window(r2p, ox, oy), window(zp, ox, oy), inf)
        r_front = torch.where(cand < z_front, window(rwp, ox, oy), r_front)
        z_front = torch.minimum(z_front, cand)
    covered = z_front < inf
    if ctx.depth_tolerance is not None:
        z_lim = z_front + ctx.depth_tolerance
    else:
        z_lim = z_front + torch.maximum(SURFACE_TOLERANCE_RADII * r_front, SURFACE_TOLERANCE_REL * z_front)
    # A pixel whose own point is on the front surface keeps it (pass 1 chose the most central of its points there).
    # The others (holes, and background showing through a nearer surface's gaps) are decided below, compacted.
    own_front = hit & (zi <= z_lim)
    need = covered & ~own_front
    out_idx = torch.where(own_front, idx, -1)
    out_z = torch.where(own_front, zi, zero)
    rgb = _blend(hit, idx, zi, du, dv, z_lim, zp, dup, dvp, r2p, idxp, offsets, colors, ctx) if ctx.blend else None
    if not bool(need.any()):
        return own_front, out_idx, out_z, rgb
    Hp, Wp = H + 2 * K, W + 2 * K
    fs, ys, xs = need.nonzero(as_tuple=True)
    base = (fs * Hp + ys + K) * Wp + xs + K  # each pixel's flat index in the padded images
    zl = z_lim[need]
    reach = torch.minimum(r_front[need] * f / z_front[need], cap.view(-1)[fs]) + 0.5
    reach2 = reach.square_()
    zp_f, dup_f, dvp_f, r2p_f, idxp_f = (a.reshape(-1) for a in (zp, dup, dvp, r2p, idxp))
    zfp_f = tnf.pad(z_front, pad, value=-math.inf).reshape(-1)
    # 2b. Closing: take the front surface only where every neighbour within the front disc's reach is covered by it
    # or by something nearer (outside the image counts as covered).
    take = torch.ones_like(zl, dtype=torch.bool)
    for ox, oy in offsets:
        n2 = float(ox * ox + oy * oy)
        take &= (zfp_f[base + (oy * Wp + ox)] <= zl) | (reach2 < n2)
    # 2c. The covering disc of the chosen layer (the front surface, or what lies behind it) closest to the centre.
    own = hit[need] & ((zi[need] <= zl) == take)
    best_d2 = torch.where(own, du[need].square() + dv[need].square(), inf)
    best_src = torch.where(own, base, -1)
    for ox, oy in offsets:
        src = base + (oy * Wp + ox)
        d2 = (dup_f[src] + ox).square_().add_((dvp_f[src] + oy).square_())
        better = (d2 <= r2p_f[src]) & (d2 < best_d2) & ((zp_f[src] <= zl) == take)
        best_d2 = torch.where(better, d2, best_d2)
        best_src = torch.where(better, src, best_src)
    found = best_src >= 0
    safe = best_src.clamp_min(0)
    out_idx[need] = torch.where(found, idxp_f[safe], -1)
    out_z[need] = torch.where(found, zp_f[safe], zero)
    if rgb is not None:  # a pixel showing what lies behind the front surface shows its point's own colour
        behind = torch.zeros_like(need)
        behind[need] = found & ~take
        rgb = torch.where(behind, colors[out_idx.clamp_min(0)], rgb)
    return out_idx >= 0, out_idx, out_z, rgb


def _blend(
    hit: torch.Tensor,
    idx: torch.Tensor,
    zi: torch.Tensor,
    du: torch.Tensor,
    dv: torch.Tensor,
    z_lim: torch.Tensor,
    zp: torch.Tensor,
    dup: torch.Tensor,
    dvp: torch.Tensor,
    r2p: torch.Tensor,
    idxp: torch.Tensor,
    offsets: list[tuple[int, int]],
    colors: torch.Tensor,
    ctx: _Ctx,
) -> torch.Tensor:
    """Blend, per pixel, the colours of the front-surface discs covering it (a soft z-buffer within the surface).

    Weights are ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance in pixels from the disc's centre to the pixel
    centre (``sigma = ctx.blend_sigma_px``), over the pixel's own point and the covering discs no farther than
    ``z_lim`` (the same-surface bound of pass 2), so colour is interpolated between nearby samples of the surface
    and never mixed across a depth edge.

    Returns:
        ``(Fc, H, W) int32`` packed RGB (0 where no disc of the front surface covers the pixel).
    """
    import torch

    H, W = zi.shape[1:]
    K = (zp.shape[1] - H) // 2
    k = -0.5 / ctx.blend_sigma_px**2
    zero = torch.zeros((), device=zi.device)

    def unpack(packed: torch.Tensor) -> torch.Tensor:
        return packed.contiguous().view(torch.uint8).view(*packed.shape, 4)[..., :3].permute(0, 3, 1, 2).float()

    col = unpack(colors[idxp.clamp_min(0)])  # (Fc, 3, H + 2K, W + 2K) colour of each pixel's pass-1 point
    w = torch.where(hit & (zi <= z_lim), (du.square() + dv.square()).mul_(k).exp_(), zero)
    acc = col[:, :, K : K + H, K : K + W] * w[:, None]
    wsum = w.clone()
    for ox, oy in offsets:
        rows, cols = slice(K + oy, K + oy + H), slice(K + ox, K + ox + W)
        d2 = (dup[:, rows, cols] + ox).square_().add_((dvp[:, rows, cols] + oy).square_())
        ok = (d2 <= r2p[:, rows, cols]) & (zp[:, rows, cols] <= z_lim)
        w = torch.where(ok, d2.mul_(k).exp_(), zero)
        wsum += w
        acc.addcmul_(col[:, :, rows, cols], w[:, None])
    out = acc.div_(wsum.clamp(min=1e-20)[:, None]).round_().clamp_(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
    packed = torch.nn.functional.pad(out, (0, 1)).contiguous().view(torch.int32)[..., 0]
    return torch.where(wsum > 0, packed, 0)


def _depth_edges(z: torch.Tensor, mask: torch.Tensor, threshold: float) -> torch.Tensor:
    """Return ``(Fc, H, W) bool``: rendered pixels whose 3x3 rendered neighbours span more than ``threshold * z``."""
    import torch
    import torch.nn.functional as tnf

    hi = tnf.max_pool2d(torch.where(mask, z, torch.zeros((), device=z.device))[:, None], 3, 1, 1)[:, 0]
    lo = -tnf.max_pool2d(torch.where(mask, -z, torch.full((), -math.inf, device=z.device))[:, None], 3, 1, 1)[:, 0]
    return mask & ((hi - lo) > threshold * z)


def _outline(mask: torch.Tensor, z: torch.Tensor, tol: torch.Tensor) -> torch.Tensor:
    """Return ``(Fc, H, W) bool``: rendered pixels on an outline.

    A rendered pixel is on one when a 4-neighbour inside the image is unrendered, or rendered on another surface:
    farther than ``z + tol`` (the pixel is the near side of an occluding outline) or nearer than ``z - tol`` (the
    far side).
    """
    import torch.nn.functional as tnf

    H, W = mask.shape[1:]
    empty = tnf.pad(~mask, (1, 1, 1, 1), value=False)  # outside the image: not an outline
    zp = tnf.pad(z * mask, (1, 1, 1, 1), value=0.0)  # 0 where unrendered
    lo, hi = z - tol, z + tol
    out = mask.new_zeros(mask.shape)
    for oy, ox in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        rows, cols = slice(1 + oy, 1 + oy + H), slice(1 + ox, 1 + ox + W)
        zn = zp[:, rows, cols]
        out |= empty[:, rows, cols] | (zn > hi) | ((zn < lo) & (zn > 0))
    return mask & out
