"""Write the episode store: ``DATASET/episodes/<id>/`` with ``episode.zarr/`` and ``episode.json``.

:func:`write_episode` streams a :class:`~dynarend_data.ingest.types.SourceEpisode` into a Zarr v3 store, one frame
per image chunk inside a few shard files, and writes the manifest last, all inside a temporary sibling folder renamed
into place at the end, so a reader never sees a half-written episode. The reader lives in the dataset layer
(:mod:`dynarend_data.dataset.episodes`: :class:`EpisodeReader`, :func:`list_episodes`, :func:`select_episodes`);
nothing here reads.

On-disk layout of ``episode.zarr`` (group attributes ``format = "dynarend.episode_store"``, ``format_version = 2``,
``depth_scale``, ``frame_count``, ``depth_overflow_px``):

* ``rgb/<cam>``: (T, H, W, 3) uint8, one chunk (1, H, W, 3) per frame, inside Zarr v3 shards of up to
  :data:`SHARD_FRAMES` frames (one file ``c/<s>/0/0/0`` per shard), each chunk zstd (level 3) + crc32c.
* ``depth/<cam>``: (T, H, W) uint16 = round(metres / depth_scale), 0 = no measurement, chunked and sharded the same
  way (cameras with depth only).
* ``poses/<cam>``: (T, 4, 4) float64 ``T_base_cam`` per frame (moving cameras only), one chunk.
* ``state/t_ns`` (T,) int64; ``state/ee_pose`` (T, 7) float64 xyz + quat xyzw in the base frame (NaN rows where the
  source had none); ``state/gripper_open`` (T,) uint8, 1 open, 0 closed, 255 unknown; ``state/joint_pos`` and
  ``state/joint_vel`` (T, J) float64 (only when the source has joints; NaN velocity rows where it had none).
  State arrays are one chunk each (zstd).

So an episode has a few files per camera (its two ``zarr.json`` and one shard per array up to 512 frames), not one
per frame, and any frame still reads alone (the shard's index, then that frame's byte range). Shards are streamed
to disk frame by frame (:class:`_ShardWriter`), so memory stays bounded by a few batches of frames, not a shard.
Every chunk ends with its crc32c (Zarr's ``crc32c`` codec), and each shard's index carries its own, so damage is
found on read or by :meth:`EpisodeReader.verify_chunks` without decoding.

Stores of ``format_version`` 1 (unsharded: one file per frame chunk, blosc lz4 + bitshuffle, with or without the
crc32c) are read as they are.

Zarr is imported inside the functions that need it, so importing this module is cheap.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Mapping
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.dataset.depth import UNITS_MAX, to_units
from dynarend_data.dataset.episodes import NO_CHUNK
from dynarend_data.dataset.layout import GRIPPER_UNKNOWN, STORE_FORMAT, STORE_NAME, STORE_VERSION
from dynarend_data.errors import IngestError
from dynarend_data.formats.common import CameraCalibration
from dynarend_data.formats.episode import (
    DepthToColor,
    EpisodeCamera,
    EpisodeManifest,
    EpisodeRobot,
    EpisodeSource,
    StreamSync,
)
from dynarend_data.ingest.types import CameraInfo, SourceEpisode, SyncedFrame
from dynarend_data.io import atomic_output
from dynarend_data.progress import track

__all__ = ["SHARD_FRAMES", "write_episode"]

log = logging.getLogger(__name__)

_DEPTH_MAX = UNITS_MAX
_QUEUE_BATCHES = 2
_ZSTD_LEVEL = 3
#: Frames per image shard (one file): an episode up to this long has one shard file per image array.
SHARD_FRAMES = 512
_NO_CHUNK = NO_CHUNK  # a shard index entry of a chunk that is not there (Zarr's sharding spec)


# ---------------------------------------------------------------------------------------------------- writing


def _image_codec() -> list[Any]:
    """Return the codecs of each frame chunk inside an image shard: zstd level 3, then crc32c.

    Measured on the demo's front camera (301 frames 320x240, ``benchmarks/bench_store.py``): plain zstd 3 is
    within 1.1x of the smallest lossless blosc-zstd setting on RGB (shuffling does nothing to uint8; bitshuffle
    doubles the size) and the smallest of all on uint16 depth, and compresses RGB faster than blosc-zstd at that
    size. The crc32c (Zarr's own ``crc32c`` codec, 4 bytes at the end of each chunk inside the shard) makes a
    damaged chunk an error on read and lets :meth:`EpisodeReader.verify_chunks` check a store without decoding.
    """
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=_ZSTD_LEVEL), Crc32cCodec()]


def _state_codec() -> list[Any]:
    """Return the codecs of the small arrays (state, per-frame poses): zstd (Zarr's default), then crc32c."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=0), Crc32cCodec()]


def _check_id(episode_id: str) -> None:
    """Refuse an episode id that is not a plain, visible folder name."""
    if not episode_id or episode_id in (".", "..") or episode_id.startswith(".") or any(c in episode_id for c in "/\\"):
        raise IngestError(
            f"episode_id: expected a plain folder name (no '/', '\\', not starting with '.'), found {episode_id!r}"
        )


@dataclass
class _Batch:
    """Frames ``start .. start + n`` of every image array, filled by the caller and written by the writer thread."""

    start: int
    n: int
    arrays: dict[str, np.ndarray]


@dataclass
class _Layout:
    """The image arrays of the episode (key -> per-frame shape and dtype)."""

    cameras: list[CameraInfo]
    frame_count: int
    joints: int
    image_shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    image_dtypes: dict[str, type] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for cam in self.cameras:
            H, W = cam.intrinsics.height, cam.intrinsics.width
            self.image_shapes[f"rgb/{cam.name}"] = (H, W, 3)
            self.image_dtypes[f"rgb/{cam.name}"] = np.uint8
            if cam.has_depth:
                self.image_shapes[f"depth/{cam.name}"] = (H, W)
                self.image_dtypes[f"depth/{cam.name}"] = np.uint16

    def new_batch(self, start: int, n: int, reuse: _Batch | None = None) -> _Batch:
        """The buffers of one batch of ``n`` frames starting at frame ``start``: ``reuse``'s when it has ``n`` frames.

        Reusing a written batch's buffers matters: a fresh multi-MB ``np.empty`` is a new mapping that the kernel
        zero-fills page by page on the first write, a second pass over every frame's bytes.
        """
        if reuse is not None and reuse.n == n:
            return _Batch(start, n, reuse.arrays)
        arrays: dict[str, np.ndarray] = {
            k: np.empty((n, *s), dtype=self.image_dtypes[k]) for k, s in self.image_shapes.items()
        }
        return _Batch(start, n, arrays)


class _Writer:
    """A background thread that writes batches to the Zarr arrays, one slice assignment per array per batch.

    The queue is bounded (``_QUEUE_BATCHES`` batches), so the caller blocks when it decodes faster than the writer
    compresses, and memory stays bounded. After an error the thread keeps draining the queue (so the caller never
    blocks forever) and the caller re-raises it at its next :meth:`put` or at :meth:`finish`.
    """

    def __init__(self, arrays: Mapping[str, Any], store: Path) -> None:
        self._arrays = arrays
        self._store = store
        self._queue: queue.Queue[_Batch | None] = queue.Queue(maxsize=_QUEUE_BATCHES)
        self._written: queue.SimpleQueue[_Batch] = queue.SimpleQueue()  # batches whose buffers may be refilled
        self._cancel = threading.Event()
        self.error: BaseException | None = None
        self._failed_key = ""
        self._thread = threading.Thread(target=self._run, name="episode-store-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            batch = self._queue.get()
            if batch is None:
                return
            if self.error is not None or self._cancel.is_set():
                continue
            key = ""
            try:
                s, e = batch.start, batch.start + batch.n
                for key, data in batch.arrays.items():
                    self._arrays[key][s:e] = data  # synchronous: the buffers are free once it returns
            except BaseException as err:
                self.error = err
                self._failed_key = key
            else:
                self._written.put(batch)

    def written_batch(self) -> _Batch | None:
        """A batch already written (its buffers free to refill), or None when none is yet."""
        try:
            return self._written.get_nowait()
        except queue.Empty:
            return None

    def _raise(self) -> None:
        err = self.error
        if err is None:
            return
        raise IngestError(f"{self._store}: writing array {self._failed_key!r}: {type(err).__name__}: {err}") from err

    def put(self, batch: _Batch) -> None:
        """Hand a batch to the writer (blocks while the queue is full); raises the writer's error if it failed."""
        self._raise()
        self._queue.put(batch)

    def finish(self) -> None:
        """Wait until every batch is written; raises the writer's error if it failed."""
        self._queue.put(None)
        self._thread.join()
        self._raise()

    def abort(self) -> None:
        """Stop the writer without writing what is still queued, and wait for it (safe to call after finish)."""
        self._cancel.set()
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()


class _ShardWriter:
    """Stream the frames of one image array into its Zarr v3 shard files, each frame one chunk, appended in order.

    Zarr itself rewrites a whole shard on every partial write (it reads the shard, merges, writes it back), so a
    shard written batch by batch would cost O(shard^2) bytes, or a whole shard of frames held in memory. This writes
    what Zarr's sharding codec writes, streamed: each frame's chunk (the array's inner codecs: bytes, zstd, crc32c)
    appended to the open shard file as it arrives, and, when the shard's last frame is in, the index (``(offset,
    nbytes)`` uint64 little-endian per chunk, then its crc32c: the codec's default ``index_codecs``) at the end.
    Memory: one batch of encoded frames; Zarr reads the result like any sharded array.
    """

    def __init__(self, arr: Any, store_path: Path, pool: Executor | None = None) -> None:
        import google_crc32c
        from numcodecs import Zstd  # type: ignore[import-untyped]

        self._crc = google_crc32c.value
        self._zstd = Zstd(level=_ZSTD_LEVEL)
        self._arr = arr
        self._dir = store_path / arr.path
        self._frames = int(arr.shape[0])
        self._per_shard = int(arr.shards[0])
        self._dtype = np.dtype(arr.dtype).newbyteorder("<")
        self._rest = tuple(0 for _ in arr.shape[1:])
        self._next = 0
        self._file: Any = None
        self._index = np.full((self._per_shard, 2), _NO_CHUNK, dtype="<u8")
        self._offset = 0
        self._pool = pool

    def _encode(self, frame: np.ndarray) -> bytes:
        payload = self._zstd.encode(np.ascontiguousarray(frame, dtype=self._dtype))
        return bytes(payload) + np.uint32(self._crc(payload)).tobytes()

    def __setitem__(self, index: slice, data: np.ndarray) -> None:
        if index.start != self._next:
            raise ValueError(f"frames must be written in order: expected frame {self._next}, found {index.start}")
        # zstd releases the GIL: the frames of a batch compress on the pool's threads, written in order
        chunks = self._pool.map(self._encode, data) if self._pool is not None else map(self._encode, data)
        for chunk in chunks:
            f = self._next
            j = f % self._per_shard
            if j == 0:
                path = self._dir / self._arr.metadata.encode_chunk_key((f // self._per_shard, *self._rest))
                path.parent.mkdir(parents=True, exist_ok=True)
                self._file = open(path, "wb")  # noqa: SIM115 - closed when its last frame is in (or by close)
                self._offset = 0
                self._index.fill(_NO_CHUNK)
            self._file.write(chunk)
            self._index[j] = (self._offset, len(chunk))
            self._offset += len(chunk)
            self._next += 1
            if j == self._per_shard - 1 or self._next == self._frames:
                self._finish_shard()

    def _finish_shard(self) -> None:
        raw = self._index.reshape((self._per_shard, *(1 for _ in self._rest), 2)).tobytes()
        self._file.write(raw + np.uint32(self._crc(raw)).tobytes())
        self._file.close()
        self._file = None

    def close(self) -> None:
        """Close a shard left open by an error (its index is never written: such a store is removed anyway)."""
        if self._file is not None:
            self._file.close()
            self._file = None


def _frame_error(i: int, what: str) -> IngestError:
    return IngestError(f"frame {i}: {what}")


def _fill_frame(
    frame: SyncedFrame,
    i: int,
    j: int,
    batch: _Batch,
    layout: _Layout,
    depth_scale: float,
    overflow: dict[str, int],
    poses: dict[str, np.ndarray],
) -> None:
    """Validate frame ``i``; copy its images into row ``j`` of ``batch`` and moving-camera poses into ``poses``."""
    known = {c.name for c in layout.cameras}
    for kind, d in (("rgb", frame.rgb), ("depth", frame.depth_m), ("T_base_cam", frame.T_base_cam)):
        extra = sorted(set(d) - known)
        if extra:
            raise _frame_error(i, f"{kind} for unknown camera(s) {extra}; expected only {sorted(known)}")
    for cam in layout.cameras:
        name, H, W = cam.name, cam.intrinsics.height, cam.intrinsics.width
        rgb = frame.rgb.get(name)
        if rgb is None:
            raise _frame_error(i, f"camera {name!r}: expected an rgb image, found none (has {sorted(frame.rgb)})")
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8:
            raise _frame_error(i, f"camera {name!r}: expected rgb of dtype uint8, found {rgb.dtype}")
        if rgb.shape != (H, W, 3):
            raise _frame_error(
                i, f"camera {name!r}: expected rgb of shape ({H}, {W}, 3) from its intrinsics, found {rgb.shape}"
            )
        batch.arrays[f"rgb/{name}"][j] = rgb
        if cam.has_depth:
            depth = frame.depth_m.get(name)
            if depth is None:
                raise _frame_error(
                    i, f"camera {name!r}: expected a depth image, found none (has {sorted(frame.depth_m)})"
                )
            depth = np.asarray(depth)
            if depth.shape != (H, W):
                raise _frame_error(
                    i, f"camera {name!r}: expected depth of shape ({H}, {W}) from its intrinsics, found {depth.shape}"
                )
            if not (np.issubdtype(depth.dtype, np.floating) or np.issubdtype(depth.dtype, np.integer)):
                raise _frame_error(i, f"camera {name!r}: expected depth in metres (a real dtype), found {depth.dtype}")
            units, n_over = to_units(depth, depth_scale)
            batch.arrays[f"depth/{name}"][j] = units
            overflow[name] += n_over
        if cam.moving:
            T = frame.T_base_cam.get(name)
            if T is None:
                raise _frame_error(i, f"camera {name!r} moves: expected its T_base_cam, found none")
            T = np.asarray(T, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise _frame_error(i, f"camera {name!r}: expected a finite (4, 4) T_base_cam, found shape {T.shape}")
            poses[name][i] = T


def _state_vector(value: np.ndarray | None, n: int, what: str, i: int, required: bool) -> np.ndarray:
    """Return ``value`` as a (n,) float64 vector, NaNs when it is None and not ``required``."""
    if value is None:
        if required:
            raise _frame_error(i, f"expected {what} of shape ({n},), found none")
        return np.full(n, np.nan)
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (n,):
        raise _frame_error(i, f"expected {what} of shape ({n},), found {v.shape}")
    return v


def _rigid_pose(name: str, T: Any, deviation: float, what: str = "T_base_cam") -> tuple[Any, float]:
    """Re-orthonormalise a camera pose (or ``(T, 4, 4)`` poses) within ``se3.ORTHONORMAL_TOL``; keep its deviation.

    Returns ``(poses, deviation)``: the poses (nested lists for one, an array for many; None for None) and the larger
    of ``deviation`` and the ``max |R^T R - I|`` they had. Rotations orthonormal to float64 rounding (1e-12) keep
    their exact values. IngestError naming the camera beyond the tolerance.
    """
    if T is None:
        return None, deviation
    from dynarend_data.errors import GeometryError
    from dynarend_data.geometry.se3 import orthonormality_error, orthonormalize_transform

    given = np.asarray(T, dtype=np.float64)
    try:
        out, measured = orthonormalize_transform(given, name=what)
    except GeometryError as err:
        raise IngestError(f"camera {name!r}: {err}") from err
    exact = (orthonormality_error(given[..., :3, :3]) <= 1e-12)[..., None, None]
    out[..., :3, :3] = np.where(exact, given[..., :3, :3], out[..., :3, :3])
    return (out.tolist() if out.ndim == 2 else out), max(float(deviation), measured)


def _manifest(src: SourceEpisode, depth_scale: float, source_sha256: str) -> EpisodeManifest:
    """Build the episode manifest from the source's static facts (IngestError naming the field on bad values)."""
    from pydantic import ValidationError as PydanticValidationError

    from dynarend_data.formats.base import describe_validation_error

    cameras: dict[str, EpisodeCamera] = {}
    for cam in src.cameras:
        T, deviation = _rigid_pose(cam.name, cam.T_base_cam, cam.pose_rotation_deviation)
        try:
            calib = CameraCalibration(**cam.intrinsics.to_dict())
            cameras[cam.name] = EpisodeCamera(
                calibration=calib,
                T_base_cam=T,
                poses_key=f"poses/{cam.name}" if cam.moving else None,
                depth_scale=depth_scale,
                rgb_key=f"rgb/{cam.name}",
                depth_key=f"depth/{cam.name}" if cam.has_depth else None,
                depth_to_color=None if cam.depth_registration is None else DepthToColor(
                    source=cam.depth_registration.source, detail=cam.depth_registration.detail,
                    T_color_depth=np.asarray(cam.depth_registration.T_color_depth, dtype=np.float64).tolist()),
                pose_rotation_deviation=deviation,
            )
        except PydanticValidationError as err:
            raise IngestError(f"camera {cam.name!r}: {describe_validation_error(err)}") from err
    try:
        return EpisodeManifest(
            id=src.episode_id,
            instruction=src.instruction,
            source=EpisodeSource(path=str(src.source_path), sha256=source_sha256, kind=src.source_kind),
            frame_rate_hz=src.frame_rate_hz,
            frame_count=src.frame_count,
            keyframe_markers_ns=list(src.keyframe_markers_ns),
            cameras=cameras,
            robot=EpisodeRobot(joint_names=list(src.joint_names), base_frame=src.base_frame, ee_frame=src.ee_frame),
            sync={
                name: StreamSync(
                    seen=r.seen,
                    kept=r.kept,
                    dropped=r.dropped,
                    max_offset_ms=r.max_offset_ms,
                    median_offset_ms=r.median_offset_ms,
                    clock_offset_ms=r.clock_offset_ms,
                    kind=r.kind,
                    clock_offset_corrected=r.clock_offset_corrected,
                )
                for name, r in src.sync.items()
            },
        )
    except PydanticValidationError as err:
        raise IngestError(f"episode {src.episode_id!r}: {describe_validation_error(err)}") from err


def write_episode(
    src: SourceEpisode,
    episodes_dir: Path,
    *,
    overwrite: bool = False,
    depth_scale: float = 0.001,
    batch_frames: int = 8,
    source_sha256: str = "",
    shard_frames: int = SHARD_FRAMES,
) -> EpisodeManifest:
    """Write ``src`` as ``episodes_dir/<src.episode_id>/`` (``episode.zarr/`` then ``episode.json``), atomically.

    Frames are consumed one at a time from ``src.frames``, validated, buffered ``batch_frames`` at a time and handed
    to a background writer thread through a queue of at most two batches, so decoding (the caller's iterator) and
    compression (Zarr's codec pool, fed by the writer) overlap, and memory stays bounded by a few batches whatever
    the episode's length. Robot state, a few numbers per frame, is kept in memory and written once at the end.

    Everything is written into a temporary sibling folder (``.<id>.XXXX.partial``, made by
    :func:`dynarend_data.io.atomic_output`), the manifest last, and the folder is renamed to ``<id>`` at the end;
    on any exception (the frame iterator's included, which propagate unchanged) the folder is removed.

    Depth pixels beyond 65535 units are stored as 0; their count per camera is in the store's ``depth_overflow_px``
    attribute and, when non-zero, a line appended to ``src.warnings`` (and logged).

    Args:
        src: the episode (its ``frames`` iterator is consumed).
        episodes_dir: the dataset's ``episodes/`` folder (created when missing).
        overwrite: replace an existing ``episodes_dir/<id>``.
        depth_scale: metres per uint16 depth unit (0.001: millimetres, up to 65.535 m).
        batch_frames: frames per batch handed to the writer thread.
        source_sha256: sha256 of the recording, stored in the manifest.
        shard_frames: frames per image shard file (the last one may hold fewer).

    Returns:
        The manifest written.

    Raises:
        IngestError: the episode exists and ``overwrite`` is false; a frame is missing a camera's image, has an image
            of the wrong shape or dtype, a non-increasing ``t_ns``; the iterator yields more or fewer frames than
            ``src.frame_count``; writing failed.
    """
    import zarr

    episodes_dir = Path(episodes_dir)
    _check_id(src.episode_id)
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise IngestError(f"depth_scale: expected a finite positive number of metres per unit, found {depth_scale!r}")
    if batch_frames < 1:
        raise IngestError(f"batch_frames: expected a positive integer, found {batch_frames!r}")
    if shard_frames < 1:
        raise IngestError(f"shard_frames: expected a positive integer, found {shard_frames!r}")
    if src.frame_count < 1:
        raise IngestError(
            f"episode {src.episode_id!r}: expected at least one frame, found frame_count {src.frame_count}"
        )
    names = [c.name for c in src.cameras]
    if len(set(names)) != len(names):
        raise IngestError(f"episode {src.episode_id!r}: expected unique camera names, found {names}")
    target = episodes_dir / src.episode_id
    if target.exists() and not overwrite:
        raise IngestError(f"{target} exists (pass overwrite=True to replace it)")
    manifest = _manifest(src, depth_scale, source_sha256)
    T, J = src.frame_count, len(src.joint_names)
    layout = _Layout(list(src.cameras), T, J)

    entered = finished = False
    try:
        with atomic_output(target, overwrite=overwrite, is_dir=True) as tmp:
            entered = True
            store_path = tmp / STORE_NAME
            pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="episode-store-zstd")
            try:
                root = zarr.open_group(
                    str(store_path),
                    mode="w",
                    attributes={"format": STORE_FORMAT, "format_version": STORE_VERSION, "depth_scale": depth_scale},
                )
                arrays: dict[str, _ShardWriter] = {}
                for key, shape in layout.image_shapes.items():
                    group, name = key.split("/")
                    arr = root.require_group(group).create_array(
                        name,
                        shape=(T, *shape),
                        chunks=(1, *shape),
                        shards=(min(T, shard_frames), *shape),
                        dtype=layout.image_dtypes[key],
                        compressors=_image_codec(),
                        fill_value=0,
                    )
                    arrays[key] = _ShardWriter(arr, store_path, pool)
            except OSError as err:
                raise IngestError(f"{store_path}: creating the Zarr store failed: {err}") from err
            try:
                moving = _stream(src, layout, arrays, root, store_path, depth_scale, batch_frames)
            finally:
                for w in arrays.values():
                    w.close()
                pool.shutdown()
            if any(moving.values()):
                manifest = manifest.model_copy(update={"cameras": {
                    name: c.model_copy(update={"pose_rotation_deviation": max(c.pose_rotation_deviation,
                                                                              moving.get(name, 0.0))})
                    for name, c in manifest.cameras.items()}})
            try:
                manifest.save(tmp / EpisodeManifest.FILENAME)
            except OSError as err:
                raise IngestError(f"{tmp / EpisodeManifest.FILENAME}: writing the manifest failed: {err}") from err
            finished = True
    except OSError as err:
        if not entered:
            if isinstance(err, FileExistsError):  # a concurrent writer created it after the check above
                raise IngestError(f"{target} exists (pass overwrite=True to replace it)") from err
            raise IngestError(f"{target}: cannot create the temporary folder beside it: {err}") from err
        if not finished:  # the frame iterator's own error: not ours to wrap
            raise
        raise IngestError(f"{target}: moving the finished episode into place failed: {err}") from err
    return manifest


def _stream(
    src: SourceEpisode,
    layout: _Layout,
    arrays: Mapping[str, _ShardWriter],
    root: Any,
    store_path: Path,
    depth_scale: float,
    batch_frames: int,
) -> dict[str, float]:
    """Consume ``src.frames`` into the image arrays through the writer thread, then write poses and state.

    Returns the ``max |R^T R - I|`` of each moving camera's per-frame poses before they were re-orthonormalised.
    """
    T, J = layout.frame_count, layout.joints
    t_ns = np.zeros(T, dtype=np.int64)
    ee_pose = np.full((T, 7), np.nan)
    gripper = np.full(T, GRIPPER_UNKNOWN, dtype=np.uint8)
    joint_pos = np.zeros((T, J))
    joint_vel = np.zeros((T, J))
    poses = {c.name: np.zeros((T, 4, 4)) for c in layout.cameras if c.moving}
    overflow = {c.name: 0 for c in layout.cameras if c.has_depth}

    writer = _Writer(arrays, store_path)
    try:
        batch: _Batch | None = None
        i = 0
        for frame in track(src.frames, f"writing {src.episode_id}", total=T):
            if i >= T:
                raise IngestError(f"frame {i}: expected {T} frames (src.frame_count), found more")
            t = int(frame.t_ns)
            if i > 0 and t <= t_ns[i - 1]:
                raise _frame_error(i, f"expected t_ns increasing, found {t} after {int(t_ns[i - 1])} at frame {i - 1}")
            if batch is None:
                batch = layout.new_batch(i, min(batch_frames, T - i), writer.written_batch())
            _fill_frame(frame, i, i - batch.start, batch, layout, depth_scale, overflow, poses)
            t_ns[i] = t
            if frame.ee_pose is not None:
                ee_pose[i] = _state_vector(frame.ee_pose, 7, "ee_pose (xyz + quat xyzw)", i, True)
            if frame.gripper_open is not None:
                gripper[i] = 1 if frame.gripper_open else 0
            if J:
                joint_pos[i] = _state_vector(frame.joint_pos, J, "joint_pos", i, True)
                joint_vel[i] = _state_vector(frame.joint_vel, J, "joint_vel", i, False)
            i += 1
            if i == batch.start + batch.n:
                writer.put(batch)
                batch = None
        if i < T:
            raise IngestError(
                f"episode {src.episode_id!r}: expected {T} frames (src.frame_count), found {i}: the frames ended early"
            )
        writer.finish()
    finally:
        writer.abort()

    deviation = {}
    for name in poses:  # per-frame poses as float32 datasets give them: re-orthonormalised, their deviation kept
        poses[name], deviation[name] = _rigid_pose(name, poses[name], 0.0, "T_base_cam per frame")
    small: dict[str, np.ndarray] = {f"poses/{name}": P for name, P in poses.items()}
    small |= {"state/t_ns": t_ns, "state/ee_pose": ee_pose, "state/gripper_open": gripper}
    if J:
        small |= {"state/joint_pos": joint_pos, "state/joint_vel": joint_vel}
    try:
        for key, data in small.items():
            group, name = key.split("/")
            arr = root.require_group(group).create_array(
                name, shape=data.shape, chunks=data.shape, dtype=data.dtype, fill_value=0, compressors=_state_codec(),
                # an all-zero chunk (a gripper closed in every frame, a robot at rest) is still written
                config={"write_empty_chunks": True},
            )
            arr[...] = data
        root.attrs.update({"frame_count": T, "depth_overflow_px": overflow})
    except OSError as err:
        raise IngestError(f"{store_path}: writing the state arrays failed: {err}") from err
    for name, n in overflow.items():
        if n:
            msg = (
                f"camera {name!r}: {n} depth pixels beyond {_DEPTH_MAX * depth_scale:g} m "
                f"(uint16 at depth_scale {depth_scale:g}) stored as 0 (no measurement)"
            )
            src.warnings.append(msg)
            log.warning("%s: %s", src.episode_id, msg)
    return deviation
