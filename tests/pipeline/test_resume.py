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
