"""validate's mask-coverage check (issue 16): fails below 0.1, warns below 0.3, naming the workspace.

The synthetic scene moved out of PerAct's box by +0.8 m (median view coverage 0.03 when cropped to PerAct's box) and
by +0.5 m (0.17), augmented through the real stage; ``auto`` covers both (above 0.3).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from fixtures.workspace_scenes import ingested, moved, translation
from validate_helpers import edit_json

from dynarend_data.augment.stage import AugmentConfig, run_augment
from dynarend_data.validate.run import validate

# The footprint splat: the scenes' coverage levels (0.03, 0.17, > 0.3) were set with it. Pull-push, the stage's
# default, covers less at 32x32 (0.08 / 0.37 for near with peract / auto, against 0.17 / 0.60; BENCHMARKS.md).
SMALL = dict(trajectories=2, frames=3, resolution=32, splat_method="footprint")
PERACT_BOX = "x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6] m"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("coverage")
    ds, _ = ingested(root)
    return {"far": moved(ds, root / "far", translation(x=0.8)), "near": moved(ds, root / "near", translation(x=0.5))}


def _augmented(src: Path, tmp_path: Path, workspace: str) -> Path:
    ds = tmp_path / f"ds_{workspace}"
    shutil.copytree(src, ds)
    run_augment(AugmentConfig(**SMALL, workspace=workspace), ds)
    return ds


def test_peract_box_on_a_moved_scene_fails_naming_the_workspace(scenes: dict[str, Path], tmp_path: Path) -> None:
    ds = _augmented(scenes["far"], tmp_path, "peract")
    report = validate(ds)
    median = report.summary["mask_coverage"]["median"]  # of each view (augment's report: of each trajectory)
    assert median < 0.1, median
    errors = [f.message for f in report.of("augment", "error")]
    assert not report.ok and len(errors) == 1, report.findings
    assert errors[0].startswith(f"median mask coverage {median:.2f} over 12 augment views, cropped to the workspace "
                                f"{PERACT_BOX} (peract -> peract), expected at least 0.3")
    assert "--workspace auto" in errors[0]
    # a dataset.json from before the setting (no workspace recorded) names PerAct's box, as augment used it
    edit_json(ds / "dataset.json", lambda d: d.pop("workspace"))
    errors = [f.message for f in validate(ds).of("augment", "error")]
    assert len(errors) == 1 and f"{PERACT_BOX} (PerAct's box: dataset.json records no workspace)" in errors[0]


def test_between_the_levels_warns(scenes: dict[str, Path], tmp_path: Path) -> None:
    ds = _augmented(scenes["near"], tmp_path, "peract")
    report = validate(ds)
    median = report.summary["mask_coverage"]["median"]
    assert 0.1 <= median < 0.3, median
    assert report.of("augment", "error") == []
    warnings = [f.message for f in report.of("augment", "warning")]
    assert len(warnings) == 1 and f"median mask coverage {median:.2f}" in warnings[0], report.findings
    assert f"{PERACT_BOX} (peract -> peract)" in warnings[0]


@pytest.mark.parametrize("scene", ["far", "near"])
def test_auto_passes(scenes: dict[str, Path], tmp_path: Path, scene: str) -> None:
    ds = _augmented(scenes[scene], tmp_path, "auto")
    report = validate(ds)
    assert report.summary["mask_coverage"]["median"] >= 0.3, report.summary["mask_coverage"]
    assert report.of("augment", "error") == [] and report.of("augment", "warning") == []
    info = [f.message for f in report.of("augment", "info") if f.message.startswith("median mask coverage")]
    assert len(info) == 1 and "(auto -> fitted)" in info[0], report.findings
    # the end effector is checked against the same (fitted) box, not PerAct's
    assert report.of("end_effector", "warning") == [] and report.summary["ee_inside_workspace_min"] == 1.0
