"""Tar encoding and shard writing: deterministic WebDataset members, size-capped shards written atomically.

* :func:`encode_sample` turns a sample's fields into tar members ``<prefix>.<field>.<ext>`` (``.npy`` through
  ``numpy.lib.format``, no pickles; PNG / JPEG images through :mod:`dynarend_data.records.codecs`; ``meta.json``
  with sorted keys). Tar headers carry no time, owner or mode information of the machine (mtime 0, uid/gid 0, no
  user names, mode 0644), so the same fields give the same bytes.
* :class:`ShardWriter` appends encoded samples to ``shard-NNNNNN.tar`` files, each cut before it would exceed the
  shard size, written as ``.shard-NNNNNN.tar.<host>.<pid>.<rand>.tmp``, fsynced and renamed. It is a context
  manager: ``with ShardWriter(...) as w:`` closes the last shard on success and removes a half-written one on an
  exception.
* The records folder itself: which files belong in it (:func:`prepare_out`), the leftovers of a longer earlier
  build (:func:`remove_leftovers`) and ``records_config.json`` (:func:`write_config_doc`).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import tarfile
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np

from dynarend_data.errors import RecordsError
from dynarend_data.formats.records import RecordsIndex, ShardEntry
from dynarend_data.io import atomic_write_text, is_stale_temporary, temp_name

__all__ = ["CONFIG_FILENAME", "EncodedSample", "ShardWriter", "encode_sample", "shard_name"]

CONFIG_FILENAME = "records_config.json"
CONFIG_FORMAT = "dynarend.records_config"
_BLOCK = tarfile.BLOCKSIZE  # 512
_RECORD = tarfile.RECORDSIZE  # 10240: tar archives are padded to a multiple of this, as tarfile and GNU tar do
SHARD_RE = re.compile(r"^shard-(\d{6})\.tar$")
_OURS_RE = re.compile(r"^(shard-\d{6}\.tar|\.shard-\d{6}\.tar(\..+)?\.tmp|\.progress\.json|index\.json|"
                      r"records_config\.json|\.dynarend\.lock|\.dynarend-output\.json|"
                      r"\.(index|records_config|\.progress)\.json\..+\.tmp)$")
_OLD_TMP_RE = re.compile(r"^\.shard-\d{6}\.tar\.tmp$")  # versions before the writer's pid was in the name
_FEATURE_NAME_RE = re.compile(r"^[a-z0-9_\-]+$")
_ZERO = bytes(_RECORD)


def shard_name(i: int) -> str:
    """Return the file name of shard ``i``: ``shard-000000.tar``, ..."""
    return f"shard-{i:06d}.tar"


# ------------------------------------------------------------------------------------------------ encoding


def _npy_header(arr: np.ndarray) -> bytes:
    """The ``.npy`` (format 1.0) header of a C-contiguous array, as ``numpy.save`` writes it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(arr))
    return buf.getvalue()


def _tar_header(name: str, size: int) -> bytes:
    """A deterministic tar header (PAX format, extended records only for names that need them)."""
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o644
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    info.type = tarfile.REGTYPE
    return info.tobuf(tarfile.PAX_FORMAT, "utf-8", "strict")


@dataclass
class EncodedSample:
    """One sample's tar members, ready to be written.

    Attributes:
        key: the readable key ``<episode>/<frame:06d>``.
        members: ``(tar header, data chunks)`` per member, in write order.
        nbytes: bytes the sample takes in a tar (headers, data, padding).
    """

    key: str
    members: list[tuple[bytes, list[Any]]]
    nbytes: int


