"""Read the episode store: ``DATASET/episodes/<id>/`` with ``episode.json`` and ``episode.zarr/``.

:class:`EpisodeReader` reads one episode that :func:`dynarend_data.ingest.store_writer.write_episode` wrote (the store's
layout is described there); :func:`list_episodes` finds the finished episodes of a dataset and
:func:`select_episodes` checks a dataset folder and picks its episodes. Every stage reads episodes through this
module; only ingest writes them.

Zarr is imported inside the functions that need it, so importing this module is cheap.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.dataset.depth import to_metres
from dynarend_data.dataset.layout import EPISODES_DIR, GRIPPER_UNKNOWN, STORE_FORMAT, STORE_VERSION
from dynarend_data.errors import DatasetError, FormatError
from dynarend_data.formats.episode import EpisodeCamera, EpisodeManifest

if TYPE_CHECKING:
    from dynarend_data.dataset.frames import SyncedFrame
    from dynarend_data.geometry.cameras import CameraIntrinsics

__all__ = ["NO_CHUNK", "EpisodeReader", "list_episodes", "select_episodes"]

#: A shard index entry of a chunk that is not there (Zarr's sharding spec).
NO_CHUNK = 2**64 - 1


def _has_crc32c(arr: Any) -> bool:
    """Whether the chunks of ``arr`` end with a crc32c (its last codec, or its shards' last inner codec, is one)."""
    codecs: tuple[Any, ...] = tuple(getattr(arr.metadata, "codecs", ()))
    if codecs and type(codecs[0]).__name__ == "ShardingCodec":
        codecs = tuple(codecs[0].codecs)
    return bool(codecs) and type(codecs[-1]).__name__ == "Crc32cCodec"


def _shard_index(path: Path, n_chunks: int) -> np.ndarray | str:
    """The ``(n_chunks, 2)`` (offset, nbytes) index at the end of shard file ``path``, or what is wrong with it.

    The layout is that of Zarr's sharding codec with its default ``index_codecs`` (bytes little-endian, crc32c) and
    ``index_location`` ``end``, as the episode writer (``dynarend_data.ingest.store_writer._ShardWriter``) writes it.
    """
    import google_crc32c

    size = path.stat().st_size
    need = 16 * n_chunks + 4
    if size < need:
        return f"is truncated ({size} bytes, shorter than its {need}-byte index)"
    with open(path, "rb") as fh:
        fh.seek(size - need)
        raw = fh.read(need)
    if np.uint32(google_crc32c.value(raw[:-4])).tobytes() != raw[-4:]:
        return f"has a damaged index (fails its crc32c checksum; {size} bytes: truncated or overwritten)"
    index = np.frombuffer(raw[:-4], dtype="<u8").reshape(n_chunks, 2)
    present = index[:, 0] != NO_CHUNK
    if np.any(index[present, 0] + index[present, 1] > size - need):
        return "has an index pointing past its data (truncated or overwritten)"
    return index


def _crc32c_mismatch(path: Path) -> str | None:
    """What is wrong with the crc32c at the end of chunk file ``path`` (None when it matches)."""
    import google_crc32c

    data = path.read_bytes()
    if len(data) < 4:
        return f"is truncated ({len(data)} bytes, shorter than its 4-byte checksum)"
    stored = bytes(data[-4:])
    computed = np.uint32(google_crc32c.value(data[:-4])).tobytes()  # as Zarr's crc32c codec writes it
    if stored != computed:
        return f"fails its crc32c checksum ({len(data)} bytes: truncated or overwritten)"
    return None


class _DamageError(Exception):
    """A missing or damaged shard or chunk, described by frame (turned into a FormatError naming the array)."""


class EpisodeReader:
    """Read one episode written by ``write_episode``: its manifest eagerly, its Zarr store lazily (read-only).

    Shapes: ``rgb`` (H, W, 3) uint8 per frame; ``depth_m`` (H, W) float32 metres, 0 = no measurement; poses
    (4, 4) float64 ``T_base_cam``.
    """

    def __init__(self, episode_dir: Path) -> None:
        """Load ``episode_dir/episode.json``; FormatError when it is missing or invalid."""
        self.path = Path(episode_dir)
        self.manifest: EpisodeManifest = EpisodeManifest.load(self.path / EpisodeManifest.FILENAME)
        self._root: Any = None
        self._state: dict[str, np.ndarray] | None = None
        self._poses: dict[str, np.ndarray] = {}
        self._shards: dict[Path, np.ndarray] = {}  # shard indexes already checked

    def __repr__(self) -> str:
        return f"EpisodeReader({str(self.path)!r}, frames={self.frame_count}, cameras={self.cameras})"

    # ------------------------------------------------------------------------------------------- the manifest
    @property
    def id(self) -> str:
        """The episode's id."""
        return self.manifest.id

    @property
    def frame_count(self) -> int:
        """Number of frames T."""
        return self.manifest.frame_count

    def __len__(self) -> int:
        return self.frame_count

    @property
    def cameras(self) -> list[str]:
        """Camera names, in the order they were written."""
        return list(self.manifest.cameras)

    def _camera(self, cam: str) -> EpisodeCamera:
        try:
            return self.manifest.cameras[cam]
        except KeyError:
            raise KeyError(f"episode {self.id!r} has no camera {cam!r}; it has {self.cameras}") from None

    def intrinsics(self, cam: str) -> CameraIntrinsics:
        """Return the intrinsics of camera ``cam``'s stored images."""
        from dynarend_data.geometry.cameras import CameraIntrinsics

        return CameraIntrinsics.from_dict(self._camera(cam).calibration.model_dump())

    # --------------------------------------------------------------------------------------------- the store
    @property
    def root(self) -> Any:
        """The Zarr group, opened read-only on first use (FormatError when it is missing or of another format)."""
        if self._root is None:
            import zarr

            path = self.path / self.manifest.store
            try:
                root = zarr.open_group(str(path), mode="r")
            except (FileNotFoundError, ValueError, KeyError) as err:
                raise FormatError(f"{path}: cannot open the episode's Zarr store: {err}") from err
            fmt, version = root.attrs.get("format"), root.attrs.get("format_version")
            if fmt != STORE_FORMAT:
                raise FormatError(f"{path}: attribute 'format': expected {STORE_FORMAT!r}, found {fmt!r}")
            if not isinstance(version, int) or version > STORE_VERSION or version < 1:
                raise FormatError(
                    f"{path}: attribute 'format_version': expected at most {STORE_VERSION}, found {version!r}"
                )
            self._root = root
        return self._root

    def _array(self, key: str) -> Any:
        try:
            return self.root[key]
        except KeyError as err:
            raise FormatError(f"{self.path / self.manifest.store}: missing array {key!r}") from err
        except (ValueError, TypeError, OSError, UnicodeDecodeError) as err:  # its zarr.json is damaged
            raise FormatError(f"{self.path / self.manifest.store}: array {key!r}: unreadable metadata: "
                              f"{type(err).__name__}: {str(err)[:200]}") from err

    def _frames_of(self, arr: Any, index: Any) -> range:
        """The frames (first axis) that ``index`` reads of ``arr``."""
        n = int(arr.shape[0]) if arr.shape else 1
        if isinstance(index, slice):
            return range(*index.indices(n))
        if isinstance(index, (int, np.integer)):
            return range(int(index), int(index) + 1)
        return range(n)

    def _damaged_chunk(self, arr: Any, frames: range, checksums: bool) -> str | None:
        """The first chunk of ``frames`` that is missing (or, with ``checksums``, fails its crc32c), described.

        Every chunk of an episode store is written (``write_empty_chunks``), so a missing one is damage, not a
        chunk of fill values; zarr itself would read it as zeros. The checksum is that of Zarr's ``crc32c`` codec
        (the last 4 bytes of the chunk, over the bytes before them), checked without decoding; arrays written
        without that codec are checked for presence only. Sharded arrays: :meth:`_damaged_in_shards`. None when
        every chunk is there (and whole).
        """
        import itertools

        root_dir = getattr(arr.store, "root", None)
        if root_dir is None or not arr.shape:  # not a local folder (nothing cheap to check), or a scalar
            return None
        checksums = checksums and _has_crc32c(arr)
        if getattr(arr, "shards", None) is not None:
            return self._damaged_in_shards(arr, Path(root_dir) / arr.path, frames, checksums)
        c0 = int(arr.chunks[0])
        grid = [range(-(-int(s) // int(c))) for s, c in zip(arr.shape[1:], arr.chunks[1:])]
        seen: set[int] = set()
        for f in frames:
            c = f // c0
            if c in seen:
                continue
            seen.add(c)
            for rest in itertools.product(*grid):
                ckey = arr.metadata.encode_chunk_key((c, *rest))
                path = Path(root_dir) / arr.path / ckey
                lo, hi = c * c0, min(int(arr.shape[0]), (c + 1) * c0) - 1
                where = f"frame {lo}" if lo == hi else f"frames {lo}-{hi}"
                if not path.is_file():
                    return f"{where}: chunk {ckey} is missing"
                if checksums:
                    bad = _crc32c_mismatch(path)
                    if bad:
                        return f"{where}: cannot be decoded: chunk {ckey} {bad}"
        return None

    def _shard_chunks(self, arr: Any, array_dir: Path, frames: range, read: bool) -> Iterator[tuple[int, bytes]]:
        """The chunks of ``frames`` of a sharded array, checked: ``(frame, chunk bytes)`` (empty bytes unless ``read``).

        Each shard must be there, its index whole (its crc32c) and list each frame's chunk; with ``read``, each chunk's
        bytes are read from its byte range and must match their crc32c. Zarr reads a missing shard, a shard whose
        index fails its crc32c and an index entry marked empty all as fill values (a black frame); here each raises
        :class:`_DamageError` describing it by frame.
        """
        import google_crc32c

        n, per = int(arr.shape[0]), int(arr.shards[0])
        c0 = int(arr.chunks[0])
        per_shard = [-(-int(s) // int(c)) for s, c in zip(arr.shards, arr.chunks)]
        n_chunks = math.prod(per_shard)
        rest = tuple(0 for _ in arr.shape[1:])
        by_shard: dict[int, list[int]] = {}
        for f in frames:
            by_shard.setdefault(f // per, []).append(f)
        for s, fs in by_shard.items():
            skey = arr.metadata.encode_chunk_key((s, *rest))
            path = array_dir / skey
            lo, hi = s * per, min(n, (s + 1) * per) - 1
            if not path.is_file():
                raise _DamageError(f"frames {lo}-{hi}: shard {skey} is missing")
            cached = self._shards.get(path)
            index = cached if cached is not None else _shard_index(path, n_chunks)
            if isinstance(index, str):
                raise _DamageError(f"frames {lo}-{hi}: shard {skey} {index}")
            self._shards[path] = index
            grid = index.reshape((*per_shard, 2))
            with open(path, "rb") if read else contextlib.nullcontext() as fh:
                for f in fs:
                    for off, nbytes in grid[(f - lo) // c0].reshape(-1, 2).tolist():
                        if off == NO_CHUNK:
                            raise _DamageError(f"frame {f}: its chunk in shard {skey} is missing")
                        if fh is None:
                            yield f, b""
                            continue
                        fh.seek(off)
                        data = fh.read(nbytes)
                        if nbytes < 4 or np.uint32(google_crc32c.value(data[:-4])).tobytes() != data[-4:]:
                            raise _DamageError(f"frame {f}: cannot be decoded: its chunk in shard {skey} fails its "
                                               f"crc32c checksum ({nbytes} bytes at offset {off}: overwritten)")
                        yield f, data

    def _damaged_in_shards(self, arr: Any, array_dir: Path, frames: range, checksums: bool) -> str | None:
        """:meth:`_damaged_chunk` of a sharded array (:meth:`_shard_chunks`); chunks are not decoded."""
        try:
            for _ in self._shard_chunks(arr, array_dir, frames, read=checksums):
                pass
        except _DamageError as d:
            return str(d)
        return None

    def _read_direct(self, key: str, arr: Any, index: int | slice) -> np.ndarray | None:
        """Read frames of an image array as the episode writer writes them, without Zarr; None for other layouts.

        The shard index (checked once per reader), one read of each frame's byte range, its crc32c, zstd: a third of
        the time of Zarr's own sharded read of one frame here, and verified by the same checks as :meth:`_read`.
        """
        root_dir = getattr(arr.store, "root", None)
        if root_dir is None or getattr(arr, "shards", None) is None or not isinstance(index, (int, slice)):
            return None
        (sharding,) = arr.metadata.codecs
        names = [type(c).__name__ for c in sharding.codecs]
        if (names != ["BytesCodec", "ZstdCodec", "Crc32cCodec"] or tuple(arr.chunks[1:]) != tuple(arr.shape[1:])
                or int(arr.chunks[0]) != 1 or getattr(sharding.index_location, "value", "") != "end"
                or [type(c).__name__ for c in sharding.index_codecs] != ["BytesCodec", "Crc32cCodec"]):
            return None
        from numcodecs import Zstd  # type: ignore[import-untyped]

        dtype = np.dtype(arr.dtype).newbyteorder("<")
        frames = self._frames_of(arr, index)
        out = np.empty((len(frames), *arr.shape[1:]), dtype=np.dtype(arr.dtype))
        step, start = frames.step, frames.start
        nbytes = math.prod(arr.shape[1:]) * dtype.itemsize
        try:
            for f, data in self._shard_chunks(arr, Path(root_dir) / arr.path, frames, read=True):
                try:
                    raw = Zstd().decode(data[:-4])
                except RuntimeError as err:  # numcodecs' zstd error: the crc32c matched, so written wrong
                    raise _DamageError(f"frame {f}: cannot be decoded: zstd: {err}") from err
                if len(raw) != nbytes:
                    raise _DamageError(f"frame {f}: cannot be decoded: {len(raw)} bytes, expected {nbytes}")
                out[(f - start) // step] = np.frombuffer(raw, dtype=dtype).reshape(arr.shape[1:])
        except _DamageError as d:
            raise self._damage(key, str(d)) from None
        return out[0] if isinstance(index, int) else out

    def _damage(self, key: str, what: str) -> FormatError:
        return FormatError(f"{self.path / self.manifest.store}: array {key!r}, {what} (the episode store is "
                           f"incomplete or damaged; ingest the recording again)")

    def _read(self, key: str, index: Any = Ellipsis) -> np.ndarray:
        """Read ``index`` of the array ``key``, verified: a missing or undecodable chunk is a FormatError naming both.

        Zarr reads a missing chunk as its fill value (zeros: a black frame); here it is an error naming the array,
        the frame and the chunk file. A chunk whose crc32c does not match is named the same way.
        """
        arr = self._array(key)
        direct = self._read_direct(key, arr, index)
        if direct is not None:
            return direct
        store = self.path / self.manifest.store
        frames = self._frames_of(arr, index)
        gone = self._damaged_chunk(arr, frames, checksums=False)
        if gone is not None:
            raise self._damage(key, gone)
        try:
            return np.asarray(arr[index])
        except Exception as err:  # a codec's error on damaged bytes (crc32c, blosc, zstd, a wrong decoded size)
            bad_chunk = self._damaged_chunk(arr, frames, checksums=True)
            if bad_chunk is not None:  # the checksum says which chunk
                raise self._damage(key, bad_chunk) from err
            bad = frames.start
            if len(frames) > 1:  # which frame: read them one by one (the error path only)
                for f in frames:
                    try:
                        arr[f]
                    except Exception:  # the same decode error, located
                        bad = f
                        break
            what = f"frame {bad}" if arr.shape and int(arr.chunks[0]) == 1 else f"the chunk holding frame {bad}"
            raise FormatError(f"{store}: array {key!r}, {what}: cannot be decoded ({type(err).__name__}: "
                              f"{str(err)[:200]}); the episode store is damaged: ingest the recording again") from err

    def _state_keys(self) -> list[str]:
        """The names of the state arrays; FormatError naming the array whose metadata cannot be read."""
        sg = self._array("state")
        try:
            return [name for name, _ in sg.arrays()]
        except Exception as err:  # a member's zarr.json is damaged: find which (each named by _array)
            expected = ["t_ns", "ee_pose", "gripper_open"]
            if self.manifest.robot.joint_names:
                expected += ["joint_pos", "joint_vel"]
            for name in expected:
                self._array(f"state/{name}")
            raise FormatError(f"{self.path / self.manifest.store}: group 'state': cannot list its arrays "
                              f"({type(err).__name__}: {str(err)[:200]})") from err

    def verify_chunks(self, checksums: bool = True) -> None:
        """Check every chunk of every array of the store: there, and (``checksums``) its crc32c right.

        Sharded arrays: each shard file there, its index whole (its own crc32c) and listing every frame's chunk, and
        each chunk's crc32c from its byte range; unsharded (``format_version`` 1) arrays: one ``stat`` per chunk
        file and one read of its bytes for the checksum. Nothing is decoded. Stores written before chunks carried a
        crc32c are checked for missing chunks only.

        Raises:
            FormatError: naming the store, the first array whose metadata cannot be read or whose chunk is missing
                or damaged, and the frame.
        """
        keys: list[str] = []
        for c in self.manifest.cameras.values():
            keys += [k for k in (c.rgb_key, c.depth_key, c.poses_key) if k is not None]
        keys += [f"state/{name}" for name in self._state_keys()]
        for key in keys:
            arr = self._array(key)
            bad = self._damaged_chunk(arr, self._frames_of(arr, Ellipsis), checksums)
            if bad is not None:
                raise self._damage(key, bad)

    def _check_index(self, i: int) -> int:
        i = int(i)
        if i < 0:
            i += self.frame_count
        if not 0 <= i < self.frame_count:
            raise IndexError(f"frame {i}: out of range for episode {self.id!r} with {self.frame_count} frames")
        return i

    def _index(self, i: int | slice) -> int | slice:
        return i if isinstance(i, slice) else self._check_index(i)

    def rgb(self, cam: str, i: int | slice) -> np.ndarray:
        """Return frame ``i`` of camera ``cam`` as (H, W, 3) uint8, or frames ``i`` (a slice) as (n, H, W, 3)."""
        return self._read(self._camera(cam).rgb_key, self._index(i))

    def depth_units(self, cam: str, i: int | slice) -> np.ndarray:
        """Return the stored uint16 depth, (H, W) or (n, H, W) for a slice; metres = units * depth_scale."""
        key = self._camera(cam).depth_key
        if key is None:
            raise KeyError(f"episode {self.id!r}: camera {cam!r} has no depth")
        return self._read(key, self._index(i))

    def depth_m(self, cam: str, i: int | slice) -> np.ndarray:
        """Return depth in metres as float32, (H, W) or (n, H, W) for a slice; 0 = no measurement."""
        units = self.depth_units(cam, i)
        return to_metres(units, self._camera(cam).depth_scale)

    def T_base_cam(self, cam: str, i: int) -> np.ndarray:
        """Return camera ``cam``'s (4, 4) pose in the base frame at frame ``i`` (the fixed pose for a fixed camera)."""
        c = self._camera(cam)
        i = self._check_index(i)
        if c.T_base_cam is not None:
            return np.array(c.T_base_cam, dtype=np.float64)
        assert c.poses_key is not None
        if cam not in self._poses:
            self._poses[cam] = self._read(c.poses_key)
        return self._poses[cam][i].copy()

    def state(self) -> dict[str, np.ndarray]:
        """Return the robot state arrays as stored (copies).

        Keys: ``t_ns`` (T,) int64; ``ee_pose`` (T, 7) float64 xyz + quat xyzw, NaN rows where unknown;
        ``gripper_open`` (T,) uint8 as stored: 1 open, 0 closed, 255 (:data:`GRIPPER_UNKNOWN`) unknown; and, when the
        episode has joints, ``joint_pos`` and ``joint_vel`` (T, J) float64 (NaN velocity rows where unknown).
        """
        if self._state is None:
            self._state = {name: self._read(f"state/{name}") for name in self._state_keys()}
        return {k: v.copy() for k, v in self._state.items()}

    def frame(self, i: int) -> SyncedFrame:
        """Return frame ``i`` as a :class:`SyncedFrame` (depth dequantised; NaN-only state rows become None)."""
        from dynarend_data.dataset.frames import SyncedFrame

        i = self._check_index(i)
        st = self.state()
        rgb, depth, poses = {}, {}, {}
        for cam, c in self.manifest.cameras.items():
            rgb[cam] = self.rgb(cam, i)
            if c.depth_key is not None:
                depth[cam] = self.depth_m(cam, i)
            if c.poses_key is not None:
                poses[cam] = self.T_base_cam(cam, i)
        ee = st["ee_pose"][i]
        g = int(st["gripper_open"][i])
        jp = st["joint_pos"][i] if "joint_pos" in st else None
        jv = st["joint_vel"][i] if "joint_vel" in st else None
        return SyncedFrame(
            t_ns=int(st["t_ns"][i]),
            rgb=rgb,
            depth_m=depth,
            T_base_cam=poses,
            joint_pos=jp,
            joint_vel=None if jv is None or np.all(np.isnan(jv)) else jv,
            ee_pose=None if np.all(np.isnan(ee)) else ee,
            gripper_open=None if g == GRIPPER_UNKNOWN else bool(g),
        )

    def __iter__(self) -> Iterator[SyncedFrame]:
        """Iterate over the frames in order."""
        for i in range(self.frame_count):
            yield self.frame(i)


def list_episodes(dataset_dir: Path) -> list[Path]:
    """Return the finished episode folders of a dataset: ``dataset_dir/episodes/<id>/`` with an ``episode.json``.

    Temporary (``.``-prefixed) folders of writes in progress or interrupted are ignored. An ``episode.json`` that is
    not a file (a folder of that name) still makes an episode, so that reading it is an error naming it rather than
    a dataset with fewer episodes. Sorted by name.
    """
    episodes = Path(dataset_dir) / EPISODES_DIR
    if not episodes.is_dir():
        return []
    with contextlib.suppress(FileNotFoundError):
        return sorted(
            p
            for p in episodes.iterdir()
            if not p.name.startswith(".") and p.is_dir() and (p / EpisodeManifest.FILENAME).exists()
        )
    return []


def select_episodes(dataset_dir: Path, episode: str | None = None) -> list[Path]:
    """The episode folders of a dataset, or only ``episode``; a DatasetError (naming what there is) when none match.

    ``dataset.json`` is loaded (and so checked) by the manifest's own loader, as every command reads it.

    Raises:
        DatasetError: when ``dataset_dir`` has no ``dataset.json`` or one that does not load (naming the file and
            field), no episodes, or no episode called ``episode``.
    """
    from dynarend_data.formats import DatasetManifest

    dataset_dir = Path(dataset_dir)
    if not (dataset_dir / DatasetManifest.FILENAME).exists():
        raise DatasetError(f"{dataset_dir}: expected a dataset folder with {DatasetManifest.FILENAME}, found none")
    try:
        DatasetManifest.load(dataset_dir / DatasetManifest.FILENAME)
    except FormatError as err:
        raise DatasetError(f"{dataset_dir}: not a dataset: {err}") from err
    eps = list_episodes(dataset_dir)
    if episode is not None:
        chosen = [e for e in eps if e.name == episode]
        if not chosen:
            names = ", ".join(e.name for e in eps) or "none"
            raise DatasetError(f"{dataset_dir}: no episode {episode!r} (episodes: {names})")
        return chosen
    if not eps:
        raise DatasetError(f"{dataset_dir}: no episodes (run dynarend ingest first)")
    return eps
