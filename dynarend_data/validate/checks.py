"""The checks of ``dynarend validate``: manifests, files, frame counts, geometry, timing, shards and samples.

Every check appends findings to a :class:`~dynarend_data.validate.report.ValidationReport` and reads only: Zarr
stores are opened read-only, shards are read as bytes, nothing is written into the validated folder.

Dataset checks (``DATASET/`` with ``dataset.json``):

* ``manifest``: every manifest (``dataset.json``, each ``episode.json`` and ``keyframes.json``, each augment
  ``poses.json``) loads with its schema and a format version this package reads.
* ``files``: every episode, Zarr store and array the manifests name exists, with every chunk written; augment
  trajectories have their warped frames.
* ``frame_counts``: ``dataset.json``, ``episode.json``, the store's attribute, ``keyframes.json`` and every array's
  first dimension agree; arrays have the shapes and dtypes the calibration implies.
* ``rotations``: per-frame camera poses and fixed ``T_base_cam`` are rigid (``R^T R = I``, ``det R = +1``, last
  row ``0 0 0 1``); end-effector quaternions have unit norm.
* ``cross_camera``: at a few frames, each camera's depth is back-projected, z-buffered into each other camera and
  compared with that camera's depth (bilinear, where both are valid). A pair's figure is the median relative depth
  disagreement (the smaller of its two directions, so that what only one camera sees does not count); a camera
  that disagrees with every other camera while the others agree among themselves is named.
* ``end_effector``: the end-effector position lies inside the workspace, and projects inside the image of at least
  one fixed camera, for most frames (the fractions are reported).
* ``timestamps`` and ``sync``: frame times increase at the stated rate; frames missing from the episode's time
  span; per stream, the largest offset (against half a frame period), the dropped fraction (streams about as fast
  as the frames; faster ones, e.g. robot state, leave messages out by design) and the clock offset.
* ``keyframes``: keyframes per episode in a plausible range.
* ``augment``: masks are binary; their coverage is collected for the summary.

Records checks (``RECORDS/`` with ``index.json``):

* ``manifest`` (the index), ``shards`` (presence, bytes, sha256, sample count against the index; shards the index
  does not list), ``members`` (safe member names and types, contiguous samples) and ``samples`` (each decodes with
  ``np.load(allow_pickle=False)`` / JSON, has the layout's members, shapes and dtypes
  (:func:`dynarend_data.records.layout.check_sample`), finite values, depth in a plausible range, binary masks,
  rigid poses, unit quaternions, unique keys).

The thresholds are fields of :class:`ValidateConfig`.
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
import statistics
import tarfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dynarend_data.errors import DynarendError
from dynarend_data.formats import (
    AugmentTrajectory,
    DatasetManifest,
    EpisodeManifest,
    KeyframesManifest,
    RecordsIndex,
)
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.geometry.se3 import orthonormality_error
from dynarend_data.progress import track
from dynarend_data.validate.report import Severity, ValidationReport

if TYPE_CHECKING:
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.geometry.cameras import CameraIntrinsics

__all__ = [
    "CrossCameraResult",
    "PairAgreement",
    "ValidateConfig",
    "check_dataset",
    "check_records",
    "cross_camera_consistency",
    "depth_disagreement",
    "rigid_transform_errors",
]


class ValidateConfig(BaseModel):
    """Thresholds and limits of the checks (frozen; touches no disk).

    Attributes:
        rotation_tol: largest ``|R^T R - I|`` entry (and ``|det R - 1|``) of a rigid transform, as at manifest load.
        quaternion_tol: largest ``| |q| - 1 |`` of an end-effector quaternion (float64 state).
        sample_rotation_tol: the same two tolerances for the float32 poses and quaternions of records samples.
        cross_camera_frames: frames per episode compared across cameras (evenly spaced, first and last included).
        cross_camera_error: median relative depth disagreement of a pair above which a camera is named (error).
        cross_camera_warning: disagreement above which a pair is reported as a warning.
        cross_camera_min_points: fewest compared points for one direction of a pair at one frame to count.
        cross_camera_max_points: most back-projected points per camera and frame (a regular subset beyond).
        cross_camera_edge_ratio: largest ratio of the 4 depths a bilinear lookup blends (larger: a depth edge,
            skipped).
        cross_camera_visibility: a back-projected point is visible in the other camera when its depth is within
            this fraction of the z-buffer's nearest point at its pixel.
        max_depth_m: depth beyond this is implausible (records: error; cross-camera: ignored).
        workspace: bounds the end effector should stay in (default: the workspace augment recorded in
            ``dataset.json``, else the PerAct/RVT RLBench bounds).
        ee_min_inside: fewest fraction of frames with the end effector inside the workspace (below: warning).
        ee_min_visible: fewest fraction of frames whose end effector a fixed camera sees (below: warning).
        max_offset_period_fraction: largest sync offset of a stream as a fraction of the frame period.
        max_drop_fraction: largest fraction of a stream's messages dropped beyond those the frame rate leaves out.
        max_clock_offset_ms: largest ``|clock offset|`` of a stream.
        frame_period_tol: largest relative difference of the median frame period from ``1 / frame_rate_hz``.
        keyframes_min: fewest plausible keyframes per episode.
        keyframes_max: most plausible keyframes per episode.
        max_samples_per_shard: decode at most this many samples per shard (None: all; hashes always cover all).
        coverage_warning: median mask coverage of a dataset's augment views below which it warns.
        coverage_error: median mask coverage below which it fails.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    rotation_tol: float = Field(1e-4, gt=0)
    quaternion_tol: float = Field(1e-3, gt=0)
    sample_rotation_tol: float = Field(1e-3, gt=0)
    cross_camera_frames: int = Field(3, ge=1)
    cross_camera_error: float = Field(0.01, gt=0)
    cross_camera_warning: float = Field(0.005, gt=0)
    cross_camera_min_points: int = Field(50, ge=1)
    cross_camera_max_points: int = Field(20000, ge=100)
    cross_camera_edge_ratio: float = Field(1.05, gt=1)
    cross_camera_visibility: float = Field(0.03, gt=0)
    max_depth_m: float = Field(10.0, gt=0)
    workspace: Workspace = Workspace()
    ee_min_inside: float = Field(0.9, ge=0, le=1)
    ee_min_visible: float = Field(0.8, ge=0, le=1)
    max_offset_period_fraction: float = Field(0.5, gt=0)
    max_drop_fraction: float = Field(0.1, ge=0, le=1)
    max_clock_offset_ms: float = Field(10.0, ge=0)
    frame_period_tol: float = Field(0.1, gt=0)
    keyframes_min: int = Field(2, ge=0)
    keyframes_max: int = Field(30, ge=1)
    max_samples_per_shard: int | None = Field(None, ge=1)
    coverage_warning: float = Field(0.3, ge=0, le=1)
    coverage_error: float = Field(0.1, ge=0, le=1)


# ======================================================================================================= geometry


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


# ======================================================================================================= datasets


