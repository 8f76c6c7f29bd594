"""The same job under ``--executor ray`` (a local Ray with 2 CPUs) writes records equal to the local executor's."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from pipeline_util import tree_bytes

ray = pytest.importorskip("ray")


@pytest.fixture(scope="session")
def local_ray(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """A local Ray with 2 CPUs, its temporary files under the test's temporary folder; shut down at the end."""
    temp = tmp_path_factory.mktemp("ray")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp), log_to_driver=False,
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
