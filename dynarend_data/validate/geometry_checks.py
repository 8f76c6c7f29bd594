"""Geometry maths of validate: rigid-transform errors, and the cross-camera depth consistency of an episode.

:func:`cross_camera_consistency`: at a few frames, each camera's depth is back-projected, z-buffered into each other
camera and compared with that camera's depth (bilinear, where both are valid). A pair's figure is the median
relative depth disagreement (the smaller of its two directions, so that what only one camera sees does not count); a
camera that disagrees with every other camera while the others agree among themselves is named.
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dynarend_data.geometry.se3 import orthonormality_error
from dynarend_data.validate.config import ValidateConfig

if TYPE_CHECKING:
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.geometry.cameras import CameraIntrinsics

__all__ = ["CrossCameraResult", "PairAgreement", "cross_camera_consistency", "depth_disagreement",
           "rigid_transform_errors"]


def rigid_transform_errors(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measure how far transforms are from rigid.

    Args:
        T: ``(..., 4, 4)`` transforms.

    Returns:
        Per transform: ``max |R^T R - I|``, ``det R`` and ``max |last row - [0, 0, 0, 1]|`` (inf where not finite).
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    finite = np.isfinite(T).all(axis=(-2, -1))
    Rs = np.where(finite[..., None, None], R, 0.0)
    ortho = orthonormality_error(Rs)
    det = np.linalg.det(Rs)
    last = np.abs(np.where(finite[..., None], T[..., 3, :], 0.0) - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    return np.where(finite, ortho, np.inf), np.where(finite, det, np.nan), np.where(finite, last, np.inf)


def _bad_transforms(T: np.ndarray, tol: float) -> tuple[np.ndarray, str]:
    """Return the indices of non-rigid transforms in ``(N, 4, 4)`` ``T`` and a description of the worst one."""
    ortho, det, last = rigid_transform_errors(T)
    bad = ~((ortho <= tol) & (np.abs(det - 1.0) <= tol) & (last <= tol))
    idx = np.flatnonzero(bad)
    if not idx.size:
        return idx, ""
    worst = int(idx[np.argmax(np.nan_to_num(ortho[idx], posinf=1e9) + np.nan_to_num(np.abs(det[idx] - 1), nan=1e9))])
    if not np.isfinite(ortho[worst]):
        what = "NaN or infinite entries"
    else:
        what = f"max |R^T R - I| = {ortho[worst]:.3g}, det R = {det[worst]:.4g}, last row off by {last[worst]:.3g}"
    return idx, f"{what} (at {worst})"


def _frames_text(idx: np.ndarray, limit: int = 8) -> str:
    """Return ``[3, 5, 9, ...]`` with at most ``limit`` indices and the total."""
    shown = ", ".join(str(int(i)) for i in idx[:limit])
    more = f", ... ({idx.size} in all)" if idx.size > limit else ""
    return f"[{shown}{more}]"


def _bilinear(depth: np.ndarray, uv: np.ndarray, edge_ratio: float) -> np.ndarray:
    """Sample ``depth`` at sub-pixel ``uv`` (pixel centres at integers); NaN where a neighbour is 0 or an edge."""
    H, W = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    fu, fv = u - u0, v - v0
    q = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], axis=1)
    lo, hi = q.min(axis=1), q.max(axis=1)
    out = q[:, 0] * (1 - fu) * (1 - fv) + q[:, 1] * fu * (1 - fv) + q[:, 2] * (1 - fu) * fv + q[:, 3] * fu * fv
    return np.where((lo > 0) & (hi <= lo * edge_ratio), out, np.nan)


def depth_disagreement(
    depth_a: np.ndarray,
    K_a: CameraIntrinsics,
    T_base_a: np.ndarray,
    depth_b: np.ndarray,
    K_b: CameraIntrinsics,
    T_base_b: np.ndarray,
    cfg: ValidateConfig | None = None,
) -> tuple[float, int]:
    """Project camera A's depth into camera B and measure how well it agrees with B's depth.

    A's valid pixels (``0 < depth <= max_depth_m``) are back-projected into the base frame and into B's camera
    frame, projected with B's intrinsics (distortion included) and z-buffered at B's pixels: a point is kept when it
    is within ``cross_camera_visibility`` of the nearest point landing on its pixel (points behind a surface A also
    sees are occluded in B). Kept points are compared with B's depth sampled bilinearly at their sub-pixel
    projection, where the four depths blended are valid and not across an edge.

    Args:
        depth_a: ``(H_a, W_a)`` depth of A in metres, 0 = none.
        K_a: A's intrinsics.
        T_base_a: ``(4, 4)`` pose of A.
        depth_b: ``(H_b, W_b)`` depth of B in metres.
        K_b: B's intrinsics.
        T_base_b: ``(4, 4)`` pose of B.
        cfg: thresholds (defaults when None).

    Returns:
        ``(median |z_A->B - z_B| / z_B, number of compared points)``; ``(nan, n)`` when ``n`` is 0.
    """
    from dynarend_data.geometry.se3 import invert, transform_points

    cfg = cfg or ValidateConfig()
    da = np.asarray(depth_a, dtype=np.float64)
    db = np.asarray(depth_b, dtype=np.float64)
    valid = (da > 0) & (da <= cfg.max_depth_m)
    rays = K_a.pixel_rays()
    ok_ray = np.isfinite(rays).all(axis=-1)
    sel = np.flatnonzero((valid & ok_ray).reshape(-1))
    if sel.size > cfg.cross_camera_max_points:
        sel = sel[:: math.ceil(sel.size / cfg.cross_camera_max_points)]
    if sel.size == 0 or db.shape != (K_b.height, K_b.width):
        return math.nan, 0
    p_a = rays.reshape(-1, 3)[sel] * da.reshape(-1)[sel, None]
    p_b = transform_points(invert(T_base_b) @ np.asarray(T_base_a, dtype=np.float64), p_a)
    uv = K_b.project(p_b)
    W, H = K_b.width, K_b.height
    inside = np.isfinite(uv).all(axis=1)
    uv = np.where(inside[:, None], uv, -1.0)
    inside &= (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    if not inside.any():
        return math.nan, 0
    uv, z = uv[inside], p_b[inside, 2]
    pix = np.rint(uv[:, 1]).astype(np.int64) * W + np.rint(uv[:, 0]).astype(np.int64)
    zbuf = np.full(H * W, np.inf)
    np.minimum.at(zbuf, pix, z)
    visible = z <= zbuf[pix] * (1.0 + cfg.cross_camera_visibility)
    zb = _bilinear(db, uv, cfg.cross_camera_edge_ratio)
    keep = visible & np.isfinite(zb) & (zb <= cfg.max_depth_m)
    n = int(keep.sum())
    if n == 0:
        return math.nan, 0
    rel = np.abs(z[keep] - zb[keep]) / zb[keep]
    return float(np.median(rel)), n


@dataclass
class PairAgreement:
    """Depth agreement of one camera pair over the frames compared.

    Attributes:
        a: first camera.
        b: second camera.
        disagreement: median over frames of the per-frame figure (the smaller of the two directions' median
            relative depth disagreement); NaN when no frame had enough overlap.
        frames: frames that had enough overlap.
        points: compared points, summed over frames and directions.
        per_frame: frame -> figure.
    """

    a: str
    b: str
    disagreement: float
    frames: list[int] = field(default_factory=list)
    points: int = 0
    per_frame: dict[int, float] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """``"a~b"``."""
        return f"{self.a}~{self.b}"


@dataclass
class CrossCameraResult:
    """Cross-camera consistency of one episode.

    Attributes:
        pairs: every pair of cameras with depth.
        flagged: cameras whose depth disagrees (beyond ``cross_camera_error``) with every other camera while some
            pair without them agrees.
        ambiguous: pairs beyond ``cross_camera_error`` that no flagged camera explains (two cameras only, every
            pair disagreeing, or cameras that each agree with a third).
        suspects: the same as ``flagged`` at the ``cross_camera_warning`` level (cameras not already flagged).
        suspect_pairs: the same as ``ambiguous`` at the warning level (pairs not already beyond the error level).
    """

    pairs: list[PairAgreement]
    flagged: list[str] = field(default_factory=list)
    ambiguous: list[PairAgreement] = field(default_factory=list)
    suspects: list[str] = field(default_factory=list)
    suspect_pairs: list[PairAgreement] = field(default_factory=list)


def _attribute(
    pairs: Sequence[PairAgreement], cams: Sequence[str], threshold: float
) -> tuple[list[str], list[PairAgreement]]:
    """Name the cameras all of whose pairs exceed ``threshold`` while some other pair does not.

    Returns:
        The named cameras and the pairs beyond ``threshold`` that none of them explains.
    """
    measured = [p for p in pairs if math.isfinite(p.disagreement)]
    bad = [p for p in measured if p.disagreement > threshold]
    good = [p for p in measured if p.disagreement <= threshold]
    named: list[str] = []
    for c in cams:
        mine = [p for p in measured if c in (p.a, p.b)]
        if mine and all(p in bad for p in mine) and any(c not in (p.a, p.b) for p in good):
            named.append(c)
    return named, [p for p in bad if p.a not in named and p.b not in named]


def _sample_frames(frame_count: int, n: int) -> list[int]:
    """Return ``n`` evenly spaced frames, first and last included (fewer when the episode is shorter)."""
    if frame_count <= 0:
        return []
    return sorted({round(float(x)) for x in np.linspace(0, frame_count - 1, min(n, frame_count))})


def cross_camera_consistency(reader: EpisodeReader, cfg: ValidateConfig | None = None) -> CrossCameraResult:
    """Compare every pair of cameras with depth of an episode at a few frames and name a camera that is off.

    A pair *disagrees* when its figure exceeds ``cross_camera_error``. A camera is flagged when every pair it is in
    (with overlap) disagrees and at least one pair without it agrees: with three cameras that see a common
    workspace, one wrong extrinsic is named. With two cameras, or when every pair disagrees, the disagreeing pairs
    are returned as ambiguous.

    Args:
        reader: the episode.
        cfg: thresholds (defaults when None).

    Returns:
        The per-pair figures and the flagged cameras.
    """
    cfg = cfg or ValidateConfig()
    cams = [c for c, m in reader.manifest.cameras.items() if m.depth_key is not None]
    frames = _sample_frames(reader.frame_count, cfg.cross_camera_frames)
    depth: dict[tuple[str, int], np.ndarray] = {}
    poses: dict[tuple[str, int], np.ndarray] = {}
    intr = {c: reader.intrinsics(c) for c in cams}
    for c in cams:
        for i in frames:
            depth[c, i] = reader.depth_m(c, i)
            poses[c, i] = reader.T_base_cam(c, i)
    pairs: list[PairAgreement] = []
    for a, b in itertools.combinations(cams, 2):
        pa = PairAgreement(a, b, math.nan)
        for i in frames:
            m_ab, n_ab = depth_disagreement(depth[a, i], intr[a], poses[a, i], depth[b, i], intr[b], poses[b, i], cfg)
            m_ba, n_ba = depth_disagreement(depth[b, i], intr[b], poses[b, i], depth[a, i], intr[a], poses[a, i], cfg)
            vals = [m for m, n in ((m_ab, n_ab), (m_ba, n_ba)) if n >= cfg.cross_camera_min_points]
            if vals:
                pa.per_frame[i] = min(vals)
                pa.frames.append(i)
                pa.points += n_ab + n_ba
        if pa.per_frame:
            pa.disagreement = float(statistics.median(pa.per_frame.values()))
        pairs.append(pa)
    result = CrossCameraResult(pairs)
    result.flagged, result.ambiguous = _attribute(pairs, cams, cfg.cross_camera_error)
    suspects, suspect_pairs = _attribute(pairs, cams, cfg.cross_camera_warning)
    result.suspects = [c for c in suspects if c not in result.flagged]
    result.suspect_pairs = [
        p for p in suspect_pairs
        if p.disagreement <= cfg.cross_camera_error and not {p.a, p.b} & set(result.flagged)
    ]
    return result
