"""The job report for people (a table) and the progress bar of a run (on a terminal; quiet in CI)."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

from dynarend_data.formats.pipeline import STAGE_NAMES, PipelineReport, RecordingRun, StageRun
from dynarend_data.pipeline.task import Event

__all__ = ["ProgressDisplay", "report_text", "table"]


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Left-aligned columns separated by two spaces, a rule under the header."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()

    return [line(header), line(["-" * w for w in widths]), *(line(r) for r in rows)]


def _cell(s: StageRun | None) -> str:
    if s is None:
        return ""
    if s.status == "ran":
        return f"ran {s.seconds:.1f}s"
    return {"up-to-date": "up to date", "failed": "FAILED", "not-run": "not run", "off": "off"}[s.status]


def _row(r: RecordingRun) -> list[str]:
    by_stage = {s.stage: s for s in r.stages}
    return [r.id, r.kind, *(_cell(by_stage.get(st)) for st in STAGE_NAMES), f"{r.seconds:.1f}s",
            "failed" if r.status == "failed" else "ok"]


def report_text(report: PipelineReport) -> str:
    """The report as a table (per recording, per stage: status and time), each error below, then the outputs."""
    header = ["recording", "kind", *STAGE_NAMES, "time", "status"]
    lines = table(header, [_row(r) for r in report.recordings])
    for r in report.recordings:
        if r.error:
            first, *rest = r.error.splitlines()
            lines.append(f"{r.id}: error: {first}")
            lines += [f"    {x}" for x in rest]
    ok = len(report.recordings) - report.failed
    if report.dataset:
        lines.append(f"dataset: {report.dataset} ({report.episodes} episodes)")
    if report.records:
        lines.append(f"records: {report.records} ({report.samples} samples in {report.shards} shard(s), one index)")
    lines.append(f"{ok} of {len(report.recordings)} recording(s) done, {report.failed} failed, "
                 f"{report.seconds:.1f} s ({report.executor} executor, {report.workers} worker(s))")
    return "\n".join(lines)


class ProgressDisplay:
    """A progress bar over recordings and over stages, drawn with rich on a terminal; does nothing otherwise.

    Thread-safe: events arrive on the executor's reader thread, finished recordings on the driver's.
    """

    def __init__(self, recordings: int, stages: int, *, enabled: bool | None = None, console: Any = None) -> None:
        from dynarend_data.progress import progress_enabled

        self.enabled = progress_enabled() if enabled is None else enabled
        self._lock = threading.Lock()
        self._bar: Any = None
        self._running: dict[str, str] = {}
        if not self.enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), transient=True, console=console)
        self._recordings = self._bar.add_task("recordings", total=recordings)
        self._stages = self._bar.add_task("stages", total=stages)

    def __enter__(self) -> ProgressDisplay:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.stop()

    def event(self, ev: Event) -> None:
        """A stage started or ended in a worker."""
        if self._bar is None:
            return
        kind, rid, stage, _status = ev
        with self._lock:
            if kind == "start":
                self._running[rid] = stage
            else:
                self._running.pop(rid, None)
                self._bar.advance(self._stages)
            now = ", ".join(f"{r} {s}" for r, s in sorted(self._running.items())[:3])
            self._bar.update(self._stages, description=f"stages ({now})" if now else "stages")

    def done(self, run: RecordingRun, *, stages_from_events: bool) -> None:
        """A recording finished (``stages_from_events``: its stages were already counted from events)."""
        if self._bar is None:
            return
        with self._lock:
            self._bar.advance(self._recordings)
            if not stages_from_events:
                self._bar.advance(self._stages, sum(1 for s in run.stages if s.status in ("ran", "failed", "not-run")))