def _load(
    cls: type[Any], path: Path, report: ValidationReport, *, required: bool = True
) -> Any:
    """Load a manifest; record an error (``manifest``, or ``files`` when missing) and return None on failure."""
    if not path.is_file():
        if required:
            report.error("files", path, f"expected a {cls.FORMAT} manifest, found no such file")
        return None
    try:
        return cls.load(path)
    except DynarendError as err:
        report.error("manifest", path, str(err).removeprefix(f"{path}: "))
        return None


def check_dataset(root: Path, report: ValidationReport, cfg: ValidateConfig) -> None:
    """Run every dataset check on ``root`` (a folder with ``dataset.json``), appending to ``report``."""
    from dynarend_data.dataset.episodes import list_episodes

    root = Path(root)
    report.ran("manifest")
    ds = _load(DatasetManifest, root / DatasetManifest.FILENAME, report)
    listed = {e.id: e for e in ds.episodes} if ds is not None else {}
    on_disk = {p.name for p in list_episodes(root)}
    ids = list(listed) + sorted(on_disk - set(listed))
    for eid in sorted(on_disk - set(listed)) if ds is not None else []:
        report.warning("files", root / "episodes" / eid, "episode folder not listed in dataset.json")
    if ds is not None and len(listed) != len(ds.episodes):
        report.error("manifest", root / DatasetManifest.FILENAME, "episode ids listed more than once")
    keyframes_ran = ds is not None and "keyframe" in ds.stages
    if ds is not None and ds.workspace is not None and "workspace" not in cfg.model_fields_set:
        # the end effector is checked against the box augment resolved (the user's workspace) unless one is given
        cfg = cfg.model_copy(update={"workspace": Workspace.from_bounds(ds.workspace.lower, ds.workspace.upper)})
    report.summary["episodes"] = len(ids)
    report.summary["cameras"] = list(ds.cameras) if ds is not None else []
    frames_total = 0
    keyframe_counts: list[int] = []
    keyframes_of: dict[str, list[int]] = {}
    agreement: dict[str, dict[str, float | None]] = {}
    ee_inside: list[float] = []
    ee_visible: list[float] = []
    for eid in track(ids, "checking episodes"):
        ep_dir = root / "episodes" / eid
        facts = _check_episode(ep_dir, listed.get(eid), report, cfg, keyframes_ran=keyframes_ran)
        if facts is None:
            continue
        frames_total += facts.frame_count
        if facts.keyframes is not None:
            keyframe_counts.append(len(facts.keyframes))
            keyframes_of[eid] = facts.keyframes
        if facts.agreement:
            agreement[eid] = facts.agreement
        if facts.ee_inside is not None:
            ee_inside.append(facts.ee_inside)
        if facts.ee_visible is not None:
            ee_visible.append(facts.ee_visible)
    if ds is not None and ds.cameras:
        known = set()
        for eid in ids:
            m = _try_episode_manifest(root / "episodes" / eid)
            if m is not None:
                known |= set(m.cameras)
        missing = [c for c in ds.cameras if c not in known] if known else []
        if missing:
            report.error("manifest", root / DatasetManifest.FILENAME,
                         f"field 'cameras' lists {missing}, which no episode has (episodes have {sorted(known)})")
    report.summary["frames"] = frames_total
    report.series["keyframes_per_episode"] = [float(n) for n in keyframe_counts]
    if keyframe_counts:
        report.summary["keyframes_per_episode"] = _stats(keyframe_counts)
    if agreement:
        report.summary["cross_camera_disagreement"] = agreement
    if ee_inside:
        report.summary["ee_inside_workspace_min"] = min(ee_inside)
    if ee_visible:
        report.summary["ee_visible_min"] = min(ee_visible)
    stage = ds.stages.get("augment") if ds is not None else None
    _check_augment(root, report, cfg, keyframes_of, set(ids), ds.workspace if ds is not None else None, stage)
    if (root / "records" / RecordsIndex.FILENAME).is_file():
        report.info("files", root / "records", "holds records: validate them with `dynarend validate "
                    f"{root / 'records'}`")
        _check_records_views(root / "records" / RecordsIndex.FILENAME, None, root / DatasetManifest.FILENAME,
                             report)


def _augment_ran(dataset_json: Path) -> bool:
    """Whether ``dataset_json`` (when it exists and loads) records the augment stage."""
    try:
        return "augment" in DatasetManifest.load(dataset_json).stages
    except DynarendError:
        return False


def _check_records_views(
    index_path: Path, views: tuple[int, int] | None, dataset_json: Path | None, report: ValidationReport
) -> None:
    """Warn when records hold no generated (augment) views although they were asked for or augment ran.

    Args:
        index_path: the records' ``index.json``.
        views: ``(augment views, samples decoded)`` when the samples were read, None when only the index is.
        dataset_json: the dataset the records were built from (beside them), when known.
        report: the report.
    """
    try:
        index = RecordsIndex.load(index_path)
    except DynarendError:
        return  # reported by the manifest check (records) or by validating the records (dataset)
    asked = index.config.get("generated_views")
    asked = asked if isinstance(asked, int) and not isinstance(asked, bool) else None
    ran = dataset_json is not None and _augment_ran(dataset_json)
    if views is not None:
        found, samples = views
        if found or not samples:
            return
        if asked:
            report.warning("samples", index_path, f"the records config asks for {asked} generated views per sample "
                           f"(generated_views), found none in {samples} sample(s): augment had not run (or left no "
                           "trajectories) when they were built; run `dynarend augment`, then rebuild the records")
            return
    if ran and asked == 0:
        report.warning("samples", index_path, f"records built with generated_views = 0, so they hold no generated "
                       f"views, although {dataset_json} records an augment run; rebuild them with generated_views "
                       "> 0 to train on the augment views")


def _try_episode_manifest(ep_dir: Path) -> EpisodeManifest | None:
    try:
        return EpisodeManifest.load(ep_dir / EpisodeManifest.FILENAME)
    except DynarendError:
        return None


def _stats(values: Sequence[float]) -> dict[str, float]:
    """Return ``{"min", "median", "max"}`` of a non-empty sequence."""
    return {"min": float(min(values)), "median": float(statistics.median(values)), "max": float(max(values))}


@dataclass
class _EpisodeFacts:
    """What the dataset summary needs from one episode."""

    frame_count: int
    keyframes: list[int] | None = None
    agreement: dict[str, float | None] = field(default_factory=dict)
    ee_inside: float | None = None
    ee_visible: float | None = None


