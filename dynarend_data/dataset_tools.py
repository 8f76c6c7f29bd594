"""Dataset verbs: normalisation statistics, filter, episode-level split and merge (``dynarend dataset ...``).

* :func:`compute_stats` / :func:`write_stats`: per state and action field (``joint_pos``, ``joint_vel``,
  ``ee_pose``, ``gripper_open``, and ``action``: the next keyframe's end-effector pose + gripper, as the records
  build it) mean, std, min, max and the quantiles q01..q99, computed per episode and aggregated exactly as LeRobot
  does, by the LeRobot exporter's functions (:func:`~dynarend_data.export.lerobot.feature_stats`,
  :func:`~dynarend_data.export.lerobot.aggregate_stats`). Rows whose value is unknown (NaN joint velocities or
  poses, a gripper stored as 255, an action whose keyframe lacks a pose or a known gripper) are left out;
  ``count`` says how many rows each feature is over. Written to ``DATASET/stats.json``
  (:class:`~dynarend_data.formats.stats.DatasetStats`).
* :func:`filter_dataset`: a new dataset of the episodes chosen by id, instruction, length or validation result;
  every file hard-linked (copied where links fail), ``dataset.json`` listing only them.
* :func:`split_dataset`: an episode-level train / held-out split recorded in ``dataset.json``
  (:class:`~dynarend_data.formats.dataset.DatasetSplit`). A drawn split ranks the episodes by
  ``sha256(f"{seed}:{id}")``, so it is the same on every machine and version, and adding episodes never moves an
  existing one from one side to the other unless the held-out count changes.
* :func:`merge_datasets`: datasets merged into one (episode ids must not clash), hard links again.

Every output is written whole under a temporary name and renamed into place (:func:`dynarend_data.io.atomic_output`)
inside the output's writer lock; ``split`` and ``stats`` rewrite one file of the dataset atomically under the
dataset's lock.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.errors import DynarendError, FormatError
from dynarend_data.formats.dataset import DatasetManifest, DatasetSplit
from dynarend_data.formats.stats import STAT_NAMES, DatasetStats, FeatureStats, StatsTable
from dynarend_data.io import locked_output

if TYPE_CHECKING:
    from dynarend_data.formats.keyframes import KeyframesManifest

__all__ = [
    "DatasetToolError",
    "FilterCriteria",
    "ToolReport",
    "compute_stats",
    "filter_dataset",
    "load_dataset",
    "merge_datasets",
    "merge_stats",
    "split_dataset",
    "write_stats",
]

#: The features :func:`compute_stats` writes, in order.
FEATURES = ("joint_pos", "joint_vel", "ee_pose", "gripper_open", "action")
_POSE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw"]
_GRIPPER_UNKNOWN = 255


class DatasetToolError(DynarendError):
    """A dataset verb cannot do what it was asked (bad input, unknown episodes, a clash)."""


@dataclass
class ToolReport:
    """What a dataset verb wrote.

    Attributes:
        out: the dataset folder written (or changed).
        episodes: ids of its episodes.
        notes: lines worth telling (what was left out and why).
    """

    out: Path
    episodes: list[str]
    notes: list[str] = field(default_factory=list)


def load_dataset(dataset: Path) -> DatasetManifest:
    """``DATASET/dataset.json``, or a DatasetToolError naming the folder."""
    dataset = Path(dataset)
    try:
        return DatasetManifest.load(dataset / DatasetManifest.FILENAME)
    except FormatError as err:
        raise DatasetToolError(f"{dataset}: not a dataset: {err}") from err


# ------------------------------------------------------------------------------------------------ statistics
def _episode_fields(dataset: Path, episode: str, kf: KeyframesManifest | None) -> tuple[dict[str, np.ndarray],
                                                                                         dict[str, list[str]]]:
    """The known rows of each feature of one episode, and the names of their columns."""
    from dynarend_data.dataset.episodes import EpisodeReader

    try:
        reader = EpisodeReader(dataset / "episodes" / episode)
        st = reader.state()
    except FormatError as err:
        raise DatasetToolError(f"episode {episode!r}: {err}") from err
    T = len(st["t_ns"])
    joints = list(reader.manifest.robot.joint_names)
    names: dict[str, list[str]] = {"ee_pose": _POSE_NAMES, "gripper_open": ["gripper_open"],
                                   "action": [*_POSE_NAMES, "gripper_open"]}
    rows: dict[str, np.ndarray] = {}
    for key in ("joint_pos", "joint_vel"):
        if key in st:
            v = np.asarray(st[key], dtype=np.float64)
            rows[key] = v[~np.isnan(v).any(axis=1)]
            names[key] = joints if len(joints) == v.shape[1] else [f"{key}_{i}" for i in range(v.shape[1])]
    ee = np.asarray(st["ee_pose"], dtype=np.float64)
    ee_ok = np.asarray(~np.isnan(ee).any(axis=1))
    g = np.asarray(st["gripper_open"])
    g_ok: np.ndarray = np.asarray(g != _GRIPPER_UNKNOWN)
    rows["ee_pose"] = ee[ee_ok]
    rows["gripper_open"] = g[g_ok].astype(np.float64)
    if kf is not None and T:
        k = np.array([kf.target_of(t) for t in range(T)], dtype=np.int64)
        ok = ee_ok[k] & g_ok[k]
        rows["action"] = np.concatenate([ee[k], g[k, None].astype(np.float64)], axis=1)[ok]
    return rows, names


def _keyframes(dataset: Path, episode: str) -> KeyframesManifest | None:
    from dynarend_data.formats.keyframes import KeyframesManifest

    path = dataset / "episodes" / episode / KeyframesManifest.FILENAME
    if not path.is_file():
        return None
    try:
        return KeyframesManifest.load(path)
    except FormatError as err:
        raise DatasetToolError(f"episode {episode!r}: {err}") from err


def _table(agg: dict[str, dict[str, np.ndarray]], names: dict[str, list[str]], episodes: list[str]) -> StatsTable:
    feats = {}
    for key in FEATURES:
        if key not in agg:
            continue
        s = agg[key]
        feats[key] = FeatureStats(names=names[key], count=int(np.asarray(s["count"]).reshape(-1)[0]),
                                  **{n: [float(v) for v in np.asarray(s[n]).reshape(-1)] for n in STAT_NAMES})
    return StatsTable(episodes=episodes, features=feats)


def compute_stats(dataset: Path, episodes: Sequence[str] | None = None,
                  keyframes: dict[str, KeyframesManifest] | None = None) -> tuple[StatsTable, list[str]]:
    """The statistics table of ``episodes`` (default: every episode of ``dataset``) and notes on what is missing.

    Args:
        dataset: the dataset folder.
        episodes: the episodes to cover (sorted by id in the table).
        keyframes: their keyframes manifests when the caller has them (read from the episodes otherwise); an
            episode without ``keyframes.json`` contributes no ``action`` rows (a note says so).

    Returns:
        ``(table, notes)``.
    """
    from dynarend_data.export.lerobot import aggregate_stats, feature_stats

    dataset = Path(dataset)
    ids = sorted(episodes) if episodes is not None else sorted(e.id for e in load_dataset(dataset).episodes)
    per_episode: list[dict[str, dict[str, np.ndarray]]] = []
    names: dict[str, list[str]] = {}
    notes: list[str] = []
    no_kf = []
    for ep in ids:
        kf = keyframes[ep] if keyframes is not None and ep in keyframes else _keyframes(dataset, ep)
        if kf is None:
            no_kf.append(ep)
        rows, ep_names = _episode_fields(dataset, ep, kf)
        for key, n in ep_names.items():
            if key in rows and key in names and names[key] != n and len(names[key]) == len(n):
                notes.append(f"episode {ep!r}: {key} columns {n}, earlier episodes {names[key]}: stats combine them "
                             f"by position")
            elif key in rows and key in names and len(names[key]) != len(n):
                raise DatasetToolError(f"episode {ep!r}: {key} has {len(n)} columns, earlier episodes "
                                       f"{len(names[key])}: statistics need one width per field")
            names.setdefault(key, n)
        per_episode.append({k: feature_stats(v) for k, v in rows.items() if len(v)})
    if no_kf:
        notes.append(f"{len(no_kf)} episode(s) without keyframes.json ({', '.join(no_kf[:3])}): no action rows "
                     f"from them (run `dynarend keyframe {dataset}`)")
    agg = aggregate_stats(per_episode) if per_episode else {}
    missing = [k for k in FEATURES if k not in agg]
    if missing and ids:
        notes.append(f"no known values of {', '.join(missing)} in any episode: left out")
    return _table(agg, names, ids), notes


def merge_stats(tables: Sequence[StatsTable]) -> StatsTable:
    """One table from tables over disjoint episodes, aggregated as :func:`compute_stats` aggregates episodes."""
    from dynarend_data.export.lerobot import aggregate_stats

    parts = [{k: {**{n: np.asarray(getattr(f, n)) for n in STAT_NAMES}, "count": np.array([f.count])}
              for k, f in t.features.items() if f.count} for t in tables]
    names = {k: f.names for t in tables for k, f in t.features.items()}
    return _table(aggregate_stats(parts), names, sorted({e for t in tables for e in t.episodes}))


@locked_output("dataset", "dynarend dataset stats", create_parent=False)
def write_stats(dataset: Path) -> tuple[DatasetStats, list[str]]:
    """Compute the statistics of every episode of ``dataset`` and write ``DATASET/stats.json`` (atomically)."""
    from dynarend_data import __version__

    dataset = Path(dataset)
    table, notes = compute_stats(dataset)
    stats = DatasetStats(created_by=__version__, **dict(table))
    stats.save(dataset / DatasetStats.FILENAME)
    return stats, notes


# ------------------------------------------------------------------------------------------------ filter
@dataclass(frozen=True)
class FilterCriteria:
    """Which episodes :func:`filter_dataset` keeps (all criteria must hold; None: not a criterion).

    Attributes:
        episodes: these ids (each must exist).
        instruction: a regular expression searched in the episode's instruction.
        min_frames: at least this many frames.
        max_frames: at most this many frames.
        valid_only: only episodes ``dynarend validate`` finds no error in.
    """

    episodes: tuple[str, ...] | None = None
    instruction: str | None = None
    min_frames: int | None = None
    max_frames: int | None = None
    valid_only: bool = False


def _invalid_episodes(dataset: Path, ids: Sequence[str]) -> dict[str, str]:
    """Episode id -> its first validation error; an error outside every episode is a DatasetToolError."""
    from dynarend_data.validate.run import validate

    report = validate(dataset)
    bad: dict[str, str] = {}
    for f in report.findings:
        if f.severity != "error":
            continue
        parts = Path(f.path).parts
        ep = parts[1] if len(parts) > 1 and parts[0] in ("episodes", "augment") and parts[1] in ids else None
        if ep is None:
            raise DatasetToolError(f"--valid-only: {dataset}: validation found an error that is not an episode's "
                                   f"({f.path}: {f.message}); fix it or filter without --valid-only")
        bad.setdefault(ep, f"{f.path}: {f.message}")
    return bad


def select_episodes(dataset: Path, manifest: DatasetManifest, criteria: FilterCriteria,
                    log: Callable[[str], None] = lambda _m: None) -> list[str]:
    """The ids of the episodes of ``manifest`` that meet ``criteria``, in the dataset's order."""
    from dynarend_data.formats.episode import EpisodeManifest

    ids = [e.id for e in manifest.episodes]
    chosen = list(ids)
    if criteria.episodes is not None:
        unknown = [e for e in criteria.episodes if e not in ids]
        if unknown:
            raise DatasetToolError(f"--episodes: {', '.join(unknown)} not in {dataset / DatasetManifest.FILENAME} "
                                   f"(it lists {', '.join(ids[:8])}{', ...' if len(ids) > 8 else ''})")
        wanted = set(criteria.episodes)
        chosen = [e for e in chosen if e in wanted]
    frames = {e.id: e.frame_count for e in manifest.episodes}
    if criteria.min_frames is not None:
        chosen = [e for e in chosen if frames[e] >= criteria.min_frames]
    if criteria.max_frames is not None:
        chosen = [e for e in chosen if frames[e] <= criteria.max_frames]
    if criteria.instruction is not None:
        try:
            pattern = re.compile(criteria.instruction)
        except re.error as err:
            raise DatasetToolError(f"--instruction: not a regular expression: {criteria.instruction!r} ({err})") \
                from err
        kept = []
        for e in chosen:
            try:
                text = EpisodeManifest.load(dataset / "episodes" / e / EpisodeManifest.FILENAME).instruction
            except FormatError as err:
                raise DatasetToolError(f"episode {e!r}: {err}") from err
            if pattern.search(text):
                kept.append(e)
        chosen = kept
    if criteria.valid_only and chosen:
        bad = _invalid_episodes(dataset, chosen)
        for e, why in bad.items():
            log(f"left out {e}: {why}")
        chosen = [e for e in chosen if e not in bad]
    if not chosen:
        raise DatasetToolError(f"{dataset}: no episode of {len(ids)} meets the criteria ({_describe(criteria)})")
    return chosen


