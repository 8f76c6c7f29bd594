"""Shared fixtures: small synthetic episodes and paths to the real recordings in tests/fixtures/real.

Also the split of the suite into ``unit`` and ``integration`` (``make test-fast`` runs ``-m unit``; ``make test``
runs both): every test gets one of the two markers at collection, from its module's path and text and its fixtures
(:func:`pytest_collection_modifyitems`). A test marked ``unit`` or ``integration`` by hand keeps its marker.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

#: Session-wide dataset factories (tests/fixtures/datasets.py): each dataset is built once per session.
pytest_plugins = ["fixtures.datasets"]

#: A module whose text does any of these is integration as a whole: it starts a child process (the CLI, a killed
#: build, a second interpreter), a Ray cluster, a browser or a pseudo-terminal.
INTEGRATION_TEXT = re.compile(r"\bsubprocess\b|\bPopen\b|\bimport ray\b|\bray\.init\b|\bimport pty\b|chromium")

#: Modules (``path`` under tests/) and tests (``path::name``, parameters left off) that are integration though their
#: text matches nothing above: they drive a browser through a helper, run a whole job, ingest many recordings or
#: drivers' layouts end to end, train, or check image quality over whole trajectories (each 5-60 s here, under load).
INTEGRATION: frozenset[str] = frozenset({
    "inspection/test_inspect_records.py",  # Chromium, through test_inspect's helpers
    "pipeline/test_local_executor.py",  # whole jobs with worker processes
    "ingest/test_ingest_ros.py",  # every writer's recording ingested and compared end to end
    "ingest/test_driver_layouts.py",  # every driver layout x format ingested end to end
    "ingest/test_librealsense.py",
    "ingest/test_register.py::test_real_kinect_depth_registered_to_another_camera_and_back",
    "ingest/test_ingest_transports.py::test_depth_camera_not_registered_to_colour",
    "model/test_model.py::test_paper_preset_parameter_count_and_one_cpu_step",  # the full-size model on a CPU
    "keyframes/test_peract_equivalence.py::test_equals_the_reference_on_random_sequences",  # hypothesis, many cases
    "plugins/test_depth.py::test_depth_anything_tiny_model",
    "plugins/test_generators.py::test_diffusers_inpaint_tiny_pipeline",
    "geometry/test_splat.py::test_warp_quality_along_a_trajectory",
    "geometry/test_splat.py::test_warp_quality_with_the_augment_stages_default_cloud",
    "geometry/test_splat_pullpush.py::test_quality_against_truth_both_methods",
    "augment/test_stage.py::test_layout_quality_and_resume",
    "synthetic/test_task_families.py::test_keyframe_recall_after_ingest",  # every task family ingested
    "robustness/test_train_inputs.py::test_broken_train_input",  # a records build, then training on each case
    "records/test_records_roundtrip.py::test_every_array_equals_its_source",
    "cli/test_dataset_verbs.py::test_records_and_trainer_hold_out_the_split_episodes",  # trains
})

#: Fixtures that run a whole pipeline job (tests/pipeline/conftest.py) or synthesise and ingest many recordings
#: (tests/keyframes/conftest.py): a test that uses one is integration.
INTEGRATION_FIXTURES = frozenset({"reference", "synthetic_datasets"})


def _is_integration(item: pytest.Item, by_module: dict[Path, bool]) -> bool:
    if item.get_closest_marker("slow") is not None:
        return True
    if INTEGRATION_FIXTURES.intersection(getattr(item, "fixturenames", ())):
        return True
    path = Path(item.path)
    rel = path.relative_to(TESTS).as_posix() if path.is_relative_to(TESTS) else path.as_posix()
    if f"{rel}::{getattr(item, 'originalname', item.name)}" in INTEGRATION:
        return True
    if path not in by_module:
        by_module[path] = rel in INTEGRATION or bool(INTEGRATION_TEXT.search(path.read_text()))
    return by_module[path]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test ``unit`` or ``integration`` (see the module docstring) unless it carries one already."""
    by_module: dict[Path, bool] = {}
    for item in items:
        if item.get_closest_marker("unit") is None and item.get_closest_marker("integration") is None:
            item.add_marker(pytest.mark.integration if _is_integration(item, by_module) else pytest.mark.unit)

#: The real recordings copied into the repository (tests/fixtures/real, with their licences), so that a clone with
#: nothing beside it passes; DYNAREND_REAL_FIXTURES points at another copy.
REAL_FIXTURES = Path(os.environ.get("DYNAREND_REAL_FIXTURES") or Path(__file__).resolve().parent / "fixtures" / "real")


@pytest.fixture(scope="session")
def real_fixtures() -> Path:
    """The real recordings (read-only: copy before writing); fails loudly when they are missing."""
    if not REAL_FIXTURES.is_dir():
        pytest.fail(f"real fixtures not found at {REAL_FIXTURES} (set DYNAREND_REAL_FIXTURES to their folder)")
    return REAL_FIXTURES
