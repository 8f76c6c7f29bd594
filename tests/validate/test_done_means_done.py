"""Done means done (issue 17): validate checks that augment finished with one config, and that records hold the
generated views augment made.

The session fixture ``augmented_dataset`` is one 25-frame episode with keyframes and 1 trajectory of 3 poses per
keyframe (recorded in ``dataset.json``'s ``stages.augment.settings``); each test breaks a copy of it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from dynarend_data.formats import AugmentTrajectory, DatasetManifest, KeyframesManifest
from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.report import ValidationReport
from dynarend_data.validate.run import validate

FAST = ValidateConfig(cross_camera_frames=1)
RECORDS = dict(resolution=32, max_points=2000, shard_size=300_000)


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst


def _trajectories(ds: Path) -> list[Path]:
    return sorted(p.parent for p in (ds / "augment").glob("*/*/*/poses.json"))


def _keyframes(ds: Path) -> dict[str, list[int]]:
    paths = (ds / "episodes").glob("*/keyframes.json")
    return {p.parent.name: list(KeyframesManifest.load(p).keyframes) for p in paths}


def _augment_errors(report: ValidationReport) -> list[tuple[str, str]]:
    return [(str(f.path), f.message) for f in report.errors if f.check in ("augment", "files")]


def _edit(path: Path, edit) -> None:  # type: ignore[no-untyped-def]
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=1))


@pytest.fixture(scope="module")
def intact(augmented_dataset: Path) -> tuple[Path, ValidationReport]:
    return augmented_dataset, validate(augmented_dataset, config=FAST)


def test_intact_dataset_passes_and_records_its_config(intact: tuple[Path, ValidationReport]) -> None:
    ds, report = intact
    settings = DatasetManifest.load(ds / DatasetManifest.FILENAME).stages["augment"].settings
    assert settings["trajectories"] == 1 and settings["frames"] == 3
    kfs = _keyframes(ds)
    n_kf = sum(len(v) for v in kfs.values())
    assert n_kf >= 2
    trajs = _trajectories(ds)
    assert len(trajs) == n_kf  # 1 trajectory per keyframe
    assert {AugmentTrajectory.load(t / "poses.json").config_hash for t in trajs} == {settings["warp_hash"]}
    assert report.ok, [f.message for f in report.errors]
    assert report.summary["augment_trajectories"] == n_kf
    assert report.summary["augment_views"] == 3 * n_kf
    assert not [f for f in report.warnings if f.check == "augment"]


def test_deleted_trajectory_fails_naming_it(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    gone = _trajectories(ds)[1]
    shutil.rmtree(gone)
    report = validate(ds, config=FAST)
    assert not report.ok
    errs = _augment_errors(report)
    assert len(errs) == 1, errs
    path, msg = errs[0]
    assert path == report.rel(gone) == f"augment/{gone.parent.parent.name}/{gone.parent.name}/00"
    assert "trajectories [00] missing" in msg and "asks for 1" in msg


def test_deleted_keyframe_folder_fails(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    kf_dir = _trajectories(ds)[0].parent
    shutil.rmtree(kf_dir)
    report = validate(ds, config=FAST)
    errs = _augment_errors(report)
    assert [p for p, _ in errs] == [report.rel(kf_dir)]
    assert "no augment folder, expected 1 trajectories" in errs[0][1]


def test_deleted_mask_fails_naming_the_png(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    tr = _trajectories(ds)[0]
    (tr / "warp" / "mask" / "02.png").unlink()
    report = validate(ds, config=FAST)
    assert not report.ok
    paths = [p for p, _ in _augment_errors(report)]
    assert report.rel(tr / "warp" / "mask" / "02.png") in paths  # the file
    assert report.rel(tr) in paths  # and the trajectory counts as not done
    assert any("missing [2]" in m for _, m in _augment_errors(report))


def test_changed_config_hash_fails_naming_poses_json(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    poses = _trajectories(ds)[-1] / "poses.json"
    _edit(poses, lambda d: d.update(config_hash="f" * 64))
    report = validate(ds, config=FAST)
    errs = _augment_errors(report)
    assert len(errs) == 1, errs
    assert errs[0][0] == report.rel(poses)
    assert "config_hash ffffffffffff... differs from dataset.json's augment stage" in errs[0][1]


def test_mixed_configs_without_recorded_settings_fail(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    """A dataset whose record has no settings (older, or merged): one config per episode is still required."""
    ds = _copy(intact[0], tmp_path)
    _edit(ds / "dataset.json", lambda d: d["stages"]["augment"].pop("settings"))
    assert validate(ds, config=FAST).ok
    poses = _trajectories(ds)[0] / "poses.json"
    _edit(poses, lambda d: d.update(config_hash="e" * 64))
    report = validate(ds, config=FAST)
    errs = _augment_errors(report)
    assert [p for p, _ in errs] == [report.rel(poses)]
    assert "the episode mixes augment configs" in errs[0][1]


def test_fewer_trajectories_than_recorded_fails(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    """dataset.json says 2 trajectories per keyframe (as a killed run with a new config would leave): every keyframe
    misses trajectory 01."""
    ds = _copy(intact[0], tmp_path)
    _edit(ds / "dataset.json", lambda d: d["stages"]["augment"]["settings"].update(trajectories=2))
    errs = _augment_errors(validate(ds, config=FAST))
    n_kf = sum(len(v) for v in _keyframes(ds).values())
    assert len(errs) == n_kf
    assert all(p.endswith("/01") and "trajectories [01] missing" in m and "asks for 2" in m for p, m in errs)


def test_augment_without_stage_record_warns(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    """augment/ written, dataset.json not (a first run killed before it finished): a warning, and the keyframes
    that lack trajectories named (warnings: without a record the count is the fullest keyframe's)."""
    ds = _copy(intact[0], tmp_path)
    _edit(ds / "dataset.json", lambda d: d["stages"].pop("augment"))
    gone = _trajectories(ds)[0]
    shutil.rmtree(gone)
    report = validate(ds, config=FAST)
    assert report.ok
    warns = [(f.path, f.message) for f in report.warnings if f.check == "augment"]
    assert [p for p, _ in warns] == ["dataset.json", report.rel(gone)]
    assert "records no augment stage" in warns[0][1]
    assert "expected 1 (1, the most a keyframe has" in warns[1][1]


def test_pipeline_marker_fails(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    """work/<id>/augment.started.json beside work/<id>/dataset: the run's augment did not finish."""
    ds = tmp_path / "work" / "dataset"
    shutil.copytree(intact[0], ds)
    marker = ds.parent / "augment.started.json"
    marker.write_text("{}")
    report = validate(ds, config=FAST)
    errs = _augment_errors(report)
    assert [p for p, _ in errs] == [report.rel(marker)]


def _records(ds: Path, generated_views: int) -> ValidationReport:
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    build_records(RecordsConfig(generated_views=generated_views, **RECORDS), ds, ds / "records")  # type: ignore[arg-type]
    return validate(ds / "records")


def _view_warnings(report: ValidationReport) -> list[tuple[str, str]]:
    return [(str(f.path), f.message) for f in report.warnings if "generated views" in f.message]


def test_records_without_generated_views_after_augment_warn(intact: tuple[Path, ValidationReport],
                                                             tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    report = _records(ds, 0)
    assert report.summary["augment_views"] == 0
    warns = _view_warnings(report)
    assert [p for p, _ in warns] == ["index.json"]
    assert "generated_views = 0" in warns[0][1] and str(ds / "dataset.json") in warns[0][1]
    # validating the dataset says it too
    assert [p for p, _ in _view_warnings(validate(ds, config=FAST))] == ["records/index.json"]


def test_records_asking_for_views_without_augment_warn(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    shutil.rmtree(ds / "augment")
    _edit(ds / "dataset.json", lambda d: d["stages"].pop("augment"))
    report = _records(ds, 2)
    warns = _view_warnings(report)
    assert [p for p, _ in warns] == ["index.json"]
    assert f"asks for 2 generated views per sample (generated_views), found none in {report.summary['samples']}" \
        in warns[0][1]


def test_records_with_generated_views_do_not_warn(intact: tuple[Path, ValidationReport], tmp_path: Path) -> None:
    ds = _copy(intact[0], tmp_path)
    report = _records(ds, 2)
    assert report.summary["samples"] > 0
    assert report.summary["augment_views"] == 2 * report.summary["samples"]  # 2 of each keyframe's 3 views
    assert not _view_warnings(report)
