"""SIGKILL the driver of ``dynarend run`` at random points, rerun: the records equal an uninterrupted run's."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from pipeline_util import tree_bytes

from dynarend_data.formats.pipeline import PipelineReport


def _start(job: Path, out: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "CI": "1"}
    return subprocess.Popen([sys.executable, "-m", "dynarend_cli", "run", str(job), "--out", str(out)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)


def _wait_group_gone(pgid: int, timeout: float = 15.0) -> bool:
    """True once no process of the group is left (workers die with the driver)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def test_sigkill_at_random_points_then_rerun_equals_an_uninterrupted_run(job_dir, reference, tmp_path):
    seed = int(os.environ.get("DYNAREND_TEST_SEED", random.SystemRandom().randrange(1 << 30)))
    rng = random.Random(seed)
    full = reference.report.seconds + 3.0  # the run itself + interpreter and worker start
    out = tmp_path / "out"
    kills = []
    for _ in range(2):
        proc = _start(job_dir / "job.yaml", out)
        delay = rng.uniform(1.0, full)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)  # the driver only: its workers must die with it
            proc.wait()
            kills.append(round(delay, 2))
        assert _wait_group_gone(proc.pid), f"worker processes outlived the killed driver (seed {seed})"
    proc = _start(job_dir / "job.yaml", out)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, (seed, kills, err.decode())
    report = PipelineReport.load(out / "report.json")
    assert report.failed == 1 and [r.id for r in report.recordings if r.status == "failed"] == ["broken"]
    assert tree_bytes(out / "records") == tree_bytes(job_dir / "out" / "records"), f"seed {seed}, kills at {kills}"
    leftovers = [p for p in out.rglob("*") if p.name.endswith((".partial", ".tmp"))]
    assert not leftovers, leftovers


def test_ctrl_c_or_sigterm_to_the_driver_alone_stops_the_run_at_once(job_dir, reference, tmp_path):
    """``timeout -s INT 3 dynarend run ...`` signals the driver, not its workers: before, it printed "error:
    interrupted" and then waited on its workers for ever. Then the next run completes with the same records."""
    for sig, code in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
        out = tmp_path / sig.name  # a fresh output each: the run has all its work ahead of it when signalled
        proc = _start(job_dir / "job.yaml", out)
        time.sleep(min(3.0, reference.report.seconds / 2 + 1.5))
        assert proc.poll() is None, "the run ended before it could be signalled"
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=30)
        # at once (0.2-0.3 s here), not after the running task (5.4 s here before; for ever with --force augment)
        assert proc.returncode == code and time.monotonic() - t0 < 3.0, (time.monotonic() - t0, err.decode())
        assert _wait_group_gone(proc.pid), "worker processes outlived the stopped driver"
        proc = _start(job_dir / "job.yaml", out)
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 1, err.decode()  # the job's broken recording, as in an uninterrupted run
        assert tree_bytes(out / "records") == tree_bytes(job_dir / "out" / "records")


def test_killed_forced_augment_is_redone_by_the_next_run(job_dir, reference, tmp_path):
    """The state a SIGKILL leaves in a forced augment (issue 17): the task wrote augment.started.json, run_augment
    replaced augment/ and got part way, and dataset.json still holds the old (complete) stage record."""
    import shutil

    from dynarend_data.formats.base import config_hash
    from dynarend_data.formats.pipeline import AugmentStarted
    from dynarend_data.pipeline import RunOptions, load_job, run_job
    from dynarend_data.pipeline.plan import AUGMENT_MARKER, _augment_input_hash

    root = tmp_path / "job"
    shutil.copytree(job_dir, root, symlinks=True)
    job = load_job(root / "job.yaml")
    work = next(p for p in (root / "out" / "work").iterdir() if (p / "dataset" / "augment").is_dir())
    ds = work / "dataset"
    (episode,) = [p for p in (ds / "augment").iterdir() if p.is_dir()]
    before = tree_bytes(ds / "augment")
    keyframes = sorted(p for p in episode.iterdir() if p.is_dir())
    for k in keyframes[len(keyframes) // 2:]:  # the kill came half way through
        shutil.rmtree(k)
    AugmentStarted(config_hash=config_hash(job.configs.augment),  # what the task writes before augment runs
                   input_hash=_augment_input_hash(ds / "episodes" / work.name),
                   started_at="2026-12-19T00:00:00+00:00").save(work / AUGMENT_MARKER)
    plan = run_job(job, RunOptions(dry_run=True, progress=False)).plan
    (task,) = [t for t in plan.tasks if t.id == work.name]
    (step,) = [s for s in task.steps if s.stage == "augment"]
    assert step.todo and "interrupted" in step.reason and not step.overwrite  # resumes what is there
    run_job(job, RunOptions(progress=False))
    assert not (work / AUGMENT_MARKER).exists()
    assert tree_bytes(ds / "augment") == before  # every keyframe is back, bit for bit
    assert tree_bytes(root / "out" / "records") == tree_bytes(job_dir / "out" / "records")
    again = run_job(job, RunOptions(dry_run=True, progress=False)).plan
    assert not any(s.todo for t in again.tasks if t.id == work.name for s in t.steps)
