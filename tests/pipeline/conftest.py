"""Fixtures of the pipeline tests: 4 tiny synthetic recordings in 4 formats + 1 truncated bag, a job over them, and
one reference run of it with the local executor (shared by the tests that compare against it)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from pipeline_util import FORMATS, SCENE, write_job

from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.run import synthesize


@pytest.fixture(scope="session")
def job_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with ``recordings/ok/<i>_<format>/...`` (4 recordings), ``recordings/broken.bag`` and ``job.yaml``."""
    root = tmp_path_factory.mktemp("pipeline")
    rec = root / "recordings"
    for i, fmt in enumerate(FORMATS):
        synthesize([SynthConfig(seed=i, episode_id=f"rec{i}_{fmt.replace('-', '_')}", **SCENE)],
                   rec / "ok" / f"{i}_{fmt}", fmt)
    bad = synthesize([SynthConfig(seed=9, episode_id="broken", **SCENE)], root / "tmp_bad", "ros1").episodes[0]
    data = bad.recording.read_bytes()
    (rec / "broken.bag").write_bytes(data[: int(len(data) * 0.6)])
    shutil.rmtree(root / "tmp_bad")
    write_job(root)
    return root


@pytest.fixture(scope="session")
def reference(job_dir: Path):
    """An uninterrupted local run of the job into ``<job_dir>/out`` (a RunResult)."""
    from dynarend_data.pipeline import RunOptions, load_job, run_job

    return run_job(load_job(job_dir / "job.yaml"), RunOptions(progress=False))