def _describe(c: FilterCriteria) -> str:
    parts = []
    if c.episodes is not None:
        parts.append(f"episodes {','.join(c.episodes)}")
    if c.instruction is not None:
        parts.append(f"instruction ~ {c.instruction!r}")
    if c.min_frames is not None:
        parts.append(f">= {c.min_frames} frames")
    if c.max_frames is not None:
        parts.append(f"<= {c.max_frames} frames")
    if c.valid_only:
        parts.append("valid only")
    return ", ".join(parts) or "none"


def _check_out(out: Path, sources: Sequence[Path], overwrite: bool) -> None:
    import os

    for src in sources:
        if os.path.realpath(out) == os.path.realpath(src):
            raise DatasetToolError(f"--out {out}: is the input dataset {src}; write a new folder")
    if out.exists() and not overwrite:
        raise DatasetToolError(f"{out} exists: pass --overwrite or choose another --out")


def _link_episodes(src: Path, dst: Path, ids: Sequence[str]) -> None:
    """Hard-link ``episodes/<id>`` and ``augment/<id>`` of ``ids`` from the dataset ``src`` into ``dst``."""
    from dynarend_data.pipeline.merge import link_tree

    for e in ids:
        link_tree(src / "episodes" / e, dst / "episodes" / e)
        if (src / "augment" / e).is_dir():
            link_tree(src / "augment" / e, dst / "augment" / e)