def _check_episode(
    ep_dir: Path, listed: Any, report: ValidationReport, cfg: ValidateConfig, *, keyframes_ran: bool
) -> _EpisodeFacts | None:
    """Check one episode folder; return its facts, or None when its manifest is unusable."""
    from dynarend_data.dataset.episodes import EpisodeReader

    mpath = ep_dir / EpisodeManifest.FILENAME
    if not ep_dir.is_dir():
        report.error("files", ep_dir, "episode listed in dataset.json, but its folder does not exist")
        return None
    m: EpisodeManifest | None = _load(EpisodeManifest, mpath, report)
    if m is None:
        return None
    if m.id != ep_dir.name:
        report.error("manifest", mpath, f"field 'id': expected {ep_dir.name!r} (the folder's name), found {m.id!r}")
    report.ran("frame_counts")
    if listed is not None and listed.frame_count != m.frame_count:
        report.error("frame_counts", mpath, f"frame_count: dataset.json lists {listed.frame_count} frames for "
                     f"{ep_dir.name!r}, episode.json has {m.frame_count}")
    facts = _EpisodeFacts(frame_count=m.frame_count)
    reader = EpisodeReader(ep_dir)
    arrays_ok = _check_store(reader, report, cfg)
    state = _read_state(reader)
    _check_rotations(reader, report, cfg, state)
    _check_timestamps(reader, report, cfg, state)
    _check_sync(reader, report, cfg, state)
    facts.keyframes = _check_keyframes(ep_dir, m, report, cfg, required=keyframes_ran)
    if arrays_ok:
        _check_cross_camera(reader, report, cfg, facts)
        _check_end_effector(reader, report, cfg, facts, state)
    else:
        report.info("cross_camera", mpath, "skipped: the episode's arrays are incomplete")
    return facts


def _read_state(reader: EpisodeReader) -> dict[str, np.ndarray]:
    """Return the state arrays that exist (empty on a store that cannot be opened)."""
    out: dict[str, np.ndarray] = {}
    try:
        group = reader.root["state"]
    except (DynarendError, KeyError):
        return out
    for name, arr in group.arrays():
        try:
            out[name] = np.asarray(arr[...])
        except Exception:  # a chunk that cannot be decoded: reported by the store check
            continue
    return out


def _expected_arrays(m: EpisodeManifest) -> dict[str, tuple[tuple[int, ...], tuple[str, ...], str]]:
    """Array key -> (shape, allowed dtype kinds or names, what names it) from an episode manifest."""
    T, J = m.frame_count, len(m.robot.joint_names)
    out: dict[str, tuple[tuple[int, ...], tuple[str, ...], str]] = {}
    for name, cam in m.cameras.items():
        H, W = cam.calibration.height, cam.calibration.width
        out[cam.rgb_key] = ((T, H, W, 3), ("uint8",), f"cameras.{name}.rgb_key")
        if cam.depth_key is not None:
            out[cam.depth_key] = ((T, H, W), ("uint16",), f"cameras.{name}.depth_key")
        if cam.poses_key is not None:
            out[cam.poses_key] = ((T, 4, 4), ("float64", "float32"), f"cameras.{name}.poses_key")
    out["state/t_ns"] = ((T,), ("int64",), "the store layout")
    out["state/ee_pose"] = ((T, 7), ("float64", "float32"), "the store layout")
    out["state/gripper_open"] = ((T,), ("uint8",), "the store layout")
    if J:
        out["state/joint_pos"] = ((T, J), ("float64", "float32"), f"robot.joint_names ({J} joints)")
        out["state/joint_vel"] = ((T, J), ("float64", "float32"), f"robot.joint_names ({J} joints)")
    return out


def _check_store(reader: EpisodeReader, report: ValidationReport, cfg: ValidateConfig) -> bool:
    """Check the Zarr store: format, named arrays present with their shapes and dtypes, chunks written."""
    from dynarend_data.dataset.layout import STORE_FORMAT

    m = reader.manifest
    store = reader.path / m.store
    report.ran("files")
    if not store.is_dir():
        report.error("files", store, f"expected the episode's Zarr store ({STORE_FORMAT}), found no such folder")
        return False
    try:
        root = reader.root
    except DynarendError as err:
        report.error("manifest", store, str(err).removeprefix(f"{store}: "))
        return False
    ok = True
    attr_count = root.attrs.get("frame_count")
    if attr_count is not None and attr_count != m.frame_count:
        report.error("frame_counts", store, f"attribute 'frame_count' is {attr_count}, episode.json has "
                     f"{m.frame_count}")
    expected = _expected_arrays(m)
    for key, (shape, dtypes, named_by) in expected.items():
        try:
            arr = root[key]
        except KeyError:
            report.error("files", store / key, f"missing array {key!r} (named by {named_by} in episode.json)")
            ok = False
            continue
        if not hasattr(arr, "shape"):
            report.error("files", store / key, f"expected an array at {key!r}, found a group")
            ok = False
            continue
        found = tuple(int(s) for s in arr.shape)
        dtype = str(np.dtype(arr.dtype))
        if found[:1] != shape[:1]:
            report.error("frame_counts", store / key, f"expected {shape[0]} frames (episode.json frame_count), "
                         f"found {found[0] if found else 'a scalar'} (shape {found})")
            ok = False
        elif found != shape:
            report.error("frame_counts", store / key, f"expected shape {shape} ({named_by} and the calibration), "
                         f"found {found}")
            ok = False
        if dtype not in dtypes:
            report.error("files", store / key, f"expected dtype {' or '.join(dtypes)}, found {dtype}")
            ok = False
        try:
            written, total = int(arr.nchunks_initialized), int(arr.nchunks)
        except Exception:  # an unreadable listing: the reads below fail and say so
            written = total = 0
        if written < total:
            report.error("files", store / key, f"expected {total} chunks written, found {written}: "
                         f"{total - written} chunk(s) missing (they would read as zeros)")
            ok = False
    # every other array must also have one row per frame
    try:
        members = list(root.members(max_depth=None))
    except Exception:
        members = []
    for name, obj in members:
        if name in expected or not hasattr(obj, "shape"):
            continue
        shape = tuple(int(s) for s in obj.shape)
        if not shape or shape[0] != m.frame_count:
            report.error("frame_counts", store / name, f"expected {m.frame_count} frames (episode.json "
                         f"frame_count) as its first dimension, found shape {shape}")
    return ok


def _check_rotations(
    reader: EpisodeReader, report: ValidationReport, cfg: ValidateConfig, state: Mapping[str, np.ndarray]
) -> None:
    """Check fixed and per-frame camera poses are rigid and end-effector quaternions have unit norm."""
    m = reader.manifest
    store = reader.path / m.store
    report.ran("rotations")
    for name, cam in m.cameras.items():
        if cam.T_base_cam is not None:
            idx, worst = _bad_transforms(np.asarray(cam.T_base_cam, dtype=np.float64)[None], cfg.rotation_tol)
            if idx.size:
                report.error("rotations", reader.path / EpisodeManifest.FILENAME,
                             f"cameras.{name}.T_base_cam: expected a rigid transform, found {worst}")
        if cam.poses_key is not None:
            try:
                P = np.asarray(reader.root[cam.poses_key][...], dtype=np.float64)
            except Exception:
                continue  # reported by the store check
            if P.ndim != 3 or P.shape[1:] != (4, 4):
                continue
            idx, worst = _bad_transforms(P, cfg.rotation_tol)
            if idx.size:
                report.error("rotations", store / cam.poses_key,
                             f"camera {name!r}: frames {_frames_text(idx)} are not rigid transforms: expected "
                             f"R^T R = I and det R = +1 within {cfg.rotation_tol:g}, found {worst}")
    ee = state.get("ee_pose")
    if ee is not None and ee.ndim == 2 and ee.shape[1] == 7:
        rows = np.isfinite(ee).all(axis=1)
        norm = np.linalg.norm(ee[:, 3:], axis=1)
        bad = np.flatnonzero(rows & (np.abs(norm - 1.0) > cfg.quaternion_tol))
        if bad.size:
            report.error("rotations", store / "state/ee_pose",
                         f"frames {_frames_text(bad)}: expected unit quaternions (xyzw), found norms up to "
                         f"{np.abs(norm[bad] - 1).max() + 1:.4g}")


