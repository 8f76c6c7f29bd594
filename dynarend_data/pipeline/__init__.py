"""Batch jobs over many recordings: ``dynarend run pipelines/<job>.yaml`` (local process pool or Ray).

:func:`load_job` reads and checks a job file, :func:`plan_job` decides per recording and stage what is done and
what runs, :func:`run_job` runs it, merges every recording's outputs into one dataset and one records folder, and
writes the report. See ``docs/pipelines.md``.
"""

from __future__ import annotations

from dynarend_data.pipeline.job import Job, load_job
from dynarend_data.pipeline.plan import Plan, TaskSpec, plan_job
from dynarend_data.pipeline.report import report_text
from dynarend_data.pipeline.runner import RunOptions, RunResult, run_job

__all__ = ["Job", "Plan", "RunOptions", "RunResult", "TaskSpec", "load_job", "plan_job", "report_text", "run_job"]