def _sub_split(split: DatasetSplit | None, ids: Sequence[str]) -> DatasetSplit | None:
    if split is None:
        return None
    keep = set(ids)
    return split.model_copy(update={"train": [e for e in split.train if e in keep],
                                    "held_out": [e for e in split.held_out if e in keep]})


@locked_output("out", "dynarend dataset filter", inputs=("dataset",))
def filter_dataset(dataset: Path, out: Path, criteria: FilterCriteria, *, overwrite: bool = False,
                   log: Callable[[str], None] = lambda _m: None) -> ToolReport:
    """Write the episodes of ``dataset`` that meet ``criteria`` as the new dataset ``out`` (hard links).

    The new ``dataset.json`` keeps the source's cameras, stage records and workspace, and its split restricted to
    the kept episodes. ``stats.json`` is not carried over (it covered other episodes): run ``dataset stats``.
    """
    from dynarend_data.io import atomic_output

    dataset, out = Path(dataset), Path(out)
    manifest = load_dataset(dataset)
    _check_out(out, [dataset], overwrite)
    ids = select_episodes(dataset, manifest, criteria, log)
    keep = set(ids)
    new = manifest.model_copy(update={"episodes": [e for e in manifest.episodes if e.id in keep],
                                      "split": _sub_split(manifest.split, ids)})
    new = DatasetManifest.model_validate(new.model_dump())
    with atomic_output(out, overwrite=overwrite, is_dir=True) as tmp:
        _link_episodes(dataset, tmp, ids)
        new.save(tmp / DatasetManifest.FILENAME)
    notes = [f"kept {len(ids)} of {len(manifest.episodes)} episodes"]
    if new.split is not None and not new.split.held_out:
        notes.append("the split's held-out episodes were all filtered out: the new dataset has none held out")
    return ToolReport(out=out, episodes=ids, notes=notes)


