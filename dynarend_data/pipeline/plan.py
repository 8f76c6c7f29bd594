"""The plan of a run: for every recording, which stages are done and which still have to run, and why.

A stage's output is done when the manifest it wrote records the config hash of the job's stage config and the hash
of the inputs it has now (make/Snakemake-style, but by content, not by time):

* ingest: ``work/<id>/dataset/dataset.json`` has ``stages.ingest`` with the config hash and the input hash
  ``sha256(sha256 of the recording)`` (as :func:`~dynarend_data.ingest.run.run_ingest` records it), and the
  episode is there;
* keyframe: ``stages.keyframe`` with the config hash and the hash over the episode's ``episode.json``;
* augment: ``stages.augment`` with the config hash and the hash of the episode's ``keyframes.json``;
* records: ``work/<id>/records/index.json`` with the records config hash and the dataset hash
  (:func:`~dynarend_data.records.build.dataset_hash`) of the work dataset.

A stage after one that runs runs too. Recording hashes are cached by (path, size, mtime) in
``<output>/.pipeline/hashes.json``, as DVC does, so a rerun does not reread every recording.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynarend_data.dataset.hashes import augment_input_hash, keyframes_input_hash
from dynarend_data.dataset.layout import EPISODE_FILE, KEYFRAMES_FILE, augment_dir, episode_dir
from dynarend_data.errors import DynarendError, PipelineError
from dynarend_data.formats.dataset import DatasetManifest
from dynarend_data.formats.pipeline import STAGE_NAMES, AugmentStarted, HashCacheFile
from dynarend_data.pipeline.job import Job, Source, StageConfigs, expand_sources

__all__ = ["AUGMENT_MARKER", "HashCache", "Plan", "Step", "TaskSpec", "plan_job"]

AUGMENT_MARKER = AugmentStarted.FILENAME


@dataclass(frozen=True)
class Step:
    """One stage of one recording: whether it runs, why, and whether it replaces an existing output."""

    stage: str
    todo: bool
    reason: str
    overwrite: bool = False
    off: bool = False


@dataclass(frozen=True)
class TaskSpec:
    """One recording's work: everything a worker process needs (picklable)."""

    id: str
    recording: Path
    kind: str
    work: Path
    steps: tuple[Step, ...]
    configs: StageConfigs
    threads: int = 1

    @property
    def dataset(self) -> Path:
        """The recording's own dataset folder."""
        return self.work / "dataset"

    @property
    def records(self) -> Path:
        """The recording's own records folder."""
        return self.work / "records"

    @property
    def todo(self) -> list[Step]:
        """The steps that run."""
        return [s for s in self.steps if s.todo]

    def with_steps(self, stages: Sequence[str]) -> TaskSpec:
        """The same task limited to ``stages`` (the others are left as they are: not run, not reported)."""
        return TaskSpec(self.id, self.recording, self.kind, self.work,
                        tuple(s for s in self.steps if s.stage in stages), self.configs, self.threads)


@dataclass
class Plan:
    """The tasks of a run, in episode-id order."""

    job: Job
    tasks: list[TaskSpec]
    forced: tuple[str, ...] = ()
    notes: list[str] = field(default_factory=list)
    hashes: HashCache | None = None
    signatures: dict[str, str] = field(default_factory=dict)  # recording path -> stat signature at planning

    def remember(self, recording: Path, sha256: str) -> None:
        """Cache the sha256 ingest found for ``recording`` under its signature at planning time; save the cache."""
        sig = self.signatures.get(str(recording))
        if self.hashes is not None and sig is not None:
            self.hashes.data[str(recording)] = [sig, sha256]
            self.hashes.dirty = True

    @property
    def todo(self) -> list[TaskSpec]:
        """Tasks with at least one step to run."""
        return [t for t in self.tasks if t.todo]

    def to_text(self) -> str:
        """The plan for people: one row per recording, one column per stage (``run (why)`` or ``done``)."""
        from dynarend_data.pipeline.report import table

        header = ["recording", "kind", *STAGE_NAMES]
        rows = []
        for t in self.tasks:
            cells = []
            for s in t.steps:
                cells.append("off" if s.off and not s.todo else (f"run: {s.reason}" if s.todo else "done"))
            rows.append([t.id, t.kind, *cells])
        n_steps = sum(len(t.todo) for t in self.tasks)
        lines = [f"job {self.job.spec.name!r} ({self.job.path}) -> {self.job.output}", *self.notes]
        lines += table(header, rows)
        lines.append(f"{len(self.todo)} of {len(self.tasks)} recording(s) to process, {n_steps} stage run(s); "
                     f"then merge into {self.job.dataset} and {self.job.records}")
        return "\n".join(lines)


