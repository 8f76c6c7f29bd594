"""Register a depth image onto a colour camera (separate depth intrinsics and a depth-to-colour extrinsic).

Sensors such as the Kinect, the Azure Kinect and RealSense without ``align_depth`` publish depth in their own
depth camera. :func:`register_depth` reprojects it into the colour camera: every valid depth pixel is
back-projected with the depth camera's intrinsics (distortion removed, through
:meth:`~dynarend_data.geometry.cameras.CameraIntrinsics.pixel_rays`), moved into the colour camera with
``T_color_depth`` and projected with the colour intrinsics (distortion applied); each point lands on the nearest
colour pixel and a z-buffer keeps the nearest surface. Depth is z-depth in metres, 0 = no measurement, on both
sides.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dynarend_data.errors import DynarendError, IngestError
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.se3 import as_transform, transform_points

__all__ = ["register_depth"]

# Hole filling averages the valid 3x3 neighbours whose depth is within this fraction of the nearest one, so a
# hole on one surface is filled from that surface only and a far background never bleeds into a near edge.
_FILL_REL_TOL = 0.02
# Largest footprint half-size, colour pixels, of one depth pixel (bounds the work for extreme resolution ratios).
_MAX_FOOTPRINT_HALF = 4.0
_OFFSETS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def _prefix(topic: str) -> str:
    """Return the ``topic /x: `` prefix of an error message (empty without a topic)."""
    return f"topic {topic}: " if topic else ""


def register_depth(
    depth_m: Any,
    depth_K: CameraIntrinsics,
    color_K: CameraIntrinsics,
    T_color_depth: Any,
    *,
    fill_holes: bool = True,
    topic: str = "",
) -> np.ndarray:
    """Reproject a depth image from its own camera onto the colour camera, nearest surface winning.

    Every valid depth pixel is back-projected (``depth_K.pixel_rays() * z``), moved into the colour camera by
    ``T_color_depth`` and projected with ``color_K``; it lands on its nearest colour pixel and a z-buffer
    (``np.minimum.at`` on the flattened pixel index) keeps the nearest depth per pixel. All vectorised. Colour
    pixels nothing lands on are 0.

    ``fill_holes`` (default True) handles a colour camera that samples the scene more densely than the depth
    camera, where the projected points land 2-3 pixels apart:

    1. Each point covers its footprint instead of one pixel: the colour pixels whose centres lie in the bounding
       box of its depth pixel's image in the colour camera (found by projecting the offsets to the neighbouring
       depth pixels at the same depth, so both distortions, the rotation and the depth ratio count; at least the
       nearest pixel, at most 4 pixels either side), as librealsense's align does with pixel corners. Footprints
       of one surface tile the image, so a near object has no gaps through which the background behind it (seen
       by the depth camera, hidden from the colour camera) could show; the z-buffer then resolves occlusion. When
       the colour camera is coarser a footprint is just the nearest pixel.
    2. If the colour camera is denser (``color_K.fx > depth_K.fx`` or ``fy`` likewise), gaps that remain (e.g.
       surfaces seen at a grazing angle) get one 3x3 pass: the pixels filled are those a 3x3 morphological
       closing of the valid mask adds (empty pixels in gaps at most 2 pixels wide; wider empty regions such as
       occlusion shadows and the area outside the depth camera's view stay 0), each with the mean of its valid
       3x3 neighbours within 2% of the nearest of them (a min-of-valid-neighbours filter that averages over the
       near surface, so a far background never bleeds into a near edge).

    With ``fill_holes=False`` each point fills exactly its nearest pixel: with a denser colour camera most pixels
    stay 0, and background points may show through the gaps of a foreground object.

    When ``depth_K == color_K`` and ``T_color_depth`` is the identity the depth is already aligned and is passed
    through: the same array object is returned when it is float32 (else a float32 copy).

    Args:
        depth_m: ``(depth_K.height, depth_K.width)`` z-depth in metres of the depth camera, 0 (or NaN, inf,
            negative) = no measurement.
        depth_K: intrinsics of the depth camera (with its distortion).
        color_K: intrinsics of the colour camera (with its distortion).
        T_color_depth: ``(4, 4)`` rigid transform mapping depth-camera coordinates into colour-camera coordinates.
        fill_holes: splat footprints and fill the remaining small gaps, as described above.
        topic: the depth topic, for error messages.

    Returns:
        ``(color_K.height, color_K.width) float32`` z-depth in metres in the colour camera, 0 = no measurement.

    Raises:
        IngestError: when ``depth_m`` does not have the depth camera's shape or ``T_color_depth`` is not a rigid
            transform.
    """
    d = np.asarray(depth_m)
    expected = (depth_K.height, depth_K.width)
    if d.shape != expected:
        raise IngestError(
            f"{_prefix(topic)}depth_m: expected shape {expected} (depth_K height, width), found {d.shape}"
        )
    if d.dtype.kind not in "fui":
        raise IngestError(f"{_prefix(topic)}depth_m: expected a numeric depth image in metres, found dtype {d.dtype}")
    try:
        T = as_transform(T_color_depth, name="T_color_depth")
    except DynarendError as err:
        raise IngestError(f"{_prefix(topic)}{err}") from err
    if depth_K == color_K and np.allclose(T, np.eye(4), rtol=0.0, atol=1e-12):
        return d if d.dtype == np.float32 else d.astype(np.float32)

    rays = depth_K.pixel_rays()  # (H, W, 3), z = 1, NaN where the distortion model cannot be inverted
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0) & np.isfinite(rays[:, :, 0])
    z = d[valid].astype(np.float64)
    points_c = transform_points(T, rays[valid] * z[:, None])
    uv = color_K.project(points_c)  # NaN behind the camera or outside the distortion model's valid radius
    if fill_holes:
        half_u, half_v = _footprint(rays, valid, z, points_c, uv, T[:3, :3], color_K)
    ok = np.isfinite(uv).all(axis=1)
    uv, z_c = uv[ok], points_c[ok, 2]
    if fill_holes:
        half_u, half_v = half_u[ok], half_v[ok]
    else:
        half_u = half_v = np.zeros(0)
    Wc, Hc = color_K.width, color_K.height
    index, values = _splat(uv, z_c, half_u, half_v, Wc, Hc)
    zbuf = np.full(Hc * Wc, np.inf)
    np.minimum.at(zbuf, index, values)
    out = zbuf.reshape(Hc, Wc)
    hit = np.isfinite(out)
    out[~hit] = 0.0
    if fill_holes and (color_K.fx > depth_K.fx or color_K.fy > depth_K.fy):
        _fill_gaps(out, hit)
    return out.astype(np.float32)


def _footprint(
    rays: np.ndarray,
    valid: np.ndarray,
    z: np.ndarray,
    points_c: np.ndarray,
    uv: np.ndarray,
    R_color_depth: np.ndarray,
    color_K: CameraIntrinsics,
) -> tuple[np.ndarray, np.ndarray]:
    """Return the half-sizes ``(hu, hv)``, colour pixels, of the bounding box of each depth pixel's projection.

    The depth pixel at ``z`` spans the rays to its neighbours; moving one depth pixel along u (v) moves the point by
    ``dray/du * z`` (``dray/dv * z``). Projecting both offsets gives the two edge vectors ``a``, ``b`` of the
    pixel's image in the colour camera (with both distortions, the rotation and the depth ratio), and the box is
    ``(|a_u| + |b_u|) / 2`` by ``(|a_v| + |b_v|) / 2``, clipped to ``[0.5, _MAX_FOOTPRINT_HALF]``.
    """
    half = []
    for axis in (1, 0):  # along u, then along v
        step = np.gradient(rays, axis=axis)[valid] * z[:, None]
        half.append(color_K.project(points_c + np.dot(step, R_color_depth.T)) - uv)
    a, b = half
    hu = 0.5 * (np.abs(a[:, 0]) + np.abs(b[:, 0]))
    hv = 0.5 * (np.abs(a[:, 1]) + np.abs(b[:, 1]))
    hu = np.where(np.isfinite(hu), np.clip(hu, 0.5, _MAX_FOOTPRINT_HALF), 0.5)
    hv = np.where(np.isfinite(hv), np.clip(hv, 0.5, _MAX_FOOTPRINT_HALF), 0.5)
    return hu, hv


def _splat(
    uv: np.ndarray, z: np.ndarray, half_u: np.ndarray, half_v: np.ndarray, W: int, H: int
) -> tuple[np.ndarray, np.ndarray]:
    """Return the flat pixel indices and depths each projected point covers (its nearest pixel, or its footprint).

    A point at ``(u, v)`` with footprint half-sizes ``(hu, hv)`` covers the pixel centres within
    ``[u - hu, u + hu] x [v - hv, v + hv]``, and always its nearest pixel. Empty ``half_u`` means nearest pixel
    only. The loop runs over the few offsets inside the largest footprint, never over pixels.
    """
    nu = np.floor(uv[:, 0] + 0.5)  # nearest pixel centre (centres at integers)
    nv = np.floor(uv[:, 1] + 0.5)
    if half_u.size == 0:
        u0, v0 = nu, nv
        span_u = span_v = np.zeros(nu.shape)
    else:
        u0 = np.minimum(np.ceil(uv[:, 0] - half_u), nu)
        v0 = np.minimum(np.ceil(uv[:, 1] - half_v), nv)
        span_u = np.maximum(np.floor(uv[:, 0] + half_u), nu) - u0
        span_v = np.maximum(np.floor(uv[:, 1] + half_v), nv) - v0
    index_parts: list[np.ndarray] = []
    value_parts: list[np.ndarray] = []
    max_u = int(span_u.max()) if span_u.size else 0
    max_v = int(span_v.max()) if span_v.size else 0
    for ov in range(max_v + 1):
        for ou in range(max_u + 1):
            pu = u0 + ou
            pv = v0 + ov
            keep = (ou <= span_u) & (ov <= span_v) & (pu >= 0) & (pu < W) & (pv >= 0) & (pv < H)
            index_parts.append(pv[keep].astype(np.intp) * W + pu[keep].astype(np.intp))
            value_parts.append(z[keep])
    if not index_parts:
        return np.zeros(0, np.intp), np.zeros(0)
    return np.concatenate(index_parts), np.concatenate(value_parts)


def _shifted(a: np.ndarray, fill: Any) -> list[np.ndarray]:
    """Return the 9 views of ``a`` shifted by the 3x3 offsets, padded with ``fill`` at the border."""
    pad = np.pad(a, 1, constant_values=fill)
    H, W = a.shape
    return [pad[1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W] for dy, dx in _OFFSETS]


def _fill_gaps(out: np.ndarray, hit: np.ndarray) -> None:
    """Fill, in place, the empty pixels that a 3x3 closing of ``hit`` adds (see :func:`register_depth`)."""
    dilated = np.logical_or.reduce(_shifted(hit, False))
    closed = np.logical_and.reduce(_shifted(dilated, True))  # the image border does not erode
    ys, xs = np.nonzero(closed & ~hit)
    if ys.size == 0:
        return
    zpad = np.pad(np.where(hit, out, np.inf), 1, constant_values=np.inf)
    dy = np.array([o[0] for o in _OFFSETS])
    dx = np.array([o[1] for o in _OFFSETS])
    neigh = zpad[ys[:, None] + 1 + dy, xs[:, None] + 1 + dx]  # (K, 9); each row has a finite value (closed <= dilated)
    nearest = neigh.min(axis=1, keepdims=True)
    same = neigh <= nearest * (1.0 + _FILL_REL_TOL)
    out[ys, xs] = np.where(same, neigh, 0.0).sum(axis=1) / same.sum(axis=1)