# ------------------------------------------------------------------------------------------------ split
def draw_split(ids: Sequence[str], held_out: float, seed: int) -> DatasetSplit:
    """A reproducible split of ``ids``: ``round(held_out * n)`` episodes (at least 1, at most n - 1) held out."""
    if not 0 < held_out < 1:
        raise DatasetToolError(f"--held-out: expected a fraction between 0 and 1 (exclusive), found {held_out}")
    n = len(ids)
    if n < 2:
        raise DatasetToolError(f"--held-out: the dataset has {n} episode(s); an episode-level split needs at least 2")
    k = min(n - 1, max(1, round(held_out * n)))
    ranked = sorted(ids, key=lambda e: hashlib.sha256(f"{seed}:{e}".encode()).hexdigest())
    held = set(ranked[:k])
    return DatasetSplit(train=[e for e in ids if e not in held], held_out=[e for e in ids if e in held], seed=seed,
                        held_out_fraction=held_out)


@locked_output("dataset", "dynarend dataset split", create_parent=False)
def split_dataset(dataset: Path, *, held_out: float | None = None, seed: int = 0,
                  held_out_episodes: Sequence[str] | None = None) -> DatasetSplit:
    """Record an episode-level split in ``DATASET/dataset.json`` (replacing an earlier one) and return it.

    Args:
        dataset: the dataset folder.
        held_out: fraction of episodes to hold out, drawn with ``seed`` (:func:`draw_split`).
        seed: seed of the draw.
        held_out_episodes: hold out exactly these (instead of ``held_out``).
    """
    dataset = Path(dataset)
    manifest = load_dataset(dataset)
    ids = sorted(e.id for e in manifest.episodes)
    if (held_out is None) == (held_out_episodes is None):
        raise DatasetToolError("dataset split: pass either --held-out FRACTION or --held-out-episodes A,B")
    if held_out_episodes is not None:
        unknown = [e for e in held_out_episodes if e not in ids]
        if unknown:
            raise DatasetToolError(f"--held-out-episodes: {', '.join(unknown)} not in "
                                   f"{dataset / DatasetManifest.FILENAME} (it lists {', '.join(ids[:8])}"
                                   f"{', ...' if len(ids) > 8 else ''})")
        held = set(held_out_episodes)
        if not held or held == set(ids):
            raise DatasetToolError(f"--held-out-episodes: expected some but not all of the {len(ids)} episodes, "
                                   f"found {len(held)}")
        split = DatasetSplit(train=[e for e in ids if e not in held], held_out=[e for e in ids if e in held])
    else:
        assert held_out is not None
        split = draw_split(ids, held_out, seed)
    manifest.model_copy(update={"split": split}).save(dataset / DatasetManifest.FILENAME)
    return split


