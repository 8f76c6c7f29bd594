"""Z-buffer point renderer: a coloured point cloud into F camera poses, with footprint splatting.

Conventions (as everywhere in the package): poses are ``T_base_cam`` (camera -> base), cameras are OpenCV
(x right, y down, z forward), pixel centres are at integer coordinates (pixel ``(u, v)`` covers
``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``), depth is z-depth in metres with 0 = nothing rendered. Projection is
pinhole: intrinsics must have no distortion (render into ``intrinsics.without_distortion()`` or a resized/cropped
pinhole camera; the warped views are undistorted images).

The renderer works in two passes, both batched over the F poses and written in torch, so the same code runs on CPU
and CUDA:

1. **Z-buffer.** Every point is projected into every pose; its depth (float32 bits, monotonic as an integer for
   positive floats) and its index are packed into one int64 key, ``depth_bits << 32 | index``, and
   ``scatter_reduce(amin)`` keeps the nearest point of each pixel (the 64-bit atomicMin trick of RVT-2). With
   ``splat_radius=0`` this is the whole render: each point lands on exactly one pixel, the one containing its
   projection (the same rule as open3d's ``project_to_rgbd_image``).
2. **Footprint splatting** (``splat_radius > 0`` or ``"auto"``). Each pixel's nearest point is a disc of world
   radius ``s`` facing the camera, so it covers the pixel centres within ``s * f / z`` pixels of its exact
   (sub-pixel) projection. For every pixel, among the discs that cover it: the front surface depth ``z_front`` is
   the nearest disc's depth (a z-buffer over the footprints, so background points never show through the gaps of
   a nearer surface), and the pixel takes the colour and depth of the covering disc *closest to the pixel centre*
   among those within ``depth_tolerance`` of ``z_front`` (the same surface). That is nearest-point rendering with
   holes closed, without smearing a point's colour over its neighbours' pixels. Pass 2 works on the image grid
   (the per-pixel nearest points of pass 1), so its cost does not grow with the number of points.

``splat_radius="auto"`` gives each point a world radius of ``0.75 x`` the mean distance to its 4 nearest
neighbours in the cloud (:func:`point_radii`): on a regular grid of spacing ``h`` that is ``0.75 h``, just over the
``h / sqrt(2)`` that closes every gap, and it adapts to clouds whose density varies (a close wrist camera beside
far fixed ones, voxel-downsampled regions). The mask marks pixels covered by some point (pass 1 hit or a covering
disc); background that no point covers stays 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from dynarend_data.errors import AugmentError, GeometryError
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

#: ``splat_radius="auto"``: a point's world radius is this times the mean distance to its nearest neighbours.
AUTO_RADIUS_SCALE = 0.75
#: ``splat_radius="auto"``: how many nearest neighbours (besides the point itself) the spacing is averaged over.
AUTO_RADIUS_NEIGHBOURS = 4

_EMPTY_KEY = (1 << 63) - 1  # int64 max: no point in this pixel
_INDEX_MASK = (1 << 32) - 1
_TARGET_PIXELS_PER_CHUNK = 1 << 19  # poses per chunk so that a chunk's image arrays stay cache-sized


@dataclass(frozen=True)
class SplatResult:
    """Rendered views of a point cloud.

    Attributes:
        rgb: ``(F, H, W, 3) uint8``; 0 where ``mask`` is False.
        depth: ``(F, H, W) float32`` z-depth in metres of the point shown; 0 where ``mask`` is False.
        mask: ``(F, H, W) bool``; True where a point (or its splat footprint) covers the pixel.
    """

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def _resolve_device(device: str | None) -> torch.device:
    """Return the torch device: ``None`` picks CUDA when available, else CPU."""
    import torch

    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as err:
        raise AugmentError(f"render_points device: expected 'cpu', 'cuda' or None, found {device!r}") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise AugmentError("render_points device: 'cuda' requested, but torch finds no CUDA device")
    return dev


def _check_points(points: Any, colors: Any) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(points (N, 3) float32, colors (N, 3) uint8)`` or raise AugmentError naming the problem."""
    if hasattr(points, "detach"):  # a torch tensor
        points = points.detach().cpu().numpy()
    if hasattr(colors, "detach"):
        colors = colors.detach().cpu().numpy()
    p = np.asarray(points)
    c = np.asarray(colors)
    if p.ndim != 2 or p.shape[1] != 3 or not np.issubdtype(p.dtype, np.number):
        raise AugmentError(f"points: expected a numeric array of shape (N, 3), found {p.dtype} {p.shape}")
    if c.shape != p.shape:
        raise AugmentError(f"colors: expected shape {p.shape} (one RGB per point), found {c.shape}")
    if c.dtype != np.uint8:
        raise AugmentError(f"colors: expected uint8 RGB, found {c.dtype}")
    if p.shape[0] >= 1 << 32:
        raise AugmentError(f"points: at most 2**32 - 1 points can be rendered, found {p.shape[0]}")
    return np.ascontiguousarray(p, dtype=np.float32), np.ascontiguousarray(c)


