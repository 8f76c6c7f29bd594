"""One recording's stages, as one task of an executor: ingest -> keyframe -> augment -> records, in its work folder.

:func:`run_task` never raises for a failing stage: a stage's :class:`~dynarend_data.errors.DynarendError` (already
wrapped once, at that stage's boundary, naming the file) is recorded as the stage's error, the later stages are
``not-run``, and the result goes back to the driver, so one bad recording does not stop the others. Anything
else is a bug; it is recorded the same way, with its traceback.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import shutil
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dynarend_data.errors import DynarendError
from dynarend_data.formats.pipeline import RecordingRun, StageRun
from dynarend_data.pipeline.plan import AUGMENT_MARKER, Step, TaskSpec

__all__ = ["Event", "clean_partials", "failed_run", "run_task"]

#: ``(kind, recording id, stage, status)``: kind is ``start`` or ``end``; status is the StageRun status at ``end``.
Event = tuple[str, str, str, str]


def clean_partials(folder: Path) -> list[Path]:
    """Remove what killed atomic writes left under ``folder`` (``.<name>.*.partial`` folders, ``.<name>*.tmp`` files).

    Only safe while nothing else writes there: the runner holds the output folder's lock.
    """
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for root, dirs, files in os.walk(folder):
        for d in list(dirs):
            if d.startswith(".") and d.endswith(".partial"):
                shutil.rmtree(Path(root) / d, ignore_errors=True)
                dirs.remove(d)
                removed.append(Path(root) / d)
        for f in files:
            if f.startswith(".") and f.endswith(".tmp"):
                with contextlib.suppress(FileNotFoundError):
                    (Path(root) / f).unlink()
                removed.append(Path(root) / f)
    return removed


def _ingest(spec: TaskSpec, step: Step, warnings: list[str]) -> None:
    from dynarend_data.ingest.run import run_ingest

    spec.work.mkdir(parents=True, exist_ok=True)
    report = run_ingest(spec.configs.ingest, [spec.recording], spec.dataset, episode_id=spec.id)
    warnings += report.warnings


def _keyframe(spec: TaskSpec, step: Step, warnings: list[str]) -> None:
    from dynarend_data.keyframes.stage import run_keyframes

    report = run_keyframes(spec.configs.keyframe, spec.dataset, overwrite=True)
    warnings += report.warnings


def _augment(spec: TaskSpec, step: Step, warnings: list[str]) -> None:
    from dynarend_data.dataset.hashes import augment_input_hash
    from dynarend_data.dataset.layout import augment_dir, episode_dir
    from dynarend_data.formats.base import config_hash
    from dynarend_data.formats.dataset import DatasetManifest

    cfg = spec.configs.augment
    if cfg is None:  # the stage is off: remove what an earlier run with it on wrote
        shutil.rmtree(augment_dir(spec.dataset), ignore_errors=True)
        path = spec.dataset / DatasetManifest.FILENAME
        man = DatasetManifest.load(path)
        if "augment" in man.stages:
            man.model_copy(update={"stages": {k: v for k, v in man.stages.items() if k != "augment"}}).save(path)
        return
    from dynarend_data.augment.stage import run_augment
    from dynarend_data.formats.pipeline import AugmentStarted

    AugmentStarted(config_hash=config_hash(cfg), input_hash=augment_input_hash([episode_dir(spec.dataset, spec.id)]),
                   started_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
                   ).save(spec.work / AUGMENT_MARKER)
    report = run_augment(cfg, spec.dataset, overwrite=step.overwrite, log=warnings.append)
    warnings += [f"augment: {f}" for f in report.failures]
    # done: dataset.json records the stage. Until the marker is gone the planner counts the stage as interrupted
    # (a killed forced run leaves the old record beside a half-rewritten augment/ folder)
    (spec.work / AUGMENT_MARKER).unlink(missing_ok=True)


def _records(spec: TaskSpec, step: Step, warnings: list[str]) -> None:
    from dynarend_data.records.build import build_records

    assert spec.configs.records is not None
    report = build_records(spec.configs.records, spec.dataset, spec.records, overwrite=step.overwrite,
                           workers=spec.threads)
    if report.skipped:
        warnings.append(f"records: {len(report.skipped)} frame(s) skipped, e.g. {report.skipped[0]}")


_STAGES: dict[str, Callable[[TaskSpec, Step, list[str]], None]] = {
    "ingest": _ingest, "keyframe": _keyframe, "augment": _augment, "records": _records,
}


def run_task(spec: TaskSpec, events: Any = None) -> RecordingRun:
    """Run the steps of ``spec`` that are to do, in order; return what happened (never raises for a stage).

    Args:
        spec: the task.
        events: an object with ``put`` (e.g. a queue) that receives an :data:`Event` as each stage starts and ends;
            None for none.

    Returns:
        The recording's run: status ``done`` or ``failed`` (with the first error) and one entry per stage.
    """
    os.environ.setdefault("DYNAREND_NO_PROGRESS", "1")  # one bar, the driver's
    clean_partials(spec.work)  # a killed earlier run's temporaries (the stages resume from their complete parts)
    stages: list[StageRun] = []
    warnings: list[str] = []
    error: str | None = None

    def emit(kind: str, stage: str, status: str = "") -> None:
        if events is not None:
            with contextlib.suppress(Exception):  # progress is best effort: a dead queue must not fail the task
                events.put((kind, spec.id, stage, status))

    for step in spec.steps:
        if not step.todo:
            stages.append(StageRun(stage=step.stage, status="off" if step.off else "up-to-date", reason=step.reason))
            continue
        if error is not None:
            stages.append(StageRun(stage=step.stage, status="not-run", reason=f"{step.reason}; an earlier stage "
                                                                              f"failed"))
            emit("end", step.stage, "not-run")
            continue
        emit("start", step.stage)
        t0 = time.perf_counter()
        try:
            _STAGES[step.stage](spec, step, warnings)
        except DynarendError as err:
            error = str(err)
        except Exception as err:  # a bug, not bad input: keep the traceback for the report
            error = (f"internal error {type(err).__name__}: {err} (please report it)\n"
                     f"{''.join(traceback.format_exception(err)).rstrip()}")
        seconds = time.perf_counter() - t0
        status = "failed" if error is not None else "ran"
        stages.append(StageRun(stage=step.stage, status=status, seconds=round(seconds, 3), reason=step.reason,
                               error=error))
        emit("end", step.stage, status)
    return RecordingRun(
        id=spec.id, source=str(spec.recording), kind=spec.kind, status="failed" if error else "done",
        seconds=round(sum(s.seconds for s in stages), 3), stages=stages, error=error, warnings=warnings,
    )


def failed_run(spec: TaskSpec, error: str, attempts: int, stage: str | None = None) -> RecordingRun:
    """The run of a task whose worker died: ``stage`` (default the first to do) failed, earlier ones ran."""
    todo = [s.stage for s in spec.steps if s.todo]
    failing = stage if stage in todo else (todo[0] if todo else None)
    stages = []
    for step in spec.steps:
        if not step.todo:
            stages.append(StageRun(stage=step.stage, status="off" if step.off else "up-to-date", reason=step.reason))
        elif failing is not None and todo.index(step.stage) < todo.index(failing):
            stages.append(StageRun(stage=step.stage, status="ran", reason=step.reason))
        elif step.stage == failing:
            stages.append(StageRun(stage=step.stage, status="failed", reason=step.reason, error=error))
        else:
            stages.append(StageRun(stage=step.stage, status="not-run", reason=step.reason))
    return RecordingRun(id=spec.id, source=str(spec.recording), kind=spec.kind, status="failed", stages=stages,
                        error=error, attempts=attempts)
