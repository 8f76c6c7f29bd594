"""The dataset checks of ``dynarend validate``: manifests, files, frame counts, geometry, timing, keyframes, augment.

Every check appends findings to a :class:`~dynarend_data.validate.report.ValidationReport` and reads only: Zarr
stores are opened read-only, shards are read as bytes, nothing is written into the validated folder.

Dataset checks (``DATASET/`` with ``dataset.json``; the geometry maths: :mod:`.geometry_checks`):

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

The thresholds are fields of :class:`~dynarend_data.validate.config.ValidateConfig`.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.errors import DynarendError
from dynarend_data.formats import (
    AugmentTrajectory,
    DatasetManifest,
    EpisodeManifest,
    KeyframesManifest,
    RecordsIndex,
)
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.progress import track
from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.geometry_checks import (
    PairAgreement,
    _bad_transforms,
    _frames_text,
    cross_camera_consistency,
)
from dynarend_data.validate.records_checks import _check_records_views
from dynarend_data.validate.report import Severity, ValidationReport, load_manifest, summary_stats

if TYPE_CHECKING:
    from dynarend_data.dataset.episodes import EpisodeReader

__all__ = ["check_dataset"]


def check_dataset(root: Path, report: ValidationReport, cfg: ValidateConfig) -> None:
    """Run every dataset check on ``root`` (a folder with ``dataset.json``), appending to ``report``."""
    from dynarend_data.dataset.episodes import list_episodes

    root = Path(root)
    report.ran("manifest")
    ds = load_manifest(DatasetManifest, root / DatasetManifest.FILENAME, report)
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
        report.summary["keyframes_per_episode"] = summary_stats(keyframe_counts)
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


def _try_episode_manifest(ep_dir: Path) -> EpisodeManifest | None:
    try:
        return EpisodeManifest.load(ep_dir / EpisodeManifest.FILENAME)
    except DynarendError:
        return None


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
    m: EpisodeManifest | None = load_manifest(EpisodeManifest, mpath, report)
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
        if abs(s.clock_offset_ms) > cfg.max_clock_offset_ms and not s.clock_offset_corrected:
            head = (f"stream {stream}: clock offset {s.clock_offset_ms:+.1f} ms (from log time - header stamp, "
                    f"against the reference camera), expected within +-{cfg.max_clock_offset_ms:g} ms")
            if s.kind == "state":  # --clock-offsets correct shifts images only; the estimate includes latency
                report.warning("sync", where, f"{head}. Robot state keeps its stamps (--clock-offsets correct shifts "
                               f"images only), and the estimate cannot tell a clock offset from images arriving "
                               f"later than the robot state: if the robot's stamps come from another clock than the "
                               f"cameras', synchronise the clocks (chrony, PTP); if not, nothing is wrong")
            else:
                report.warning("sync", where, f"{head} (ingest --clock-offsets correct subtracts it before matching)")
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
    kf: KeyframesManifest | None = load_manifest(KeyframesManifest, path, report)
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
        report.summary["mask_coverage"] = summary_stats(coverage)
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
    tr: AugmentTrajectory | None = load_manifest(AugmentTrajectory, path, report)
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