# ------------------------------------------------------------------------------------------------ merge
def _merged_stages(manifests: Sequence[DatasetManifest]) -> dict[str, Any]:
    """The stage records every part has with one config (their input hashes combined); the others left out."""
    from dynarend_data import __version__
    from dynarend_data.formats.common import StageRecord

    out = {}
    for name in manifests[0].stages:
        recs = [m.stages.get(name) for m in manifests]
        if any(r is None for r in recs) or len({r.config_hash for r in recs if r is not None}) != 1:
            continue
        ok = [r for r in recs if r is not None]
        inputs = hashlib.sha256("\n".join(r.input_hash for r in ok).encode()).hexdigest()
        out[name] = StageRecord(config_hash=ok[0].config_hash, input_hash=inputs,
                                finished_at=max(r.finished_at for r in ok), version=__version__)
    return out


@locked_output("out", "dynarend dataset merge", inputs=("parts",))
def merge_datasets(parts: Sequence[Path], out: Path, *, overwrite: bool = False) -> ToolReport:
    """Merge the datasets ``parts`` into the new dataset ``out`` (hard links); episode ids must not clash.

    Cameras: in order of first appearance. Stage records: those every part has with one config. Workspace: the
    union of the parts' boxes. Split: the union of the parts' splits when every part has one, else none (a note
    says so: run ``dataset split`` on the merged dataset).
    """
    from dynarend_data import __version__
    from dynarend_data.errors import ConfigError
    from dynarend_data.geometry.workspace import union_workspace
    from dynarend_data.io import atomic_output

    parts, out = [Path(p) for p in parts], Path(out)
    if len(parts) < 2:
        raise DatasetToolError(f"dataset merge: expected at least 2 datasets, found {len(parts)}")
    manifests = [load_dataset(p) for p in parts]
    _check_out(out, parts, overwrite)
    owner: dict[str, Path] = {}
    clashes = []
    for p, m in zip(parts, manifests):
        for e in m.episodes:
            if e.id in owner:
                clashes.append(f"{e.id} ({owner[e.id]} and {p})")
            owner.setdefault(e.id, p)
    if clashes:
        raise DatasetToolError(f"dataset merge: episode ids clash: {', '.join(clashes[:5])}"
                               f"{f' and {len(clashes) - 5} more' if len(clashes) > 5 else ''}; rename or filter "
                               f"one side first")
    cameras: list[str] = []
    for m in manifests:
        cameras += [c for c in m.cameras if c not in cameras]
    try:
        workspace = union_workspace([m.workspace for m in manifests])
    except ConfigError as err:
        raise DatasetToolError(f"dataset merge: {err}") from err
    notes: list[str] = []
    split = None
    if all(m.split is not None for m in manifests):
        split = DatasetSplit(train=[e for m in manifests for e in m.split.train],  # type: ignore[union-attr]
                             held_out=[e for m in manifests for e in m.split.held_out])  # type: ignore[union-attr]
    elif any(m.split is not None for m in manifests):
        notes.append("not every dataset has a split: the merged dataset has none (run `dynarend dataset split`)")
    episodes = sorted((e for m in manifests for e in m.episodes), key=lambda e: e.id)
    merged = DatasetManifest(created_by=__version__, episodes=episodes, cameras=cameras,
                             stages=_merged_stages(manifests), workspace=workspace, split=split)
    with atomic_output(out, overwrite=overwrite, is_dir=True) as tmp:
        for p, m in zip(parts, manifests):
            _link_episodes(p, tmp, [e.id for e in m.episodes])
        merged.save(tmp / DatasetManifest.FILENAME)
    return ToolReport(out=out, episodes=[e.id for e in episodes], notes=notes)