def encode_sample(
    prefix: str,
    fields: dict[str, Any],
    key: str = "",
    *,
    rgb_codec: Literal["png", "jpeg", "npy"] = "npy",
    depth_codec: Literal["png", "npy"] = "npy",
    quality: int = 95,
) -> EncodedSample:
    """Encode a sample's fields as tar members ``<prefix>.<field>.<ext>`` and ``<prefix>.meta.json``.

    Args:
        prefix: the member prefix (:func:`~dynarend_data.records.layout.member_prefix`).
        fields: ``"meta"`` -> a JSON object; other names -> numpy arrays (numeric dtypes only, never objects).
        key: the readable key (default: the prefix).
        rgb_codec: ``t.rgb`` / ``k.rgb`` as ``.png``, ``.jpg`` or ``.npy`` (:mod:`dynarend_data.records.codecs`).
        depth_codec: uint16 depth and masks as ``.png16`` / ``.png`` or ``.npy``.
        quality: JPEG quality.

    Returns:
        The encoded sample; ``.npy`` data are views of the arrays and encoded images are written as they are (no
        copies).
    """
    from dynarend_data.records.codecs import encode_views

    members: list[tuple[bytes, list[Any]]] = []
    nbytes = 0
    for name, value in fields.items():
        image = None if name == "meta" or (rgb_codec == depth_codec == "npy") else \
            encode_views(name, np.asarray(value), rgb_codec, depth_codec, quality)
        if image is not None:
            ext, buf = image
            chunks: list[Any] = [buf.reshape(-1).data]
            size = buf.nbytes
            member = f"{prefix}.{name}.{ext}"
        elif name == "meta":
            data = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
            chunks = [data]
            size = len(data)
            member = f"{prefix}.meta.json"
        else:
            arr = np.ascontiguousarray(value)
            if arr.dtype.hasobject or arr.dtype.kind not in "biuf":
                raise RecordsError(f"{prefix}: field {name!r}: expected a numeric array, found dtype {arr.dtype}")
            head = _npy_header(arr)
            body = arr.reshape(-1).view(np.uint8).data if arr.size else b""
            chunks = [head, body]
            size = len(head) + arr.nbytes
            member = f"{prefix}.{name}.npy"
        header = _tar_header(member, size)
        pad = (-size) % _BLOCK
        if pad:
            chunks.append(_ZERO[:pad])
        members.append((header, chunks))
        nbytes += len(header) + size + pad
    return EncodedSample(key or prefix, members, nbytes)


def _closed_size(content: int) -> int:
    """Size of a tar with ``content`` bytes of members once closed (two zero blocks, padded to 10240)."""
    end = content + 2 * _BLOCK
    return end + (-end) % _RECORD


def _write_all(fh: Any, bufs: list[Any]) -> None:
    """Write the buffers to ``fh`` in order (run by the writer thread)."""
    for b in bufs:
        fh.write(b)


