"""Stream the samples of a records folder: a torch ``IterableDataset`` with shuffling, splitting and resuming.

:class:`RecordsDataset` reads ``index.json`` and the shards it lists: a small tar header parser (ustar, PAX and
GNU long names, checksums checked) finds each member's offset without reading data, then one plain read per sample
fills one buffer that the decoded arrays share. Member names are checked before anything is read, by the rules of
:mod:`dynarend_data.records.members` (which ``dynarend validate`` applies too): a name containing ``..``, an absolute
name, a member that is not a regular file (a link, a device, a folder), a name WebDataset's ``base_plus_ext`` does
not split, a pickle-type member (``.pkl``, ``.pickle``, ``.pyd``, ``.pt``, ``.pth``: nothing is ever unpickled), a
sample split in two runs or a suffix twice in a sample is refused with
:class:`~dynarend_data.errors.RecordsError`. ``.npy`` members are decoded by parsing their header (object dtypes are
refused, as ``np.load(..., allow_pickle=False)`` does), ``.json`` with :mod:`json`, ``.txt`` as text; other members
stay bytes.

**The epoch order.** The samples' unshuffled order is the index's: shards in order, samples in tar order (global
index ``g``). With ``shuffle``, the epoch order is a fixed function of ``(seed, epoch)`` only: the unshuffled
sequence is cut into blocks of ``block_size`` consecutive samples, the blocks are permuted (which mixes shards)
and each block's samples are permuted (within shards). It does not depend on how many workers or ranks read it.

**Splitting.** Position ``i`` of the epoch order (after ``skip``) goes to DDP rank ``i % world_size`` and, within a
rank, to DataLoader worker ``(i // world_size) % num_workers``: every sample goes to exactly one (rank, worker), and
a rank sees the same samples whatever its number of workers. Ranks get ``len(range(rank, n, world_size))`` samples
each (they differ by at most one).

**Resuming.** ``skip=n`` drops the first ``n`` positions of the epoch order. When every rank has consumed the same
number of samples and every worker whole batches in turn (a number of steps that is a multiple of
``num_workers``), the samples consumed are exactly the first ``steps * batch_size * world_size`` positions, so
``skip`` = that count resumes exactly where training stopped, shuffled or not.

torch is imported by this module (the class derives from ``torch.utils.data.IterableDataset``); importing
:mod:`dynarend_data.records` does not import it.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import sys
from collections import OrderedDict
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import IterableDataset

from dynarend_data.errors import FormatError, RecordsError
from dynarend_data.formats.records import RecordsIndex, ShardEntry
from dynarend_data.records.layout import PICKLE_EXTENSIONS, check_sample_offsets, decode_member, decode_prefix
from dynarend_data.records.members import MemberGrouper, member_problem, tar_headers, tar_members

__all__ = ["PICKLE_EXTENSIONS", "RecordsDataset", "decode_member", "scan_shard"]

_OPEN_FILES = 8


@dataclass(frozen=True)
class _Member:
    """A member of a sample: its suffix after the sample prefix, offset of its data in the shard, size."""

    suffix: str
    offset: int
    size: int


@dataclass(frozen=True)
class _SampleRef:
    """Where one sample's members lie in its shard."""

    prefix: str
    members: tuple[_Member, ...]


def _check_name(shard: Path, name: str, typeflag: bytes) -> None:
    """Refuse a member :func:`~dynarend_data.records.members.member_problem` finds a problem with."""
    problem = member_problem(name, typeflag)
    if problem is not None:
        raise RecordsError(f"{shard}: member {name!r}: {problem[1]}")


def scan_shard(path: Path) -> list[_SampleRef]:
    """Read a shard's tar headers (no data) and group its members into samples.

    Args:
        path: a ``.tar`` shard.

    Returns:
        The samples in tar order, each with its members' data offsets and sizes.

    Raises:
        RecordsError: unreadable or truncated tar, unsafe or pickle-type member, a key in two separate runs.
    """
    samples: list[_SampleRef] = []
    grouper = MemberGrouper()
    cur: str | None = None
    members: list[_Member] = []
    try:
        with open(path, "rb") as fh:
            for name, typeflag, offset, size in tar_members(fh):
                _check_name(path, name, typeflag)
                prefix, suffix, new, problem = grouper.add(name)
                if problem is not None:
                    raise RecordsError(f"{path}: {problem}")
                if new:
                    if cur is not None:
                        samples.append(_SampleRef(cur, tuple(members)))
                    cur, members = prefix, []
                members.append(_Member(suffix, offset, size))
    except (OSError, ValueError, UnicodeDecodeError) as err:
        raise RecordsError(f"{path}: not a readable tar shard: {err}") from err
    if cur is not None:
        samples.append(_SampleRef(cur, tuple(members)))
    return samples