def _check_poses(poses: Any) -> np.ndarray:
    """Return ``(F, 4, 4) float64`` validated rigid transforms or raise AugmentError."""
    from dynarend_data.geometry.se3 import as_transform

    arr = np.asarray(poses, dtype=np.float64)
    if arr.shape == (4, 4):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (4, 4) or arr.shape[0] == 0:
        raise AugmentError(f"poses: expected T_base_cam transforms of shape (F, 4, 4) with F >= 1, found {arr.shape}")
    try:
        return as_transform(arr, name="poses")
    except GeometryError as err:
        raise AugmentError(f"poses: {err}") from err


def point_radii(
    points: Any, *, neighbours: int = AUTO_RADIUS_NEIGHBOURS, scale: float = AUTO_RADIUS_SCALE
) -> np.ndarray:
    """Estimate each point's splat radius in metres from the local spacing of the cloud.

    The radius is ``scale`` times the mean distance to the point's ``neighbours`` nearest other points (open3d's
    nearest-neighbour search). Compute it once per cloud and pass it as ``splat_radius`` to every
    :func:`render_points` call of that cloud; ``splat_radius="auto"`` computes it on each call.

    Args:
        points: ``(N, 3)`` points in metres.
        neighbours: nearest neighbours averaged over (at least 1).
        scale: factor on the mean neighbour distance (0.75 closes the gaps of a regular grid).

    Returns:
        ``(N,) float32`` radii in metres; 0 for a cloud of a single point (and for duplicates of it).

    Raises:
        AugmentError: on a wrong shape or non-positive ``neighbours`` / negative ``scale``.
    """
    p = np.asarray(points.detach().cpu().numpy() if hasattr(points, "detach") else points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise AugmentError(f"points: expected shape (N, 3), found {p.shape}")
    if neighbours < 1 or not math.isfinite(scale) or scale < 0:
        raise AugmentError(f"point_radii: expected neighbours >= 1 and scale >= 0, found {neighbours}, {scale}")
    n = p.shape[0]
    if n <= 1:
        return np.zeros(n, dtype=np.float32)
    import open3d as o3d

    finite = np.isfinite(p).all(axis=1)
    q = np.ascontiguousarray(p[finite])
    k = min(neighbours + 1, q.shape[0])
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor.from_numpy(q))
    nns.knn_index()
    _, dist2 = nns.knn_search(o3d.core.Tensor.from_numpy(q), k)
    d2 = np.maximum(dist2.numpy(), 0.0)
    import os
    if os.environ.get('RAD_MODE','mean')=='kth':
        d = np.sqrt(d2[:, -1]) if k > 1 else np.zeros(q.shape[0])
    else:
        d = np.sqrt(d2[:, 1:]).mean(axis=1) if k > 1 else np.zeros(q.shape[0])
    out = np.zeros(n, dtype=np.float32)
    out[finite] = (scale * d).astype(np.float32)
    return out