class ShardWriter:
    """Write samples into size-capped, deterministic tar shards, each atomically (temporary name, fsync, rename).

    The calling thread computes the sha256 while a background thread writes the same buffers (both release the
    GIL), at most a few samples behind, so hashing and writing overlap on two cores.

    Args:
        out: the records folder.
        shard_size: largest shard in bytes (a single larger sample gets a shard of its own).
        start: index of the first shard to write (shards before it exist already).
        on_shard: called with each finished shard's :class:`ShardEntry` and the plan position after its last
            sample, once the shard is renamed into place.
    """

    _PENDING = 4

    def __init__(self, out: Path, shard_size: int, *, start: int = 0, on_shard: Any = None) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.out = Path(out)
        self.shard_size = shard_size
        self.index = start
        self.on_shard = on_shard
        self.entries: list[ShardEntry] = []
        self._fh: Any = None
        self._hash: Any = None
        self._content = 0
        self._samples = 0
        self._plan_end = 0
        self._tmp: Path | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer")
        self._pending: list[Any] = []

    def _open(self) -> None:
        self._tmp = self.out / temp_name(shard_name(self.index))  # the writer's host and pid: collected once gone
        self._fh = open(self._tmp, "wb", buffering=1 << 20)  # noqa: SIM115 - closed in close_shard / abort
        self._hash = hashlib.sha256()
        self._content = 0
        self._samples = 0
        self._offsets: list[int] = []
        self._runs: list[list[Any]] = []  # (episode, consecutive samples) in tar order

    def _submit(self, bufs: list[Any]) -> None:
        """Hash ``bufs`` here and hand them to the writer thread (waiting while too many are in flight)."""
        assert self._fh is not None
        while len(self._pending) >= self._PENDING:
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(_write_all, self._fh, bufs))
        for b in bufs:
            self._hash.update(b)

    def _drain(self) -> None:
        while self._pending:
            self._pending.pop(0).result()

    def add(self, sample: EncodedSample, plan_pos: int = 0) -> None:
        """Append a sample at position ``plan_pos`` of the plan (closing the shard first if it would overflow)."""
        if self._fh is not None and self._samples and _closed_size(self._content + sample.nbytes) > self.shard_size:
            self.close_shard()
        if self._fh is None:
            self._open()
        bufs: list[Any] = []
        for header, chunks in sample.members:
            bufs.append(header)
            bufs.extend(chunks)
        self._submit(bufs)
        self._offsets.append(self._content)
        self._content += sample.nbytes
        self._samples += 1
        episode = sample.key.rsplit("/", 1)[0]
        if self._runs and self._runs[-1][0] == episode:
            self._runs[-1][1] += 1
        else:
            self._runs.append([episode, 1])
        self._plan_end = plan_pos + 1

    def close_shard(self) -> ShardEntry | None:
        """Finish the current shard (end blocks, fsync, rename); return its entry (None when none is open)."""
        if self._fh is None:
            return None
        assert self._tmp is not None
        tail = _closed_size(self._content) - self._content
        self._submit([_ZERO[: min(tail - i, len(_ZERO))] for i in range(0, tail, len(_ZERO))])
        self._drain()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._fh = None
        final = self.out / shard_name(self.index)
        os.replace(self._tmp, final)
        fsync_dir(self.out)
        entry = ShardEntry(name=final.name, samples=self._samples, bytes=_closed_size(self._content),
                           sha256=self._hash.hexdigest(), sample_offsets=[*self._offsets, self._content],
                           episode_samples=[(e, n) for e, n in self._runs])
        self.entries.append(entry)
        self.index += 1
        if self.on_shard is not None:
            self.on_shard(entry, self._plan_end)
        return entry

    def close(self) -> None:
        """Finish the current shard and stop the writer thread."""
        try:
            self.close_shard()
        finally:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> ShardWriter:
        """Return the writer; leaving the block closes it (success) or aborts it (an exception)."""
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        """Close the writer when the block succeeded; abort it (no half-written shard stays) when it raised."""
        if exc_type is None:
            try:
                self.close()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()

    def abort(self) -> None:
        """Stop writing and remove a half-written shard."""
        for f in self._pending:
            f.cancel()
        with contextlib.suppress(Exception):
            self._drain()
        self._pool.shutdown(wait=True)
        if self._fh is not None:
            with contextlib.suppress(OSError):
                self._fh.close()
            self._fh = None
        if self._tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                self._tmp.unlink()


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries to disk (a rename into it becomes durable); ignored where the OS refuses."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def sha256_file(path: Path) -> str:
    """The hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()


def prepare_out(out: Path, overwrite: bool, *, check_only: bool = False) -> None:
    """Check the output folder: refuse a complete one without ``overwrite`` and any folder holding foreign files.

    ``check_only``: only check that ``out`` holds nothing but records files (before it is replaced whole).
    """
    if out.exists() and not out.is_dir():
        raise RecordsError(f"{out}: exists and is not a folder")
    if not out.exists():
        out.mkdir(parents=True)
        return
    foreign = sorted(p.name for p in out.iterdir() if not _OURS_RE.match(p.name))
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise RecordsError(f"{out}: holds files that are not records ({shown}): choose a new or empty folder")
    if check_only:
        return
    for p in out.iterdir():  # temporaries of a killed build (the caller holds the folder's lock)
        if is_stale_temporary(p.name) or _OLD_TMP_RE.match(p.name):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    if (out / RecordsIndex.FILENAME).exists():
        if not overwrite:
            raise RecordsError(f"{out}: complete records exist ({RecordsIndex.FILENAME} is present): pass "
                               f"overwrite=True (--overwrite) to rebuild them")
        (out / RecordsIndex.FILENAME).unlink()  # from here on the folder is incomplete
        fsync_dir(out)
        for p in out.iterdir():
            if p.name != ".dynarend.lock":
                p.unlink()


def remove_leftovers(out: Path, shards: int) -> None:
    """Remove what an earlier, longer build or merge left in ``out``: shards from index ``shards`` on, temporaries."""
    for p in out.iterdir():
        m = SHARD_RE.match(p.name)
        if (m and int(m.group(1)) >= shards) or p.name.endswith(".tmp"):
            p.unlink()


def write_config_doc(
    out: Path, config: dict[str, Any], cfg_hash: str, ds_hash: str, layout: str, layout_version: int
) -> None:
    """Write ``records_config.json``: the config of the records in ``out``, its hash, the dataset's, the layout."""
    doc = {
        "format": CONFIG_FORMAT,
        "format_version": 1,
        "config": config,
        "config_hash": cfg_hash,
        "dataset_hash": ds_hash,
        "sample_layout": layout,
        "sample_layout_version": layout_version,
    }
    atomic_write_text(out / CONFIG_FILENAME, json.dumps(doc, indent=2, sort_keys=True) + "\n")