def _check_timestamps(
    reader: EpisodeReader, report: ValidationReport, cfg: ValidateConfig, state: Mapping[str, np.ndarray]
) -> None:
    """Check frame times increase strictly, at about ``frame_rate_hz``."""
    t = state.get("t_ns")
    report.ran("timestamps")
    if t is None or t.ndim != 1 or t.size < 2:
        return
    where = reader.path / reader.manifest.store / "state/t_ns"
    d = np.diff(t.astype(np.int64))
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        report.error("timestamps", where, f"expected strictly increasing frame times, found frames "
                     f"{_frames_text(bad + 1)} not after their predecessor")
        return
    period = float(np.median(np.asarray(d, dtype=np.float64))) / 1e9
    nominal = 1.0 / reader.manifest.frame_rate_hz
    if abs(period - nominal) > cfg.frame_period_tol * nominal:
        report.warning("timestamps", where, f"median frame period {period * 1e3:.2f} ms, expected "
                       f"{nominal * 1e3:.2f} ms (frame_rate_hz {reader.manifest.frame_rate_hz:g}) within "
                       f"{cfg.frame_period_tol:.0%}")


def _nominal_frames(reader: EpisodeReader, state: Mapping[str, np.ndarray]) -> int:
    """Return the frames the episode's time span holds at ``frame_rate_hz`` (``frame_count`` when unknown)."""
    t = state.get("t_ns")
    m = reader.manifest
    if t is None or t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
        return m.frame_count
    return max(m.frame_count, round((int(t[-1]) - int(t[0])) / 1e9 * m.frame_rate_hz) + 1)


def _check_sync(
    reader: EpisodeReader, report: ValidationReport, cfg: ValidateConfig, state: Mapping[str, np.ndarray]
) -> None:
    """Check each stream's sync report (largest offset, drops, clock offset) and frames missing from the span."""
    m = reader.manifest
    where = reader.path / EpisodeManifest.FILENAME
    report.ran("sync")
    period_ms = 1000.0 / m.frame_rate_hz
    nominal = _nominal_frames(reader, state)
    missing = 1.0 - m.frame_count / nominal if nominal else 0.0
    if missing > cfg.max_drop_fraction:
        report.warning("sync", where, f"{m.frame_count} frames where {nominal} fit the episode's time span at "
                       f"{m.frame_rate_hz:g} Hz: {missing:.0%} missing, expected at most {cfg.max_drop_fraction:.0%}")
    for stream, s in m.sync.items():
        limit = cfg.max_offset_period_fraction * period_ms
        if s.max_offset_ms > limit:
            report.warning("sync", where, f"stream {stream}: max offset {s.max_offset_ms:.1f} ms, expected at most "
                           f"{limit:.1f} ms ({cfg.max_offset_period_fraction:g} of the {period_ms:.1f} ms frame "
                           f"period)")
        # a stream much faster than the frames (robot state) leaves messages out by design
        if s.seen and s.seen <= 1.5 * nominal and s.dropped / s.seen > cfg.max_drop_fraction:
            report.warning("sync", where, f"stream {stream}: {s.dropped} of {s.seen} messages dropped "
                           f"({s.dropped / s.seen:.0%}), expected at most {cfg.max_drop_fraction:.0%}")
        if abs(s.clock_offset_ms) > cfg.max_clock_offset_ms:
            report.warning("sync", where, f"stream {stream}: clock offset {s.clock_offset_ms:+.1f} ms, expected "
                           f"within +-{cfg.max_clock_offset_ms:g} ms (ingest --clock-offsets correct fixes it)")
        if s.kept + s.dropped != s.seen:
            report.warning("sync", where, f"stream {stream}: kept {s.kept} + dropped {s.dropped} != seen {s.seen}")


def _check_keyframes(
    ep_dir: Path, m: EpisodeManifest, report: ValidationReport, cfg: ValidateConfig, *, required: bool
) -> list[int] | None:
    """Check ``keyframes.json``: loads, frame count, number of keyframes in range. Returns the keyframes."""
    path = ep_dir / KeyframesManifest.FILENAME
    report.ran("keyframes")
    if not path.is_file():
        if required:
            report.error("files", path, "dataset.json records the keyframe stage, but this episode has no "
                         "keyframes.json")
        else:
            report.info("keyframes", path, "no keyframes.json (dynarend keyframe has not run)")
        return None
    kf: KeyframesManifest | None = _load(KeyframesManifest, path, report)
    if kf is None:
        return None
    if kf.frame_count != m.frame_count:
        report.error("frame_counts", path, f"frame_count: expected {m.frame_count} (episode.json), found "
                     f"{kf.frame_count}")
    n = len(kf.keyframes)
    if kf.frame_count == 1 and n == 1:
        report.info("keyframes", path, "one frame: it is the episode's only keyframe")
    elif not cfg.keyframes_min <= n <= cfg.keyframes_max:
        report.warning("keyframes", path, f"{n} keyframe(s), expected {cfg.keyframes_min} to {cfg.keyframes_max} "
                       f"per episode")
    return list(kf.keyframes)


def _check_cross_camera(
    reader: EpisodeReader, report: ValidationReport, cfg: ValidateConfig, facts: _EpisodeFacts
) -> None:
    """Run :func:`cross_camera_consistency` on an episode and report pairs and flagged cameras."""
    m = reader.manifest
    where = reader.path / EpisodeManifest.FILENAME
    report.ran("cross_camera")
    try:
        res = cross_camera_consistency(reader, cfg)
    except DynarendError as err:
        report.error("cross_camera", where, f"cannot compare cameras: {err}")
        return
    if not res.pairs:
        report.info("cross_camera", where, "skipped: fewer than two cameras with depth")
        return
    for p in res.pairs:
        facts.agreement[p.name] = p.disagreement if math.isfinite(p.disagreement) else None
        if not math.isfinite(p.disagreement):
            report.info("cross_camera", where, f"{p.name}: not compared (fewer than {cfg.cross_camera_min_points} "
                        f"overlapping depth points at every frame compared)")
            continue
        report.info("cross_camera", where, f"{p.name}: median relative depth disagreement "
                    f"{p.disagreement:.3%} over frames {p.frames} ({p.points} points)")
    levels: tuple[tuple[Severity, list[str], list[PairAgreement], float], ...] = (
        ("error", res.flagged, res.ambiguous, cfg.cross_camera_error),
        ("warning", res.suspects, res.suspect_pairs, cfg.cross_camera_warning),
    )
    measured = [p for p in res.pairs if math.isfinite(p.disagreement)]
    for severity, named, unexplained, limit in levels:
        for c in named:
            cam = m.cameras[c]
            vs = ", ".join(f"{p.b if p.a == c else p.a} {p.disagreement:.2%}" for p in measured if c in (p.a, p.b))
            agree = ", ".join(f"{p.name} {p.disagreement:.2%}" for p in measured if c not in (p.a, p.b))
            what = f"cameras.{c}.T_base_cam" if cam.T_base_cam is not None else f"its poses ({cam.poses_key})"
            report.add(severity, "cross_camera", where, f"camera {c!r}: its depth disagrees with every other "
                       f"camera's ({vs}; expected at most {limit:.2%}) while the others agree ({agree}): {what} is "
                       f"likely off")
        for p in unexplained:
            if len(measured) == 1:
                hint = "one of the two extrinsics is off (a third camera would tell which)"
            elif all(q.disagreement > limit for q in measured):
                hint = "every pair disagrees, so no single camera can be named"
            else:
                hint = "each agrees with another camera: check the extrinsics of both, or their overlap"
            report.add(severity, "cross_camera", where, f"cameras {p.a!r} and {p.b!r} disagree: median relative "
                       f"depth disagreement {p.disagreement:.2%}, expected at most {limit:.2%}: {hint}")


