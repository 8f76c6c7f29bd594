"""The records checks of ``dynarend validate`` (``RECORDS/`` with ``index.json``).

* ``manifest`` (the index), ``shards`` (presence, bytes, sha256, sample count against the index; shards the index
  does not list), ``members`` (the member rules of :mod:`dynarend_data.records.members`, those the training reader
  applies: safe names, regular files, WebDataset keys, contiguous samples, no suffix twice) and ``samples`` (each
  decodes with the reader's :func:`~dynarend_data.records.layout.decode_member`, has the layout's members, shapes
  and dtypes (:func:`dynarend_data.records.layout.check_sample`), finite values, depth in a plausible range, binary
  masks, rigid poses, unit quaternions, unique keys).

The thresholds are fields of :class:`~dynarend_data.validate.config.ValidateConfig`.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import DynarendError
from dynarend_data.formats import DatasetManifest, RecordsIndex
from dynarend_data.progress import track
from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.geometry_checks import _bad_transforms, _frames_text
from dynarend_data.validate.report import ValidationReport, load_manifest, summary_stats

__all__ = ["check_records"]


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


_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.%\-/]+$")


@dataclass
class _Sample:
    """A sample being read from a shard."""

    prefix: str
    members: dict[str, bytes] = field(default_factory=dict)


def _iter_samples(path: Path, report: ValidationReport) -> Iterator[_Sample]:
    """Yield a shard's samples in order, recording member problems; stops (with an error) at a corrupt tar.

    The tar is parsed by the reader's own header parser and member rules (:mod:`dynarend_data.records.members`), so
    what validate accepts is what :class:`~dynarend_data.records.reader.RecordsDataset` reads.
    """
    import os

    from dynarend_data.records.members import MemberGrouper, member_problem, tar_members

    where = path
    current: _Sample | None = None
    grouper = MemberGrouper()
    samples = 0
    try:
        with open(path, "rb") as fh:
            for name, typeflag, offset, size in tar_members(fh):
                problem = member_problem(name, typeflag)
                if problem is not None:  # what the reader refuses: an error, and skipped here
                    report.error("members", where, f"member {name!r}: {problem[1]}")
                    continue
                if not _SAFE_NAME.match(name):
                    report.warning("members", where, f"member {name!r}: characters outside "
                                   "[A-Za-z0-9_.%-/] (some tools mangle them)")
                prefix, suffix, new, grouping = grouper.add(name)
                if grouping is not None:
                    report.error("members", where, grouping)
                data = os.pread(fh.fileno(), size, offset)
                if len(data) != size:
                    raise ValueError(f"member {name!r} ends early ({len(data)} of {size} bytes)")
                if new:
                    if current is not None:
                        yield current
                    samples += 1
                    current = _Sample(prefix)
                assert current is not None
                current.members[suffix] = data
    except (OSError, ValueError, UnicodeDecodeError) as err:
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
    from dynarend_data.records.shards import sha256_file

    root = Path(root)
    report.ran("manifest")
    index: RecordsIndex | None = load_manifest(RecordsIndex, root / RecordsIndex.FILENAME, report)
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
            digest = sha256_file(path)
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
        report.summary["keyframes_per_episode"] = summary_stats(counts)
        report.series["keyframes_per_episode"] = [float(n) for n in counts]
    report.series["mask_coverage"] = coverage
    if coverage:
        report.summary["mask_coverage"] = summary_stats(coverage)
