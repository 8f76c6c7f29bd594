"""The same job under ``--executor ray`` (a local Ray with 2 CPUs) writes records equal to the local executor's."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from pipeline_util import STAGES, tree_bytes, write_job

ray = pytest.importorskip("ray")


@pytest.fixture(scope="session")
def local_ray(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A local Ray with 2 CPUs (and 1 logical GPU, for actor placement), its temporary files under the test's
    temporary folder; shut down at the end."""
    temp = tmp_path_factory.mktemp("ray")
    ray.init(num_cpus=2, num_gpus=1, include_dashboard=False, _temp_dir=str(temp), log_to_driver=False,
             runtime_env={"env_vars": {"DYNAREND_NO_PROGRESS": "1"}})
    yield
    ray.shutdown()


def test_ray_executor_records_equal_the_local_executors(job_dir, reference, local_ray, tmp_path, capsys):
    from dynarend_cli.main import main

    from dynarend_data.formats.pipeline import PipelineReport

    out = tmp_path / "out"
    code = main(["run", str(job_dir / "job.yaml"), "--executor", "ray", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "broken.bag" in err
    report = PipelineReport.load(out / "report.json")
    assert report.executor == "ray" and report.failed == 1
    bad = next(r for r in report.recordings if r.id == "broken")
    assert bad.stages[0].status == "failed" and "broken.bag" in (bad.error or "")
    assert tree_bytes(out / "records") == tree_bytes(job_dir / "out" / "records")
    assert ray.is_initialized()  # a Ray it did not start is left running


def test_a_generator_runs_on_an_actor_pool_between_cpu_tasks(job_dir, reference, local_ray, tmp_path):
    from dynarend_data.formats.augment import AugmentTrajectory
    from dynarend_data.formats.pipeline import PipelineReport
    from dynarend_data.pipeline import RunOptions, load_job, run_job

    stages = {**STAGES, "augment": {**STAGES["augment"], "generator": "opencv-inpaint"}}
    path = write_job(tmp_path, sources=[str(job_dir / "recordings" / "ok")], stages=stages,
                     executor={"kind": "ray", "num_gpus_per_generator": 0.5, "generator_actors": 2})
    result = run_job(load_job(path), RunOptions(progress=False))
    report: PipelineReport = result.report
    assert result.exit_code == 0, report.recordings
    for r in report.recordings:
        assert [s.status for s in r.stages] == ["ran"] * 4 and [s.stage for s in r.stages] == [
            "ingest", "keyframe", "augment", "records"]
    poses = next((tmp_path / "out" / "dataset" / "augment").rglob(AugmentTrajectory.FILENAME))
    assert [o.plugin for o in AugmentTrajectory.load(poses).outputs] == ["opencv-inpaint"]