def _check_end_effector(
    reader: EpisodeReader,
    report: ValidationReport,
    cfg: ValidateConfig,
    facts: _EpisodeFacts,
    state: Mapping[str, np.ndarray],
) -> None:
    """Check the end effector stays in the workspace and in view of a fixed camera for most frames."""
    from dynarend_data.geometry.se3 import invert, transform_points

    m = reader.manifest
    where = reader.path / m.store / "state/ee_pose"
    report.ran("end_effector")
    ee = state.get("ee_pose")
    if ee is None or ee.ndim != 2 or ee.shape[1] != 7:
        return
    rows = np.isfinite(ee[:, :3]).all(axis=1)
    if not rows.any():
        report.info("end_effector", where, "skipped: no end-effector pose recorded")
        return
    xyz = ee[rows, :3]
    inside = float(cfg.workspace.contains(xyz).mean())
    facts.ee_inside = inside
    ws = cfg.workspace
    box = f"x [{ws.x_min:g}, {ws.x_max:g}], y [{ws.y_min:g}, {ws.y_max:g}], z [{ws.z_min:g}, {ws.z_max:g}]"
    msg = f"end effector inside the workspace ({box}) in {inside:.0%} of {len(xyz)} frames"
    if inside < cfg.ee_min_inside:
        report.warning("end_effector", where, f"{msg}, expected at least {cfg.ee_min_inside:.0%}")
    else:
        report.info("end_effector", where, msg)
    fixed = [(c, cam) for c, cam in m.cameras.items() if cam.T_base_cam is not None]
    if not fixed:
        report.info("end_effector", where, "visibility skipped: no fixed camera")
        return
    seen = np.zeros(len(xyz), dtype=bool)
    for c, cam in fixed:
        K = reader.intrinsics(c)
        p = transform_points(invert(np.asarray(cam.T_base_cam, dtype=np.float64)), xyz)
        uv = K.project(p)
        ok = np.isfinite(uv).all(axis=1)
        uv = np.where(ok[:, None], uv, -10.0)
        ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= K.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= K.height - 0.5)
        seen |= ok
    visible = float(seen.mean())
    facts.ee_visible = visible
    msg = f"end effector inside the image of a fixed camera ({', '.join(c for c, _ in fixed)}) in {visible:.0%} of " \
          f"{len(xyz)} frames"
    if visible < cfg.ee_min_visible:
        report.warning("end_effector", where, f"{msg}, expected at least {cfg.ee_min_visible:.0%}")
    else:
        report.info("end_effector", where, msg)