class _BufferPool:
    """Sample buffers recycled once the caller has dropped every array that views them.

    A fresh ``np.empty`` of a few MB is a new anonymous mapping: the kernel zero-fills each page on first touch, a
    second pass over memory that ``dd`` (one reused buffer) does not make. Decoded arrays are views of the sample's
    buffer and keep it alive (numpy ``base`` chain, ``torch.from_numpy``), so a buffer whose reference count is back
    to the pool's own references is provably unused and is read into again. Buffers still referenced anywhere are
    never touched; at most ``capacity`` are kept.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._bufs: list[np.ndarray] = []

    def get(self, n: int) -> np.ndarray:
        """A writable uint8 buffer of at least ``n`` bytes that nothing else references (contents undefined)."""
        free = None
        for i in range(len(self._bufs)):
            # references: the list, and getrefcount's argument
            if sys.getrefcount(self._bufs[i]) == 2:
                if self._bufs[i].nbytes >= n and (free is None or self._bufs[i].nbytes < self._bufs[free].nbytes):
                    free = i
                elif free is None and self._bufs[i].nbytes < n:
                    free = -1 - i  # a free buffer too small: replaced below
        if free is not None and free >= 0:
            return self._bufs[free][:n]
        buf = np.empty(max(n, 1 << 16), np.uint8)
        if free is not None:
            self._bufs[-1 - free] = buf
        elif len(self._bufs) < self.capacity:
            self._bufs.append(buf)
        return buf[:n]


def _field(suffix: str) -> str:
    return suffix.rsplit(".", 1)[0]


def _to_torch(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    return value


class RecordsDataset(IterableDataset):
    """Iterate over the samples of a records folder, split across DataLoader workers and DDP ranks.

    Each sample is a dict: ``__key__`` (``<episode>/<frame:06d>``), ``__shard__`` (shard file name), ``__index__``
    (its position ``g`` in the unshuffled order), ``meta`` (the ``meta.json`` object), and one entry per array
    field (``points``, ``t.rgb``, ``k.depth``, ``action.position``, ...; see :mod:`dynarend_data.records.layout`)
    as a numpy array or torch tensor.

    Args:
        records: a records folder (with ``index.json``).
        shuffle: shuffle across shards (permuted blocks) and within them (permuted samples per block).
        seed: seed of the shuffle.
        epoch: epoch of the shuffle (see :meth:`set_epoch`).
        block_size: samples per shuffle block: the memory held while shuffling (``block_size`` samples).
        rank: DDP rank when ``torch.distributed`` is not initialised (default 0).
        world_size: DDP world size when ``torch.distributed`` is not initialised (default 1).
        skip: positions of the epoch order to drop first (resume after that many samples).
        decode: ``"torch"`` (tensors) or ``"numpy"`` (arrays).
        depth: ``"raw"`` (as stored: uint16 units or float16 metres) or ``"metres"`` (float32 metres, 0 = none).
        fields: read only these array fields (``meta`` is always read); None reads every member.
        verify: check each shard's size and sha256 against the index once, before first reading it (default; one
            sequential read of the shard). ``False`` trusts the bytes (a damaged shard may then decode wrongly).

    Raises:
        RecordsError: no or an invalid ``index.json``, a missing shard, bad arguments; during iteration a shard
            whose sample count, size or sha256 differs from the index, or an unsafe member.
    """

    def __init__(
        self,
        records: str | Path,
        *,
        shuffle: bool = False,
        seed: int = 0,
        epoch: int = 0,
        block_size: int = 16,
        rank: int | None = None,
        world_size: int | None = None,
        skip: int = 0,
        decode: Literal["torch", "numpy"] = "torch",
        depth: Literal["raw", "metres"] = "raw",
        fields: Collection[str] | None = None,
        verify: bool = True,
    ) -> None:
        super().__init__()
        self.root = Path(records)
        try:
            self.index = RecordsIndex.load(self.root / RecordsIndex.FILENAME)
        except FormatError as err:
            raise RecordsError(f"{self.root}: not a complete records folder: {err}") from err
        for s in self.index.shards:
            if not (self.root / s.name).is_file():
                raise RecordsError(f"{self.root / s.name}: shard listed in index.json is missing")
        if block_size < 1:
            raise RecordsError(f"block_size: expected a positive integer, found {block_size}")
        if skip < 0:
            raise RecordsError(f"skip: expected a sample count >= 0, found {skip}")
        if decode not in ("torch", "numpy") or depth not in ("raw", "metres"):
            raise RecordsError(f"decode/depth: expected 'torch'|'numpy' and 'raw'|'metres', found {decode!r}, "
                               f"{depth!r}")
        self.shuffle = shuffle
        self.seed = int(seed)
        self.epoch = int(epoch)
        self.block_size = int(block_size)
        self._rank = rank
        self._world_size = world_size
        self.skip = int(skip)
        self.decode = decode
        self.depth = depth
        self.fields = None if fields is None else frozenset(fields)
        self.verify = verify
        counts = [s.samples for s in self.index.shards]
        self._starts = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        self._refs: dict[int, list[_SampleRef]] = {}
        self._verified: set[int] = set()
        self._offsets_checked: set[int] = set()
        self._region_refs: dict[tuple[int, int], _SampleRef] = {}

    # --------------------------------------------------------------------------------------------- the order
    @property
    def total_samples(self) -> int:
        """Samples in the records (all shards)."""
        return int(self._starts[-1])

    def set_epoch(self, epoch: int) -> None:
        """Set the epoch whose shuffled order the next iteration follows."""
        self.epoch = int(epoch)

    def rank_world(self) -> tuple[int, int]:
        """The DDP (rank, world size): ``torch.distributed``'s when initialised, else the arguments."""
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            return torch.distributed.get_rank(), torch.distributed.get_world_size()
        world = 1 if self._world_size is None else int(self._world_size)
        rank = 0 if self._rank is None else int(self._rank)
        if world < 1 or not 0 <= rank < world:
            raise RecordsError(f"rank/world_size: expected 0 <= rank < world_size, found {rank} / {world}")
        return rank, world

    def epoch_order(self) -> np.ndarray:
        """Return the epoch order: ``(total_samples,) int64`` unshuffled indices ``g``, before ``skip``."""
        n = self.total_samples
        if not self.shuffle:
            return np.arange(n, dtype=np.int64)
        B = self.block_size
        n_blocks = -(-n // B)
        rng = np.random.default_rng([self.seed, self.epoch])
        parts = []
        for b in rng.permutation(n_blocks):
            idx = np.arange(b * B, min((b + 1) * B, n), dtype=np.int64)
            parts.append(np.random.default_rng([self.seed, self.epoch, int(b)]).permutation(idx))
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def _slot_positions(self, worker: int, num_workers: int) -> np.ndarray:
        rank, world = self.rank_world()
        order = self.epoch_order()[self.skip :]
        mine = order[rank::world]
        return mine[worker::num_workers]

    def __len__(self) -> int:
        """Samples this rank yields in an epoch (all its workers together)."""
        rank, world = self.rank_world()
        return len(range(rank, max(0, self.total_samples - self.skip), world))

    def has_member(self, field: str) -> np.ndarray:
        """Return ``(total_samples,) bool``: which samples hold the member ``field`` (``"action.position"``).

        Reads the shards' tar headers only (no data). Samples of a camera-only episode have no ``action.*``
        members (``meta.has_action`` false, :mod:`dynarend_data.records.layout`): ``has_member("action.position")``
        is how the trainer's fine-tuning phase finds the samples it can use.
        """
        out = np.zeros(self.total_samples, dtype=bool)
        for s in range(len(self.index.shards)):
            for j, ref in enumerate(self._shard_refs(s)):
                out[self._starts[s] + j] = any(_field(m.suffix) == field for m in ref.members)
        return out

    # ------------------------------------------------------------------------------------------------ reading
    def _shard_refs(self, s: int) -> list[_SampleRef]:
        refs = self._refs.get(s)
        if refs is None:
            entry: ShardEntry = self.index.shards[s]
            path = self.root / entry.name
            if self.verify and s not in self._verified:
                self._verify(path, entry)
                self._verified.add(s)
            refs = scan_shard(path)
            if len(refs) != entry.samples:
                raise RecordsError(f"{path}: holds {len(refs)} samples, index.json says {entry.samples}")
            self._refs[s] = refs
        return refs

    def _read_region(self, fh: Any, s: int, j: int, offsets: Sequence[int], pool: _BufferPool | None
                     ) -> tuple[_SampleRef, memoryview]:
        """Read sample ``j`` of shard ``s`` from its first header to the next sample's (``sample_offsets``)."""
        path = self.root / self.index.shards[s].name
        if s not in self._offsets_checked:  # before any allocation: reversed or huge offsets never reach np.empty
            problem = check_sample_offsets(offsets, self.index.shards[s].samples, os.fstat(fh.fileno()).st_size)
            if problem is not None:
                raise RecordsError(f"{self.root / 'index.json'}: shard {path.name}: {problem}")
            self._offsets_checked.add(s)
        start, end = int(offsets[j]), int(offsets[j + 1])
        fh.seek(start)
        region = (pool.get(end - start) if pool is not None else np.empty(end - start, np.uint8)).data
        if fh.readinto(region) != len(region):
            raise RecordsError(f"{path}: truncated sample {j} (index.json says it ends at byte {end})")
        known = self._region_refs.get((s, j))
        if known is not None:  # parsed in an earlier epoch: the same bytes (the shard is not rewritten in place)
            return known, region
        prefix: str | None = None
        members: list[_Member] = []
        grouper = MemberGrouper()
        try:
            for name, typeflag, offset, size in tar_headers(lambda p, n: bytes(region[p : p + n]), len(region)):
                _check_name(path, name, typeflag)
                pre, suffix, _, problem = grouper.add(name)
                if prefix not in (None, pre):
                    raise ValueError(f"sample {j} holds members of {prefix!r} and {pre!r}: index.json's "
                                     f"sample_offsets do not match the shard")
                if problem is not None:
                    raise RecordsError(f"{path}: {problem}")
                prefix = pre
                members.append(_Member(suffix, start + offset, size))
        except (ValueError, UnicodeDecodeError) as err:
            raise RecordsError(f"{path}: sample {j} at bytes {start}-{end}: not a readable tar sample: {err}") from err
        if prefix is None:
            raise RecordsError(f"{path}: sample {j} at bytes {start}-{end}: no tar member there (index.json's "
                               f"sample_offsets do not match the shard)")
        ref = _SampleRef(prefix, tuple(members))
        self._region_refs[(s, j)] = ref
        return ref, region

    def verify_all(self) -> None:
        """Check every shard's size and sha256 against the index now (each shard once; later reads skip it).

        Training calls this before its first step, so a damaged shard stops it before anything is trained, and the
        DataLoader workers (copies of this object) do not hash the shards again.

        Raises:
            RecordsError: naming the first shard whose size or sha256 differs from ``index.json``.
        """
        for s, entry in enumerate(self.index.shards):
            if s not in self._verified:
                self._verify(self.root / entry.name, entry)
                self._verified.add(s)

    @staticmethod
    def _verify(path: Path, entry: ShardEntry) -> None:
        try:
            size = path.stat().st_size
            if size != entry.bytes:
                raise RecordsError(f"{path}: {size} bytes, index.json says {entry.bytes}: the shard is damaged or "
                                   f"was replaced (rebuild the records)")
            h = hashlib.sha256()
            with open(path, "rb") as fh:
                while chunk := fh.read(1 << 22):
                    h.update(chunk)
        except OSError as err:
            raise RecordsError(f"{path}: cannot read the shard: {err.strerror or err}") from err
        if h.hexdigest() != entry.sha256:
            raise RecordsError(f"{path}: sha256 {h.hexdigest()} differs from index.json's {entry.sha256}: the shard "
                               f"is damaged (rebuild the records)")

    def _locate(self, g: int) -> tuple[int, int]:
        s = int(np.searchsorted(self._starts, g, side="right")) - 1
        return s, int(g - self._starts[s])

    def _read(self, files: OrderedDict[int, Any], s: int, j: int, g: int, pool: _BufferPool | None = None
              ) -> dict[str, Any]:
        fh = files.get(s)
        if fh is None:
            fh = open(self.root / self.index.shards[s].name, "rb", buffering=0)  # noqa: SIM115 - closed by the LRU
            files[s] = fh
            while len(files) > _OPEN_FILES:
                files.popitem(last=False)[1].close()
        else:
            files.move_to_end(s)
        name = self.index.shards[s].name
        offsets = self.index.shards[s].sample_offsets
        region: memoryview | None = None
        if s not in self._refs and offsets is not None and len(offsets) == self.index.shards[s].samples + 1:
            # The index knows where the sample lies: read it (headers included) in one go and parse its headers
            # from memory; no scan of the shard's headers (one disk seek per member when the cache is cold).
            if self.verify and s not in self._verified:
                self._verify(self.root / name, self.index.shards[s])
                self._verified.add(s)
            ref, region = self._read_region(fh, s, j, offsets, pool)
        else:
            ref = self._shard_refs(s)[j]
        where = f"{self.root / name}: {ref.prefix}."
        sample: dict[str, Any] = {"__shard__": name, "__index__": g}
        wanted = [m for m in ref.members
                  if self.fields is None or _field(m.suffix) == "meta" or _field(m.suffix) in self.fields]
        if not wanted:
            pass
        elif region is not None:
            base = offsets[j] if offsets is not None else 0
            for m in wanted:
                rel = m.offset - base
                sample[_field(m.suffix)] = decode_member(m.suffix, region[rel : rel + m.size], where=where)
        elif len(wanted) == len(ref.members):  # the whole sample: one read, members are slices of one buffer
            start = ref.members[0].offset
            end = ref.members[-1].offset + ref.members[-1].size
            fh.seek(start)
            # not zero-filled (unlike a bytearray), recycled when free: read straight into it
            view = (pool.get(end - start) if pool is not None else np.empty(end - start, np.uint8)).data
            if fh.readinto(view) != len(view):
                raise RecordsError(f"{where}: truncated sample")
            for m in wanted:
                rel = m.offset - start
                sample[_field(m.suffix)] = decode_member(m.suffix, view[rel : rel + m.size], where=where)
        else:
            for m in wanted:
                fh.seek(m.offset)
                one = np.empty(m.size, np.uint8).data
                if fh.readinto(one) != m.size:
                    raise RecordsError(f"{where}{m.suffix}: truncated member")
                sample[_field(m.suffix)] = decode_member(m.suffix, one, where=where)
        meta = sample.get("meta")
        if isinstance(meta, dict) and isinstance(meta.get("key"), str):
            sample["__key__"] = meta["key"]
        else:
            try:
                ep, frame = decode_prefix(ref.prefix)
                sample["__key__"] = f"{ep}/{frame:06d}"
            except ValueError:
                sample["__key__"] = ref.prefix
        if self.depth == "metres" and isinstance(meta, dict):
            scale = float(meta.get("depth_scale", 1.0))
            for f in ("t.depth", "k.depth"):
                d = sample.get(f)
                if isinstance(d, np.ndarray):
                    sample[f] = d.astype(np.float32) * np.float32(scale) if d.dtype == np.uint16 else \
                        d.astype(np.float32)
        if self.decode == "torch":
            sample = {k: _to_torch(v) for k, v in sample.items()}
        return sample

    def iter_positions(self, positions: Sequence[int] | np.ndarray) -> Iterator[dict[str, Any]]:
        """Yield the samples at unshuffled indices ``positions``, in that order (read in file order per block)."""
        files: OrderedDict[int, Any] = OrderedDict()
        chunk = max(1, self.block_size)
        pool = _BufferPool(2 * chunk + 4)  # a block in flight, plus what the consumer holds (a batch, a prefetch)
        try:
            pos = np.asarray(positions, dtype=np.int64)
            for a in range(0, len(pos), chunk):
                block = pos[a : a + chunk]
                located = [self._locate(int(g)) for g in block]
                if all(x < y for x, y in itertools.pairwise(located)):  # already in file order: no need to hold
                    for k in range(len(block)):                        # the block (fewer live buffers)
                        yield self._read(files, *located[k], int(block[k]), pool)
                    continue
                got: dict[int, dict[str, Any]] = {}
                for k in sorted(range(len(block)), key=lambda k: located[k]):
                    s, j = located[k]
                    got[k] = self._read(files, s, j, int(block[k]), pool)
                for k in range(len(block)):
                    yield got.pop(k)
        finally:
            for fh in files.values():
                fh.close()

    def __iter__(self) -> Iterator[dict[str, Any]]:
        """Yield this (rank, worker)'s samples of the current epoch, after ``skip``."""
        info = torch.utils.data.get_worker_info()
        worker, num_workers = (0, 1) if info is None else (info.id, info.num_workers)
        yield from self.iter_positions(self._slot_positions(worker, num_workers))
