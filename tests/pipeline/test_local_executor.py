"""The local executor isolates a worker that dies: the others finish, the dead one is retried alone, then failed."""

from __future__ import annotations

import os
import time
from pathlib import Path

from dynarend_data.formats.pipeline import RecordingRun, StageRun
from dynarend_data.pipeline.job import StageConfigs
from dynarend_data.pipeline.local import LocalExecutor
from dynarend_data.pipeline.plan import Step, TaskSpec


def crashing_task(spec: TaskSpec, events: object) -> RecordingRun:
    """A task that kills its worker process for the recording named ``crash`` (run in spawned workers)."""
    events.put(("start", spec.id, "ingest", ""))  # type: ignore[attr-defined]
    if spec.id == "crash":
        time.sleep(0.2)
        os._exit(3)
    time.sleep(0.3)
    events.put(("end", spec.id, "ingest", "ran"))  # type: ignore[attr-defined]
    return RecordingRun(id=spec.id, source=str(spec.recording), kind=spec.kind, status="done",
                        stages=[StageRun(stage="ingest", status="ran", seconds=0.3)])


def _spec(name: str, tmp: Path) -> TaskSpec:
    return TaskSpec(name, tmp / f"{name}.bag", "ros1", tmp / name, (Step("ingest", True, "no output"),),
                    StageConfigs(None, None, None, None))


def test_a_dying_worker_fails_only_its_recording(tmp_path):
    events: list[tuple[str, str, str, str]] = []
    done: list[str] = []
    ex = LocalExecutor(2, max_retries=1, task_fn=crashing_task, on_event=events.append,
                       on_done=lambda r: done.append(r.id))
    names = ["a", "crash", "b", "c"]
    runs = {r.id: r for r in ex.run([_spec(n, tmp_path) for n in names])}
    assert sorted(runs) == sorted(names) == sorted(done)
    for n in ("a", "b", "c"):
        assert runs[n].status == "done", runs[n]
    bad = runs["crash"]
    assert bad.status == "failed" and bad.attempts == 2
    assert "worker process died" in (bad.error or "") and "crash.bag" in (bad.error or "")
    assert bad.stages[0].status == "failed" and bad.stages[0].stage == "ingest"
    assert ("end", "a", "ingest", "ran") in events