class HashCache:
    """sha256 of recordings, cached by a stat signature (path, size, mtime of each file)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.data: dict[str, list[str]] = {}
        if path is not None and path.is_file():
            with contextlib.suppress(DynarendError):  # a cache: an old or damaged file only costs a re-hash
                self.data = {k: list(v) for k, v in HashCacheFile.load(path).hashes.items()}
        self.dirty = False

    @staticmethod
    def signature(p: Path) -> str:
        """A digest of the relative names, sizes and mtimes of the recording's files."""
        files = [p] if p.is_file() else sorted(q for q in p.rglob("*") if q.is_file())
        h = hashlib.sha256()
        for f in files:
            st = f.stat()
            h.update(f"{f.relative_to(p) if f != p else ''}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        return h.hexdigest()

    def sha256(self, p: Path) -> str:
        """The recording's sha256 (as ingest computes it), from the cache when its files did not change."""
        from dynarend_data.dataset.hashes import sha256_of

        sig = self.signature(p)
        hit = self.data.get(str(p))
        if hit is not None and hit[0] == sig:
            return hit[1]
        digest = sha256_of(p)
        self.data[str(p)] = [sig, digest]
        self.dirty = True
        return digest

    def save(self) -> None:
        """Write the cache (when it changed and has a path)."""
        if self.path is not None and self.dirty:
            HashCacheFile(hashes={k: (v[0], v[1]) for k, v in self.data.items()}).save(self.path)
            self.dirty = False


def _load_manifest(path: Path) -> DatasetManifest | None:
    try:
        return DatasetManifest.load(path)
    except DynarendError:
        return None


def _keyframe_input_hash(episode_dir: Path) -> str:
    return keyframes_input_hash([episode_dir])  # the hash run_keyframes records (one definition, dataset.hashes)


def _augment_input_hash(episode_dir: Path) -> str:
    return augment_input_hash([episode_dir])  # the hash run_augment records


def _augment_marker(work: Path) -> dict[str, Any]:
    """The interrupted augment run's hashes (``AugmentStarted``), or {} when there is no readable marker."""
    try:
        return AugmentStarted.load(work / AUGMENT_MARKER).model_dump()
    except DynarendError:
        return {}


def _plan_one(src: Source, job: Job, force: Sequence[str], hashes: HashCache, threads: int) -> TaskSpec:
    cfgs = job.configs
    work = job.work / src.id
    ds = work / "dataset"
    ep = episode_dir(ds, src.id)
    man = _load_manifest(ds / DatasetManifest.FILENAME)
    steps: list[Step] = []
    upstream: str | None = None  # the first stage that runs

    def add(stage: str, why: str | None, overwrite: bool = False) -> None:
        nonlocal upstream
        if why is None and upstream is None:
            steps.append(Step(stage, False, "up to date"))
            return
        if why is None:
            why = f"after {upstream}"
        steps.append(Step(stage, True, why, overwrite))
        upstream = upstream or stage

    def recorded(stage: str, config: str, inputs: str) -> str | None:
        """None when the stage's record matches, else why not."""
        if stage in force:
            return "forced"
        rec = man.stages.get(stage) if man is not None else None
        if rec is None:
            return "no output"
        if rec.config_hash != config:
            return "config changed"
        if rec.input_hash != inputs:
            return "input changed"
        return None

    # ingest
    if man is None:
        add("ingest", "forced" if "ingest" in force else "no output")
    else:
        try:
            source = hashlib.sha256(hashes.sha256(src.path).encode()).hexdigest()
        except OSError:  # unreadable now: ingest runs and reports it, naming the file
            source = ""
        why = recorded("ingest", cfgs.hash("ingest"), source)
        if why is None and ([e.id for e in man.episodes] != [src.id] or not (ep / EPISODE_FILE).is_file()):
            why = "output incomplete"
        add("ingest", why)
    # keyframe
    if upstream is not None:
        add("keyframe", None, True)
    else:
        why = recorded("keyframe", cfgs.hash("keyframe"), _keyframe_input_hash(ep))
        if why is None and not (ep / KEYFRAMES_FILE).is_file():
            why = "output incomplete"
        add("keyframe", why, True)
    # augment
    if cfgs.augment is None:
        stale = augment_dir(ds).exists() or (man is not None and "augment" in man.stages)
        if "augment" in force:
            raise PipelineError(f"--force augment: the augment stage is off in {job.path} (stages.augment)")
        if stale:
            add("augment", "remove the output of an earlier augment (the stage is off)")
        else:
            steps.append(Step("augment", False, "off", off=True))
    else:
        marker = _augment_marker(work)
        if upstream is not None:
            add("augment", None, True)
        else:
            inputs = _augment_input_hash(ep)
            why = recorded("augment", cfgs.hash("augment"), inputs)
            if why is None and (work / AUGMENT_MARKER).exists():
                why = f"interrupted ({AUGMENT_MARKER} left by a run that did not finish)"
            resume = marker.get("config_hash") == cfgs.hash("augment") and marker.get("input_hash") == inputs
            add("augment", why, overwrite=why is not None and (why == "forced" or not resume))
    # records
    if cfgs.records is None:
        if "records" in force:
            raise PipelineError(f"--force records: the records stage is off in {job.path} (stages.records)")
        steps.append(Step("records", False, "off", off=True))
    else:
        from dynarend_data.formats.records import RecordsIndex

        index_path = work / "records" / RecordsIndex.FILENAME
        exists = index_path.is_file()
        if upstream is not None:
            add("records", None, exists)
        elif "records" in force:
            add("records", "forced", exists)
        else:
            from dynarend_data.records.build import dataset_hash

            try:
                index: RecordsIndex | None = RecordsIndex.load(index_path) if exists else None
            except DynarendError:
                index = None
            if index is None:
                add("records", "no output", exists)
            elif index.config_hash != cfgs.hash("records"):
                add("records", "config changed", True)
            else:
                try:
                    same = index.dataset_hash == dataset_hash(ds)
                except DynarendError:
                    same = False
                add("records", None if same else "input changed", True)
    return TaskSpec(src.id, src.path, src.kind, work, tuple(steps), cfgs, threads)


def plan_job(job: Job, *, force: Sequence[str] = (), workers: int = 1, save_hashes: bool = True) -> Plan:
    """Plan a run of ``job``: expand its sources and decide, per recording and stage, what runs.

    Args:
        job: the loaded job.
        force: stages to run again for every recording (the stages after them run too).
        workers: worker processes the run uses (sets the threads each task may use).
        save_hashes: write the recording hash cache (False for ``--dry-run``, which writes nothing).

    Raises:
        PipelineError: a bad source, an unknown stage in ``force``, or a forced stage that is off.
    """
    unknown = [s for s in force if s not in STAGE_NAMES]
    if unknown:
        raise PipelineError(f"--force {unknown[0]}: expected a stage: {', '.join(STAGE_NAMES)}")
    sources = expand_sources(job)
    hashes = HashCache(job.output / ".pipeline" / "hashes.json")
    threads = max(1, (os.cpu_count() or 1) // max(1, workers))
    tasks = [_plan_one(s, job, tuple(force), hashes, threads) for s in sorted(sources, key=lambda s: s.id)]
    signatures = {str(t.recording): HashCache.signature(t.recording) for t in tasks if t.todo and t.todo[0].stage ==
                  "ingest"}
    if save_hashes:
        hashes.save()
    return Plan(job=job, tasks=tasks, forced=tuple(force), hashes=hashes, signatures=signatures)