def _check_augment(
    root: Path,
    report: ValidationReport,
    cfg: ValidateConfig,
    keyframes_of: Mapping[str, list[int]],
    episodes: set[str],
    workspace: Any = None,
    stage: Any = None,
) -> None:
    """Check ``DATASET/augment/<episode>/<keyframe>/<trajectory>/``: manifests, frames, masks, coverage, done.

    Done: every keyframe has the trajectories the recorded config asks for, each with all its files, all made by one
    config (``poses.json``'s ``config_hash`` equal to ``dataset.json``'s ``stages.augment``).

    The median mask coverage of the warped views is an error below ``cfg.coverage_error`` (0.1) and a warning below
    ``cfg.coverage_warning`` (0.3): the scene mostly lies outside the workspace the fused clouds were cropped to
    (named, from ``dataset.json``), e.g. PerAct's RLBench box on a recording made in another base frame.
    """
    from dynarend_data.pipeline.plan import AUGMENT_MARKER

    aug = root / "augment"
    marker = root.parent / AUGMENT_MARKER
    if marker.is_file() and root.name == "dataset":
        report.ran("augment")
        report.error("augment", marker, "an augment run started here and did not finish (its marker is still "
                     "there): the trajectories may be incomplete; rerun `dynarend run` to redo it")
    if not aug.is_dir():
        if stage is not None:
            report.ran("augment")
            report.error("files", aug, "dataset.json records the augment stage, but there is no augment folder")
        return
    report.ran("augment")
    if stage is None:  # a first augment run that was interrupted, or trajectories made by hand: warnings
        report.warning("augment", root / DatasetManifest.FILENAME, "an augment folder, but dataset.json records no "
                       "augment stage (written when a run finishes): an interrupted augment run, unless the "
                       "trajectories were made by other means; rerun `dynarend augment`")
    coverage: list[float] = []
    trajectories = views = 0
    made: dict[Path, AugmentTrajectory] = {}
    for ep_dir in sorted(p for p in aug.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if ep_dir.name not in episodes:
            report.error("augment", ep_dir, f"augment folder for episode {ep_dir.name!r}, which the dataset lacks")
        for kf_dir in sorted(p for p in ep_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if not re.fullmatch(r"[0-9]{6}", kf_dir.name):
                report.warning("augment", kf_dir, "expected a keyframe folder named NNNNNN, found another name")
                continue
            kfs = keyframes_of.get(ep_dir.name)
            if kfs is not None and int(kf_dir.name) not in kfs:
                report.error("augment", kf_dir, f"keyframe {int(kf_dir.name)} is not a keyframe of the episode "
                             f"({kfs})")
            for tr_dir in sorted(p for p in kf_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
                n, cov, tr = _check_trajectory(tr_dir, ep_dir.name, int(kf_dir.name), report)
                if tr is not None:
                    made[tr_dir] = tr
                if n:
                    trajectories += 1
                    views += n
                coverage += cov
    _check_augment_done(aug, root / DatasetManifest.FILENAME, report, keyframes_of, made, stage)
    report.summary["augment_trajectories"] = trajectories
    report.summary["augment_views"] = views
    report.series.setdefault("mask_coverage", []).extend(coverage)
    if coverage:
        report.summary["mask_coverage"] = _stats(coverage)
        _check_coverage(aug, float(np.median(coverage)), len(coverage), cfg, workspace, report)


def _check_augment_done(
    aug: Path,
    manifest: Path,
    report: ValidationReport,
    keyframes_of: Mapping[str, list[int]],
    made: Mapping[Path, AugmentTrajectory],
    stage: Any,
) -> None:
    """Every keyframe has its trajectories 00..T-1 with ``F`` poses, all of one config (done means done).

    ``T``, ``F`` and the config hash are those ``dataset.json``'s ``stages.augment.settings`` records. A dataset
    written before they were recorded (or merged by ``dynarend run``) names none: then ``T`` is the most trajectories
    a keyframe has (said so), and the config must be one per episode (recordings merged by a run may each have fitted
    their own workspace, which is part of the hash).
    """
    settings = dict(stage.settings) if stage is not None else {}
    want_t = settings.get("trajectories")
    want_f = settings.get("frames")
    want_hash = settings.get("warp_hash")
    want_t = want_t if isinstance(want_t, int) and not isinstance(want_t, bool) and want_t > 0 else None
    want_f = want_f if isinstance(want_f, int) and not isinstance(want_f, bool) and want_f > 0 else None
    want_hash = want_hash if isinstance(want_hash, str) and want_hash else None
    if want_t is not None:
        count, source = want_t, f"dataset.json's augment config asks for {want_t}"
    else:
        found = [tr.trajectory + 1 for tr in made.values()]
        count = max(found, default=1)
        source = (f"{count}, the most a keyframe has (dataset.json records no trajectory count, so fewer elsewhere "
                  "cannot be told from a smaller config)")
    level: Severity = "error" if stage is not None else "warning"  # no record: the run did not finish (said once)
    for episode, kfs in sorted(keyframes_of.items()):
        for k in kfs:
            kf_dir = aug / episode / f"{k:06d}"
            if not kf_dir.is_dir():
                report.add(level, "augment", kf_dir, f"episode {episode!r} keyframe {k}: no augment folder, "
                           f"expected {count} trajectories ({source})")
                continue
            missing = [t for t in range(count) if (kf_dir / f"{t:02d}") not in made]
            if missing:
                shown = ", ".join(f"{t:02d}" for t in missing[:8]) + ("..." if len(missing) > 8 else "")
                report.add(level, "augment", kf_dir / f"{missing[0]:02d}", f"episode {episode!r} keyframe {k}: "
                           f"trajectories [{shown}] missing or incomplete, expected {count} ({source})")
    for tr_dir, tr in sorted(made.items()):
        path = tr_dir / AugmentTrajectory.FILENAME
        if want_f is not None and len(tr.poses) != want_f:
            report.error("augment", path, f"{len(tr.poses)} poses, dataset.json's augment config asks for {want_f} "
                         "frames per trajectory (made by another augment config)")
        if want_hash is not None and tr.config_hash != want_hash:
            report.error("augment", path, f"config_hash {tr.config_hash[:12] or '(none)'}... differs from "
                         f"dataset.json's augment stage ({want_hash[:12]}...): made by another augment config, so the "
                         "dataset mixes configs; rerun `dynarend augment DATASET --overwrite`")
    if want_hash is None:
        by_episode: dict[str, dict[str, list[Path]]] = {}
        for tr_dir, tr in made.items():
            by_episode.setdefault(tr.episode, {}).setdefault(tr.config_hash, []).append(tr_dir)
        for episode, hashes in sorted(by_episode.items()):
            if len(hashes) < 2:
                continue
            common = max(hashes, key=lambda h: len(hashes[h]))
            for h, dirs in sorted(hashes.items()):
                if h == common:
                    continue
                for d in sorted(dirs):
                    report.error("augment", d / AugmentTrajectory.FILENAME, f"config_hash {h[:12] or '(none)'}... "
                                 f"differs from the {len(hashes[common])} other trajectories of episode {episode!r} "
                                 f"({common[:12]}...): the episode mixes augment configs; rerun `dynarend augment "
                                 "DATASET --overwrite`")


def _check_coverage(where: Path, median: float, views: int, cfg: ValidateConfig, workspace: Any,
                    report: ValidationReport) -> None:
    """Median mask coverage of the augment views against the warning and error levels, naming the workspace."""
    if workspace is not None:
        lo, hi = workspace.lower, workspace.upper
        box = (f"x [{lo[0]:g}, {hi[0]:g}], y [{lo[1]:g}, {hi[1]:g}], z [{lo[2]:g}, {hi[2]:g}] m "
               f"({workspace.setting} -> {workspace.resolved})")
    else:
        box = "x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6] m (PerAct's box: dataset.json records no workspace)"
    msg = f"median mask coverage {median:.2f} over {views} augment views, cropped to the workspace {box}"
    hint = ("most of the scene lies outside the workspace: rerun `dynarend augment DATASET --workspace auto` (fitted "
            "to the scene) or give bounds --workspace x0,y0,z0,x1,y1,z1 (base frame, metres)")
    if median < cfg.coverage_error:
        report.error("augment", where, f"{msg}, expected at least {cfg.coverage_warning:g}: {hint}")
    elif median < cfg.coverage_warning:
        report.warning("augment", where, f"{msg}, expected at least {cfg.coverage_warning:g}: {hint}")
    else:
        report.info("augment", where, msg)


def _read_png(path: Path) -> np.ndarray | None:
    """Read a PNG unchanged (None when unreadable)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return None if img is None else np.asarray(img)


def _check_trajectory(
    tr_dir: Path, episode: str, keyframe: int, report: ValidationReport
) -> tuple[int, list[float], AugmentTrajectory | None]:
    """Check one trajectory folder; return its number of views, their mask coverage and its ``poses.json``.

    The manifest is None when the trajectory lacks a file or its manifest is unusable.
    """
    path = tr_dir / AugmentTrajectory.FILENAME
    if not path.is_file():
        report.error("augment", tr_dir, "no poses.json (written last): an interrupted augment run")
        return 0, [], None
    tr: AugmentTrajectory | None = _load(AugmentTrajectory, path, report)
    if tr is None:
        return 0, [], None
    complete = True
    if tr.episode != episode or tr.keyframe != keyframe:
        report.error("augment", path, f"expected episode {episode!r} keyframe {keyframe} (its folder), found "
                     f"episode {tr.episode!r} keyframe {tr.keyframe}")
    F = len(tr.poses)
    coverage: list[float] = []
    for kind in ("rgb", "depth", "mask"):
        missing = [i for i in range(F) if not (tr_dir / "warp" / kind / f"{i:02d}.png").is_file()]
        if missing:
            complete = False
            report.error("files", tr_dir / "warp" / kind / f"{missing[0]:02d}.png", f"expected {F} frames "
                         f"00..{F - 1:02d}.png (poses.json), missing {missing[:8]}{'...' if len(missing) > 8 else ''}")
    for i in range(F):
        p = tr_dir / "warp" / "mask" / f"{i:02d}.png"
        if not p.is_file():
            continue
        mask = _read_png(p)
        if mask is None:
            report.error("augment", p, "cannot read the mask PNG")
            continue
        values = np.unique(mask)
        if not set(values.tolist()) <= {0, 255}:
            report.error("augment", p, f"expected a binary mask (0 / 255), found values {values[:6].tolist()}")
        coverage.append(float((mask > 0).mean()))
    for out in tr.outputs:
        folder = tr_dir / out.folder
        if not folder.is_dir():
            complete = False
            report.error("files", folder, f"output of {out.plugin!r} listed in poses.json, but the folder is missing")
    return F, coverage, tr if complete else None


# ======================================================================================================= records


_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.%\-/]+$")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class _Sample:
    """A sample being read from a shard."""

    prefix: str
    members: dict[str, bytes] = field(default_factory=dict)


def _iter_samples(path: Path, report: ValidationReport) -> Iterator[_Sample]:
    """Yield a shard's samples in order, recording member problems; stops (with an error) at a corrupt tar."""
    from dynarend_data.records.members import MemberGrouper, member_problem

    where = path
    current: _Sample | None = None
    grouper = MemberGrouper()
    samples = 0
    try:
        with tarfile.open(path, mode="r|") as tar:
            for info in tar:
                problem = member_problem(info.name, info.type)
                if problem is not None:  # what the reader refuses (records.members): an error, and skipped here
                    report.error("members", where, f"member {info.name!r}: {problem[1]}")
                    continue
                if not _SAFE_NAME.match(info.name):
                    report.warning("members", where, f"member {info.name!r}: characters outside "
                                   "[A-Za-z0-9_.%-/] (some tools mangle them)")
                prefix, suffix, new, grouping = grouper.add(info.name)
                if grouping is not None:
                    report.error("members", where, grouping)
                fh = tar.extractfile(info)
                data = fh.read() if fh is not None else b""
                if len(data) != info.size:
                    raise tarfile.ReadError(f"member {info.name!r} ends early ({len(data)} of {info.size} bytes)")
                if new:
                    if current is not None:
                        yield current
                    samples += 1
                    current = _Sample(prefix)
                assert current is not None
                current.members[suffix] = data
    except (tarfile.TarError, EOFError, OSError, ValueError) as err:
        complete = samples - (1 if current is not None else 0)
        report.error("shards", where, f"cannot read the tar after {complete} complete sample(s): "
                     f"{type(err).__name__}: {err}")
        return
    if current is not None:
        yield current


def _decode(sample: _Sample, report: ValidationReport, where: Path) -> dict[str, Any] | None:
    """Decode a sample's members with the reader's parser; None (with errors) when one fails.

    :func:`~dynarend_data.records.layout.decode_member` is what the training reader uses: validate rejects exactly
    what the reader rejects (a pickle-type member, an object dtype, a header declaring more bytes than the member
    holds), and never allocates what a header declares.
    """
    from dynarend_data.errors import RecordsError
    from dynarend_data.records.codecs import IMAGE_EXTENSIONS
    from dynarend_data.records.layout import PICKLE_EXTENSIONS, decode_member

    out: dict[str, Any] = {}
    ok = True
    for suffix, data in sample.members.items():
        ext = suffix.rsplit(".", 1)[-1].lower()
        if ext not in ("npy", "json") and ext not in PICKLE_EXTENSIONS and ext not in IMAGE_EXTENSIONS:
            report.warning("samples", where, f"sample {sample.prefix!r}: member {suffix!r} is neither .npy nor .json")
            continue
        try:
            # image members (layout v3) are checked as the arrays they decode to, under the field's .npy name
            out[f"{suffix.rsplit('.', 1)[0]}.npy" if ext in IMAGE_EXTENSIONS else suffix] = decode_member(
                suffix, data, where="")
        except RecordsError as err:
            why = {"npy": "does not decode with np.load(allow_pickle=False)", "json": "not valid UTF-8 JSON"}.get(
                ext, "does not decode as an image" if ext in IMAGE_EXTENSIONS else
                "refusing a pickle-type member (records never unpickle)")
            report.error("samples", where, f"sample {sample.prefix!r}: {suffix}: {why}: {err}")
            ok = False
    return out if ok else None


@dataclass(frozen=True)
class _Roles:
    """Member suffixes of the layout by role, found from the layout's shapes (robust to renamed fields)."""

    depth: tuple[str, ...]
    mask: tuple[str, ...]
    poses: tuple[str, ...]
    intrinsics: tuple[str, ...]
    quaternions: tuple[tuple[str, int], ...]  # (suffix, offset of the xyzw quaternion)


def _layout_roles() -> _Roles:
    """Return the member suffixes of depth, mask, pose, intrinsics and quaternion arrays of the sample layout."""
    from dynarend_data.records.layout import ARRAYS

    def leaf(a: Any) -> str:
        return str(a.field).rsplit(".", 1)[-1]

    views = [a for a in ARRAYS if str(a.field).split(".", 1)[0] in ("t", "k")]
    quats: list[tuple[str, int]] = []
    for a in ARRAYS:
        if a.shape == (4,) and "quat" in leaf(a):
            quats.append((f"{a.field}.npy", 0))
        elif a.shape == (7,) and "pose" in leaf(a):
            quats.append((f"{a.field}.npy", 3))
    return _Roles(
        depth=tuple(f"{a.field}.npy" for a in views if leaf(a) == "depth"),
        mask=tuple(f"{a.field}.npy" for a in views if leaf(a) == "mask"),
        poses=tuple(f"{a.field}.npy" for a in views if tuple(a.shape[-2:]) == (4, 4)),
        intrinsics=tuple(f"{a.field}.npy" for a in views if tuple(a.shape[-2:]) == (3, 3)),
        quaternions=tuple(quats),
    )


def _check_values(prefix: str, s: Mapping[str, Any], report: ValidationReport, where: Path,
                  cfg: ValidateConfig, roles: _Roles) -> list[float]:
    """Value checks beyond the layout's: finite floats, depth range, masks, poses, quaternions, K, key.

    Returns the mask coverage of each view.
    """
    from dynarend_data.records.layout import decode_prefix

    raw_meta = s.get("meta.json")
    meta: dict[str, Any] = raw_meta if isinstance(raw_meta, dict) else {}
    for suffix, arr in s.items():
        if isinstance(arr, np.ndarray) and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            report.error("samples", where, f"sample {prefix!r}: {suffix}: {int((~np.isfinite(arr)).sum())} NaN or "
                         "infinite values")
    try:
        episode, frame = decode_prefix(prefix.rsplit("/", 1)[-1])
        if meta and (meta.get("episode") != episode or meta.get("frame") != frame
                     or meta.get("key") != f"{episode}/{frame:06d}"):
            report.error("samples", where, f"sample {prefix!r}: meta.json names {meta.get('key')!r} (episode "
                         f"{meta.get('episode')!r}, frame {meta.get('frame')!r}), expected {episode}/{frame:06d}")
    except ValueError as err:
        report.error("samples", where, f"sample {prefix!r}: {err}")
    try:
        scale = float(meta.get("depth_scale", 1.0))
    except (TypeError, ValueError):
        scale = 1.0
    for suffix in roles.depth:
        depth = s.get(suffix)
        if isinstance(depth, np.ndarray) and depth.size and depth.dtype.kind in "uif":
            metres = depth.astype(np.float64) * (scale if depth.dtype.kind in "ui" else 1.0)
            finite = metres[np.isfinite(metres)]
            if finite.size and (finite.min() < 0 or finite.max() > cfg.max_depth_m):
                report.error("samples", where, f"sample {prefix!r}: {suffix}: expected depth in "
                             f"0..{cfg.max_depth_m:g} m, found {finite.min():.3g}..{finite.max():.3g} m")
    coverage: list[float] = []
    for suffix in roles.mask:
        mask = s.get(suffix)
        if isinstance(mask, np.ndarray) and mask.size:
            if not np.isin(mask, (0, 1)).all():
                values = np.unique(mask)[:6].tolist()
                report.error("samples", where, f"sample {prefix!r}: {suffix}: expected a binary mask (0 / 1), found "
                             f"values {values}")
            if mask.ndim == 3:
                coverage += [float((m > 0).mean()) for m in mask]
    for suffix in roles.poses:
        T = s.get(suffix)
        if isinstance(T, np.ndarray) and T.ndim == 3 and T.shape[1:] == (4, 4) and len(T):
            idx, worst = _bad_transforms(T, cfg.sample_rotation_tol)
            if idx.size:
                report.error("samples", where, f"sample {prefix!r}: {suffix}: views {_frames_text(idx)} are not "
                             f"rigid transforms: {worst}")
    for suffix in roles.intrinsics:
        K = s.get(suffix)
        if isinstance(K, np.ndarray) and K.ndim == 3 and K.shape[1:] == (3, 3) and len(K):
            bad = ~((K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & np.all(np.abs(K[:, 2] - [0, 0, 1]) < 1e-6, axis=1))
            if bad.any():
                report.error("samples", where, f"sample {prefix!r}: {suffix}: views "
                             f"{_frames_text(np.flatnonzero(bad))} are not pinhole intrinsics (fx, fy > 0, last row "
                             "0 0 1)")
    for suffix, offset in roles.quaternions:
        q = s.get(suffix)
        if isinstance(q, np.ndarray) and q.ndim == 1 and q.size >= offset + 4 and np.all(np.isfinite(q)):
            norm = float(np.linalg.norm(q[offset:offset + 4].astype(np.float64)))
            if abs(norm - 1.0) > cfg.sample_rotation_tol:
                report.error("samples", where, f"sample {prefix!r}: {suffix}: expected a unit quaternion (xyzw), "
                             f"found norm {norm:.4g}")
    return coverage


def check_records(root: Path, report: ValidationReport, cfg: ValidateConfig) -> None:
    """Run every records check on ``root`` (a folder with ``index.json``), appending to ``report``."""
    from dynarend_data.records.layout import LAYOUT_VERSION, check_sample

    root = Path(root)
    report.ran("manifest")
    index: RecordsIndex | None = _load(RecordsIndex, root / RecordsIndex.FILENAME, report)
    present = sorted(p.name for p in root.glob("shard-*.tar"))
    report.ran("shards")
    if index is not None:
        names = [s.name for s in index.shards]
        if len(set(names)) != len(names):
            report.error("manifest", root / RecordsIndex.FILENAME, "shards listed more than once")
        total = sum(s.samples for s in index.shards)
        if total != index.total_samples:
            report.error("shards", root / RecordsIndex.FILENAME, f"total_samples is {index.total_samples}, the "
                         f"shards' sample counts add up to {total}")
        if index.sample_layout_version > LAYOUT_VERSION:
            report.error("manifest", root / RecordsIndex.FILENAME, f"sample_layout_version "
                         f"{index.sample_layout_version} is newer than the {LAYOUT_VERSION} this version reads: "
                         "upgrade dynarend-data")
        entries = {s.name: s for s in index.shards}
        for name in present:
            if name not in entries:
                report.warning("shards", root / name, "shard not listed in index.json (readers ignore it)")
        shard_names = names
    else:
        entries = {}
        shard_names = present
    for p in sorted(root.glob(".*")):
        report.warning("files", p, "temporary file or folder of an interrupted build")
    roles = _layout_roles()
    keys: dict[str, str] = {}
    coverage: list[float] = []
    keyframes: dict[str, set[int]] = {}
    samples_total = bytes_total = 0
    decoded_total = augment_views = 0
    for name in track(shard_names, "checking shards"):
        path = root / name
        entry = entries.get(name)
        if not path.is_file():
            report.error("shards", path, f"shard {name} listed in index.json is missing")
            continue
        size = path.stat().st_size
        bytes_total += size
        if entry is not None:
            if size != entry.bytes:
                report.error("shards", path, f"shard {name}: expected {entry.bytes} bytes (index.json), found {size}"
                             f"{' (truncated)' if size < entry.bytes else ''}")
            if entry.sample_offsets is not None:  # what the reader checks before it allocates from them
                from dynarend_data.records.layout import check_sample_offsets

                problem = check_sample_offsets(entry.sample_offsets, entry.samples, size)
                if problem is not None:
                    report.error("shards", path, f"shard {name}: index.json's {problem}")
            digest = _sha256(path)
            if digest != entry.sha256:
                report.error("shards", path, f"shard {name}: sha256 {digest[:16]}... differs from index.json's "
                             f"{entry.sha256[:16]}...: the shard was modified or corrupted")
        count = 0
        for sample in _iter_samples(path, report):
            count += 1
            if sample.prefix in keys:
                report.error("samples", path, f"sample {sample.prefix!r} also in {keys[sample.prefix]}")
            keys.setdefault(sample.prefix, name)
            if cfg.max_samples_per_shard is not None and count > cfg.max_samples_per_shard:
                continue
            decoded = _decode(sample, report, path)
            if decoded is None:
                continue
            decoded_total += 1
            for problem in check_sample(decoded):
                report.error("samples", path, f"sample {sample.prefix!r}: {problem}" if problem.startswith("meta.json")
                             else problem)
            coverage += _check_values(sample.prefix, decoded, report, path, cfg, roles)
            meta = decoded.get("meta.json")
            if isinstance(meta, dict) and isinstance(meta.get("k_views"), list):
                augment_views += sum(1 for v in meta["k_views"] if isinstance(v, dict) and v.get("trajectory")
                                     is not None)
            if isinstance(meta, dict) and isinstance(meta.get("next_keyframe"), int):
                keyframes.setdefault(str(meta.get("episode")), set()).add(int(meta["next_keyframe"]))
        samples_total += count
        if entry is not None and count != entry.samples:
            report.error("shards", path, f"shard {name}: expected {entry.samples} samples (index.json), found {count}")
    report.ran("members")
    report.ran("samples")
    if index is not None:
        beside = next((p for p in (root.parent / DatasetManifest.FILENAME,
                                   root.parent / "dataset" / DatasetManifest.FILENAME) if p.is_file()), None)
        _check_records_views(root / RecordsIndex.FILENAME, (augment_views, decoded_total), beside, report)
    report.summary["augment_views"] = augment_views
    report.summary["shards"] = len(shard_names)
    report.summary["samples"] = samples_total
    report.summary["samples_decoded"] = decoded_total
    report.summary["bytes"] = bytes_total
    if samples_total:
        report.summary["bytes_per_sample"] = bytes_total / samples_total
    if keyframes:
        report.summary["episodes"] = len(keyframes)
        counts = [len(v) for v in keyframes.values()]
        report.summary["keyframes_per_episode"] = _stats(counts)
        report.series["keyframes_per_episode"] = [float(n) for n in counts]
    report.series["mask_coverage"] = coverage
    if coverage:
        report.summary["mask_coverage"] = _stats(coverage)