def _resolve_radii(splat_radius: Any, points: np.ndarray) -> np.ndarray | float:
    """Return the world radius per point (array) or for all points (float) from ``splat_radius``."""
    if isinstance(splat_radius, str):
        if splat_radius != "auto":
            raise AugmentError(f"splat_radius: expected 'auto', a number of metres or (N,) radii, found {splat_radius!r}")
        return point_radii(points)
    if hasattr(splat_radius, "detach"):
        splat_radius = splat_radius.detach().cpu().numpy()
    r = np.asarray(splat_radius, dtype=np.float64)
    if r.ndim == 0:
        if not math.isfinite(float(r)) or float(r) < 0:
            raise AugmentError(f"splat_radius: expected a finite radius >= 0 metres, found {float(r)!r}")
        return float(r)
    if r.shape != (points.shape[0],) or not np.all(np.isfinite(r)) or np.any(r < 0):
        raise AugmentError(
            f"splat_radius: expected one finite radius >= 0 per point, shape ({points.shape[0]},), found "
            f"shape {r.shape}" + ("" if r.shape != (points.shape[0],) else " with negative or non-finite values")
        )
    return r.astype(np.float32)


def render_points(
    points: Any,
    colors: Any,
    intrinsics: CameraIntrinsics,
    poses: Any,
    *,
    splat_radius: float | Literal["auto"] | np.ndarray = "auto",
    device: str | None = "cpu",
    near: float = 1e-3,
    depth_tolerance: float | None = None,
    max_radius_px: float = 8.0,
    edge_filter: bool = True,
) -> SplatResult:
    """Render a coloured point cloud into F poses with a z-buffer and (optionally) footprint splats.

    See the module docstring for the method. ``splat_radius=0`` is a pure z-buffer (one pixel per point, nearest
    wins), the same output as open3d's ``PointCloud.project_to_rgbd_image``.

    Args:
        points: ``(N, 3)`` points in the base frame, metres (numpy or torch); non-finite points are skipped.
        colors: ``(N, 3) uint8`` RGB per point.
        intrinsics: pinhole intrinsics of the rendered images (no distortion), ``W x H``.
        poses: ``(F, 4, 4)`` (or one ``(4, 4)``) camera poses ``T_base_cam``.
        splat_radius: world-space radius of every point's disc in metres (0 = no splatting), an ``(N,)`` array of
            per-point radii (e.g. from :func:`point_radii`, computed once per cloud), or ``"auto"`` (default:
            :func:`point_radii` on this cloud).
        device: ``"cpu"``, ``"cuda"`` (``"cuda:1"``, ...) or ``None`` for CUDA when available.
        near: points with camera z-depth at or below this (metres) are not rendered.
        depth_tolerance: depth (metres) behind the front disc within which a covering disc counts as the same
            surface; ``None`` (default) uses ``max(4 * r_front, 0.01 * z_front)`` with ``r_front`` the front disc's
            world radius.
        max_radius_px: largest splat radius in pixels (a point very close to the camera is clamped to this).
        edge_filter: drop rendered pixels at depth edges, where the depth range over the pixel's 3x3 rendered
            neighbours exceeds this fraction of its depth (GEN3C's flying-pixel test, applied to the output: the
            pixels either side of a silhouette, where a point renderer is least reliable). ``None`` keeps them
            (with ``splat_radius=0``: a pure z-buffer).

    Returns:
        The rendered ``rgb``, ``depth`` and ``mask`` (numpy, on the host), each ``(F, H, W, ...)``.

    Raises:
        AugmentError: on a wrong shape or dtype, distorted intrinsics, invalid poses or options, or an unusable
            device.
    """
    import torch

    if intrinsics.is_distorted:
        raise AugmentError(
            f"intrinsics: expected a pinhole camera without distortion, found model {intrinsics.distortion_model!r} "
            f"with D={list(intrinsics.D)} (render into intrinsics.without_distortion())"
        )
    if not (math.isfinite(near) and near > 0):
        raise AugmentError(f"near: expected a finite distance > 0 metres, found {near!r}")
    if depth_tolerance is not None and not (math.isfinite(depth_tolerance) and depth_tolerance >= 0):
        raise AugmentError(f"depth_tolerance: expected a finite distance >= 0 metres or None, found {depth_tolerance!r}")
    if not (math.isfinite(max_radius_px) and max_radius_px >= 0):
        raise AugmentError(f"max_radius_px: expected a finite number >= 0, found {max_radius_px!r}")
    pts, cols = _check_points(points, colors)
    T = _check_poses(poses)
    radii = _resolve_radii(splat_radius, pts)
    dev = _resolve_device(device)
    F, H, W = T.shape[0], intrinsics.height, intrinsics.width

    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        keep = np.flatnonzero(finite)
        pts, cols = pts[keep], cols[keep]
        if isinstance(radii, np.ndarray):
            radii = radii[keep]
    N = pts.shape[0]
    rgb = torch.zeros((F, H, W, 3), dtype=torch.uint8, device=dev)
    depth = torch.zeros((F, H, W), dtype=torch.float32, device=dev)
    mask = torch.zeros((F, H, W), dtype=torch.bool, device=dev)
    if N == 0:
        return SplatResult(rgb.cpu().numpy(), depth.cpu().numpy(), mask.cpu().numpy())

    P = torch.from_numpy(pts).to(dev)
    C = torch.from_numpy(cols).to(dev)
    R_world = torch.from_numpy(radii).to(dev) if isinstance(radii, np.ndarray) else None
    splat = R_world is not None or float(radii) > 0
    # Camera-from-base rotation and translation per pose, float32 on the device.
    R_cb = torch.from_numpy(np.ascontiguousarray(np.swapaxes(T[:, :3, :3], 1, 2))).to(dev, torch.float32)
    t_cb = torch.from_numpy(-(np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, 3:])[..., 0]).to(dev, torch.float32)
    ctx = _Ctx(intrinsics, near, depth_tolerance, max_radius_px)
    chunk = max(1, min(F, _TARGET_PIXELS_PER_CHUNK // max(H * W, 1), (1 << 23) // max(N, 1)))
    PT = P.T.contiguous()
    for f0 in range(0, F, chunk):
        f1 = min(F, f0 + chunk)
        if not splat:
            hit, idx, z, u, v = _zbuffer(PT, R_cb[f0:f1], t_cb[f0:f1], ctx)
        else:
            r_pts = R_world if R_world is not None else torch.full((), float(radii), device=dev)
            hit, idx, z, u, v = _zbuffer(PT, R_cb[f0:f1], t_cb[f0:f1], ctx, r_pts)
            r_world = R_world[idx.clamp_min(0)] if R_world is not None else torch.full_like(z, float(radii))
            hit, idx, z = _splat(hit, idx, z, u, v, r_world, ctx)
        if edge_filter:
            r_chosen = R_world[idx.clamp_min(0)] if R_world is not None else torch.full_like(z, float(radii))
            tol = (
                torch.full_like(z, depth_tolerance)
                if depth_tolerance is not None
                else torch.maximum(4.0 * r_chosen, 0.01 * z)
            )
            hit = hit & ~_depth_edges(z, hit, tol)
        safe = idx.clamp_min(0)
        rgb[f0:f1] = torch.where(hit[..., None], C[safe], torch.zeros((), dtype=torch.uint8, device=dev))
        depth[f0:f1] = torch.where(hit, z, torch.zeros((), device=dev))
        mask[f0:f1] = hit
    return SplatResult(rgb.cpu().numpy(), depth.cpu().numpy(), mask.cpu().numpy())


@dataclass(frozen=True)
class _Ctx:
    """Per-call constants of a render."""

    K: CameraIntrinsics
    near: float
    depth_tolerance: float | None
    max_radius_px: float


def _zbuffer(
    PT: torch.Tensor, R_cb: torch.Tensor, t_cb: torch.Tensor, ctx: _Ctx, r_world: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render the nearest point per pixel for a chunk of poses (pass 1).

    Without ``r_world`` each pixel keeps its nearest point (a pure z-buffer). With it, each pixel keeps, among its
    points on the front surface (within the same-surface depth tolerance of the nearest), the one whose projection
    is closest to the pixel centre: the best colour sample of that surface for the pixel.

    Args:
        PT: ``(3, N) float32`` points, transposed.
        R_cb: ``(Fc, 3, 3)`` camera-from-base rotations.
        t_cb: ``(Fc, 3)`` camera-from-base translations.
        ctx: the render's constants.
        r_world: ``(N,)`` or scalar-shaped ``()`` world radius of the points (metres), or None.

    Returns:
        ``(hit, idx, z, du, dv)``, each ``(Fc, H, W)``: whether a point landed in the pixel, its index (-1 for
        none), its z-depth, and the offset of its exact projection from the pixel centre (pixels, in [-0.5, 0.5]).
    """
    import torch

    K = ctx.K
    H, W = K.height, K.width
    Fc, N = R_cb.shape[0], PT.shape[1]
    dev = PT.device
    cam = torch.baddbmm(t_cb[:, :, None], R_cb, PT.expand(Fc, 3, N))  # (Fc, 3, N)
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    valid = z > ctx.near
    inv_z = torch.where(valid, z, torch.ones((), device=dev)).reciprocal_()
    u = (x * inv_z).mul_(K.fx).add_(K.cx).clamp_(-1.0, float(W))
    v = (y * inv_z).mul_(K.fy).add_(K.cy).clamp_(-1.0, float(H))
    ui = torch.floor(u + 0.5).to(torch.int64)
    vi = torch.floor(v + 0.5).to(torch.int64)
    valid &= (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    frame = torch.arange(Fc, device=dev, dtype=torch.int64)[:, None] * (H * W)
    pix = torch.where(valid, vi * W + ui + frame, Fc * H * W)  # invalid points go to a spare slot
    zc = torch.where(valid, z, torch.ones((), device=dev))
    point_index = torch.arange(N, device=dev, dtype=torch.int64)
    if r_world is None:
        key = (zc.view(torch.int32).to(torch.int64) << 32) | point_index
    else:
        z_min = torch.full((Fc * H * W + 1,), math.inf, device=dev)
        z_min.scatter_reduce_(0, pix.reshape(-1), zc.reshape(-1), reduce="amin", include_self=True)
        z_pix = z_min[pix]
        same = zc <= z_pix + torch.maximum(4.0 * r_world, 0.01 * z_pix)
        pix = torch.where(same, pix, Fc * H * W)
        d2 = (u - ui).square_() + (v - vi).square_()  # <= 0.5: fits 30 bits once scaled by 2**30
        key = ((d2 * float(1 << 30)).to(torch.int64) << 32) | point_index
    buf = torch.full((Fc * H * W + 1,), _EMPTY_KEY, dtype=torch.int64, device=dev)
    buf.scatter_reduce_(0, pix.reshape(-1), key.reshape(-1), reduce="amin", include_self=True)
    buf = buf[:-1].view(Fc, H, W)
    hit = buf != _EMPTY_KEY
    idx = torch.where(hit, buf & _INDEX_MASK, -1)
    # Depth and sub-pixel position of each pixel's winner (the position for the footprint test of pass 2).
    flat = (torch.arange(Fc, device=dev, dtype=torch.int64)[:, None, None] * N + idx.clamp_min(0)).reshape(-1)
    if r_world is None:
        zbuf = (buf >> 32).to(torch.int32).view(torch.float32)
    else:
        zbuf = zc.reshape(-1)[flat].view(Fc, H, W)
    zbuf = torch.where(hit, zbuf, torch.zeros((), device=dev))
    gu = u.reshape(-1)[flat].view(Fc, H, W)
    gv = v.reshape(-1)[flat].view(Fc, H, W)
    cols = torch.arange(W, device=dev, dtype=torch.float32)
    rows = torch.arange(H, device=dev, dtype=torch.float32)[:, None]
    du = torch.where(hit, gu - cols, torch.zeros((), device=dev))
    dv = torch.where(hit, gv - rows, torch.zeros((), device=dev))
    return hit, idx, zbuf, du, dv


def _splat(
    hit: torch.Tensor,
    idx: torch.Tensor,
    z: torch.Tensor,
    du: torch.Tensor,
    dv: torch.Tensor,
    r_world: torch.Tensor,
    ctx: _Ctx,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Close holes by footprint splatting of the per-pixel nearest points (pass 2).

    Args:
        hit: ``(Fc, H, W) bool`` pixels with a point (pass 1).
        idx: ``(Fc, H, W) int64`` index of that point (-1 for none).
        z: ``(Fc, H, W) float32`` its depth.
        du: ``(Fc, H, W) float32`` its projection's x offset from the pixel centre.
        dv: ``(Fc, H, W) float32`` its projection's y offset.
        r_world: ``(Fc, H, W) float32`` its world radius in metres.
        ctx: the render's constants.

    Returns:
        ``(hit, idx, z)`` after splatting.
    """
    import torch
    import torch.nn.functional as F_nn

    dev = z.device
    Fc, H, W = z.shape
    inf = torch.full((), math.inf, device=dev)
    zero = torch.zeros((), device=dev)
    f = math.sqrt(ctx.K.fx * ctx.K.fy)
    r_px = torch.where(hit, r_world * f / torch.where(hit, z, torch.ones((), device=dev)), -1.0)
    if not bool(hit.any()):
        return hit, idx, z
    # The largest footprint considered: a high quantile of the radii (a few isolated points with huge radii would
    # otherwise make every pixel look far), capped by max_radius_px; larger discs are clamped to it.
    r_hit = r_px[hit]
    if r_hit.numel() > 1000:
        r_cap = float(torch.kthvalue(r_hit.cpu(), max(1, int(float(__import__('os').environ.get('SPLAT_Q','0.999')) * r_hit.numel()))).values)
    else:
        r_cap = float(r_hit.max())
    r_cap = min(r_cap, ctx.max_radius_px)
    K = int(math.floor(r_cap + 0.5)) if r_cap > 0 else 0
    offsets = [
        (ox, oy)
        for oy in range(-K, K + 1)
        for ox in range(-K, K + 1)
        if (ox, oy) != (0, 0) and (max(abs(ox) - 0.5, 0.0) ** 2 + max(abs(oy) - 0.5, 0.0) ** 2) <= r_cap * r_cap
    ]
    if not offsets:
        return hit, idx, z
    r_px = r_px.clamp_(max=r_cap)
    import os
    if os.environ.get('SPLAT_DEBUG'): print('K', K, r_cap, len(offsets))
    zi = torch.where(hit, z, inf)
    pad = (K, K, K, K)
    zp = F_nn.pad(zi, pad, value=math.inf)
    dup = F_nn.pad(du, pad)
    dvp = F_nn.pad(dv, pad)
    r2p = F_nn.pad(r_px * r_px.abs(), pad, value=-1.0)  # signed square: -1 where there is no point
    rw = torch.where(hit, r_world, zero)
    rwp = F_nn.pad(rw, pad)

    def window(a: torch.Tensor, ox: int, oy: int) -> torch.Tensor:
        return a[:, K + oy : K + oy + H, K + ox : K + ox + W]

    # 2a. Dilation: the front surface is the nearest disc covering the pixel (a z-buffer over the footprints).
    z_front = zi.clone()
    r_front = rw.clone()  # world radius of the front disc
    d2s = []
    for ox, oy in offsets:
        d2 = (window(dup, ox, oy) + ox).square_() + (window(dvp, ox, oy) + oy).square_()
        d2 = torch.where(d2 <= window(r2p, ox, oy), d2, inf)  # inf: does not cover
        d2s.append(d2)
        cand = torch.where(torch.isfinite(d2), window(zp, ox, oy), inf)
        closer = cand < z_front
        z_front = torch.where(closer, cand, z_front)
        r_front = torch.where(closer, window(rwp, ox, oy), r_front)
    covered = torch.isfinite(z_front)
    tol = ctx.depth_tolerance if ctx.depth_tolerance is not None else torch.maximum(4.0 * r_front, 0.01 * z_front)
    z_lim = z_front + tol
    # 2b. Erosion (closing): a pixel whose own point is not on the front surface takes the front surface only if
    # every neighbour within the front disc's reach is covered by it (or by something nearer), so that splats fill
    # holes inside a surface without growing its silhouette. Outside the image counts as covered.
    own_front = hit & (zi <= z_lim)
    reach = torch.where(covered, r_front * f / torch.where(covered, z_front, torch.ones((), device=dev)), zero)
    reach = reach.clamp_(max=r_cap) + 0.5
    zfp = F_nn.pad(z_front, pad, value=-math.inf)
    inside = covered.clone()
    for ox, oy in offsets:
        near_enough = (ox * ox + oy * oy) <= reach * reach
        inside &= ~near_enough | (window(zfp, ox, oy) <= z_lim)
    take_front = own_front | inside
    # 2c. Selection: the covering disc closest to the pixel centre, on the front surface where it is taken, else
    # behind it (the pixel's own background point, typically).
    on_front = zi <= z_lim
    ok = hit & (on_front == take_front)
    best_d2 = torch.where(ok, du * du + dv * dv, inf)
    best_idx = torch.where(ok, idx, -1)
    best_z = torch.where(ok, zi, inf)
    for (ox, oy), d2 in zip(offsets, d2s):
        zs = window(zp, ox, oy)
        better = ((zs <= z_lim) == take_front) & (d2 < best_d2)
        best_d2 = torch.where(better, d2, best_d2)
        best_idx = torch.where(better, window(F_nn.pad(idx, pad, value=-1), ox, oy), best_idx)
        best_z = torch.where(better, zs, best_z)
    out_hit = best_idx >= 0
    return out_hit, best_idx, torch.where(out_hit, best_z, zero)


def _depth_edges(z: torch.Tensor, mask: torch.Tensor, tol: torch.Tensor) -> torch.Tensor:
    """Return ``(Fc, H, W) bool``: rendered pixels next to a rendered pixel of another surface.

    Two 8-neighbours are on different surfaces when their depths differ by more than the larger of their
    same-surface tolerances ``tol`` (the criterion splatting uses), so both pixels either side of a silhouette are
    flagged while a slanted surface, even at a grazing angle, is not.
    """
    import torch.nn.functional as F_nn

    Fc, H, W = z.shape
    zp = F_nn.pad(z, (1, 1, 1, 1))
    mp = F_nn.pad(mask, (1, 1, 1, 1))
    tp = F_nn.pad(tol, (1, 1, 1, 1))
    edge = mask.new_zeros(mask.shape)
    for ox, oy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        # Compare each pixel with its neighbour at +o; flag both of a differing pair.
        zn = zp[:, 1 + oy : 1 + oy + H, 1 + ox : 1 + ox + W]
        mn = mp[:, 1 + oy : 1 + oy + H, 1 + ox : 1 + ox + W]
        tn = tp[:, 1 + oy : 1 + oy + H, 1 + ox : 1 + ox + W]
        jump = mask & mn & ((z - zn).abs_() > tol.maximum(tn))
        edge |= jump
        # The neighbour at +o of p is p + o: mark it too (shift the jump map by -o into its frame).
        jp = F_nn.pad(jump, (1, 1, 1, 1))
        edge |= jp[:, 1 - oy : 1 - oy + H, 1 - ox : 1 - ox + W]
    return mask & edge
