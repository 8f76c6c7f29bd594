"""validate on datasets: a sound one passes with measured figures; each kind of damage is found and named."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import zarr
from validate_helpers import cli, edit_json, episode_dir, tree_digest

from dynarend_data.formats.augment import AugmentTrajectory
from dynarend_data.formats.common import CameraCalibration
from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.geometry_checks import cross_camera_consistency
from dynarend_data.validate.run import validate


def messages(report, check=None, severity="error"):
    return [f"{f.path}: {f.message}" for f in report.findings
            if f.severity == severity and (check is None or f.check == check)]


def test_sound_dataset_passes_with_figures(sound_dataset):
    before = tree_digest(sound_dataset)
    report = validate(sound_dataset)
    assert report.ok, report.to_text()
    assert report.counts["error"] == 0 and report.counts["warning"] == 0, report.to_text()
    assert cli(str(sound_dataset)) == 0
    for check in ("manifest", "files", "frame_counts", "rotations", "cross_camera", "end_effector", "timestamps",
                  "sync", "keyframes"):
        assert check in report.checks
    s = report.summary
    assert s["episodes"] == 1 and s["frames"] == 21 and s["cameras"] == ["front", "left_shoulder", "wrist"]
    assert 2 <= s["keyframes_per_episode"]["median"] <= 30
    (figures,) = s["cross_camera_disagreement"].values()
    assert set(figures) == {"front~left_shoulder", "front~wrist", "left_shoulder~wrist"}
    # exact synthetic depth, 1 mm quantisation: agreement to a small fraction of a percent
    assert all(v is not None and v < 0.002 for v in figures.values()), figures
    assert s["ee_inside_workspace_min"] == 1.0 and s["ee_visible_min"] >= 0.9
    assert tree_digest(sound_dataset) == before  # nothing written, no file touched


@pytest.mark.parametrize(
    ("camera", "direction", "frame"),
    [("front", (0.0, 0.0, 1.0), "camera"),  # 5 cm along its optical axis
     ("left_shoulder", (1.0, 1.0, 1.0), "base"),  # 5 cm diagonally in the base frame
     ("front", (0.6, 0.0, 0.8), "base")],
)
def test_extrinsic_off_by_5cm_names_the_camera(dataset, camera, direction, frame):
    ep = episode_dir(dataset)

    def perturb(d):
        T = np.array(d["cameras"][camera]["T_base_cam"])
        v = np.asarray(direction) / np.linalg.norm(direction) * 0.05
        T[:3, 3] += T[:3, :3] @ v if frame == "camera" else v
        d["cameras"][camera]["T_base_cam"] = T.tolist()

    edit_json(ep / "episode.json", perturb)
    report = validate(dataset)
    assert not report.ok and cli(str(dataset)) == 1
    errors = messages(report, "cross_camera")
    assert len(errors) == 1 and f"camera {camera!r}" in errors[0] and f"cameras.{camera}.T_base_cam" in errors[0]
    (figures,) = report.summary["cross_camera_disagreement"].values()
    mine = [v for k, v in figures.items() if camera in k.split("~")]
    others = [v for k, v in figures.items() if camera not in k.split("~")]
    assert min(mine) > 0.02 and max(others) < 0.002, figures  # > 2 % against < 0.2 % for the sound pair


def test_cross_camera_figures_sound_vs_perturbed(sound_dataset, dataset):
    """The measured figures the report quotes: sound pairs ~0.05 %, a 5 cm optical-axis shift ~4-5 %."""
    from dynarend_data.dataset.episodes import EpisodeReader

    sound = cross_camera_consistency(EpisodeReader(episode_dir(sound_dataset)))
    assert not sound.flagged and not sound.ambiguous
    edit_json(episode_dir(dataset) / "episode.json", lambda d: _shift(d, "front", 0.05))
    bad = cross_camera_consistency(EpisodeReader(episode_dir(dataset)))
    assert bad.flagged == ["front"]
    by = {p.name: p.disagreement for p in bad.pairs}
    assert by["front~left_shoulder"] > 0.03 and by["front~wrist"] > 0.03 and by["left_shoulder~wrist"] < 0.002
    # 1 cm along the optical axis: ~0.7-1 %, below the error threshold but a warning that names the camera
    edit_json(episode_dir(dataset) / "episode.json", lambda d: _shift(d, "front", -0.04))
    small = cross_camera_consistency(EpisodeReader(episode_dir(dataset)))
    assert not small.flagged and small.suspects == ["front"]
    report = validate(dataset)
    assert report.ok
    (warning,) = [f.message for f in report.warnings if f.check == "cross_camera"]
    assert warning.startswith("camera 'front'") and "expected at most 0.50%" in warning


def _shift(d, camera, metres):
    T = np.array(d["cameras"][camera]["T_base_cam"])
    T[:3, 3] += T[:3, 2] * metres
    d["cameras"][camera]["T_base_cam"] = T.tolist()


def test_two_cameras_only_names_the_pair(dataset):
    ep = episode_dir(dataset)
    edit_json(ep / "episode.json", lambda d: (_shift(d, "front", 0.05), d["cameras"]["wrist"].update(depth_key=None)))
    report = validate(dataset)
    errors = messages(report, "cross_camera")
    assert len(errors) == 1 and "'front' and 'left_shoulder' disagree" in errors[0]


def test_missing_zarr_array(dataset):
    ep = episode_dir(dataset)
    shutil.rmtree(ep / "episode.zarr" / "depth" / "left_shoulder")
    report = validate(dataset)
    assert not report.ok
    errors = messages(report, "files")
    assert any("missing array 'depth/left_shoulder'" in e and "cameras.left_shoulder.depth_key" in e for e in errors)


def test_missing_chunk_is_found(dataset):
    ep = episode_dir(dataset)
    chunk = next((ep / "episode.zarr" / "rgb" / "front").rglob("c/0/*"))  # the array's one shard (format 2)
    for p in sorted(chunk.parent.rglob("*"), reverse=True) if chunk.is_dir() else [chunk]:
        p.unlink() if p.is_file() else p.rmdir()
    if chunk.is_dir():
        chunk.rmdir()
    report = validate(dataset)
    assert any("rgb/front" in e and "1 chunk(s) missing" in e for e in messages(report, "files"))


def test_frame_count_mismatch_in_dataset_json(dataset):
    edit_json(dataset / "dataset.json", lambda d: d["episodes"][0].update(frame_count=20))
    report = validate(dataset)
    errors = messages(report, "frame_counts")
    assert len(errors) == 1 and "dataset.json lists 20 frames" in errors[0] and "episode.json has 21" in errors[0]


def test_frame_count_mismatch_in_an_array(dataset):
    ep = episode_dir(dataset)
    root = zarr.open_group(str(ep / "episode.zarr"), mode="r+")
    g = root["state/gripper_open"][...]
    del root["state"]["gripper_open"]
    root["state"].create_array("gripper_open", shape=(20,), dtype=g.dtype, chunks=(20,), fill_value=0)[...] = g[:20]
    report = validate(dataset)
    errors = messages(report, "frame_counts")
    assert len(errors) == 1 and "state/gripper_open" in errors[0] and "expected 21 frames" in errors[0]
    assert "found 20" in errors[0]


def test_non_rotation_in_a_per_frame_pose(dataset):
    ep = episode_dir(dataset)
    root = zarr.open_group(str(ep / "episode.zarr"), mode="r+")
    P = root["poses/wrist"][...]
    P[7, :3, :3] *= 1.1  # scaled: not orthonormal
    root["poses/wrist"][...] = P
    report = validate(dataset)
    errors = messages(report, "rotations")
    assert len(errors) == 1 and "poses/wrist" in errors[0] and "frames [7]" in errors[0]
    assert "camera 'wrist'" in errors[0]


def test_non_rotation_in_a_fixed_extrinsic(dataset):
    ep = episode_dir(dataset)

    def reflect(d):
        T = np.array(d["cameras"]["front"]["T_base_cam"])
        T[:3, 0] *= -1  # a reflection: orthonormal, det -1
        d["cameras"]["front"]["T_base_cam"] = T.tolist()

    edit_json(ep / "episode.json", reflect)
    report = validate(dataset)
    errors = messages(report, "manifest")
    assert len(errors) == 1 and "cameras.front.T_base_cam" in errors[0] and "det -1" in errors[0]


def test_non_unit_end_effector_quaternion(dataset):
    ep = episode_dir(dataset)
    root = zarr.open_group(str(ep / "episode.zarr"), mode="r+")
    ee = root["state/ee_pose"][...]
    ee[3, 3:] *= 2.0
    root["state/ee_pose"][...] = ee
    errors = messages(validate(dataset), "rotations")
    assert len(errors) == 1 and "state/ee_pose" in errors[0] and "frames [3]" in errors[0]


def test_missing_and_invalid_manifests(dataset):
    ep = episode_dir(dataset)
    edit_json(ep / "keyframes.json", lambda d: d.update(format_version=99))
    report = validate(dataset)
    errors = messages(report, "manifest")
    assert len(errors) == 1 and "keyframes.json" in errors[0] and "upgrade dynarend-data" in errors[0]
    (ep / "keyframes.json").unlink()
    errors = messages(validate(dataset), "files")
    assert len(errors) == 1 and "no keyframes.json" in errors[0]
    (ep / "episode.json").unlink()
    report = validate(dataset)
    assert not report.ok and any("episode.json" in e for e in messages(report))


def test_time_sanity_warnings(dataset):
    ep = episode_dir(dataset)

    def bad_sync(d):
        s = d["sync"]["/front/color/image_raw"]
        s.update(max_offset_ms=80.0, dropped=5, seen=s["kept"] + 5, clock_offset_ms=-25.0)

    edit_json(ep / "episode.json", bad_sync)
    report = validate(dataset)
    assert report.ok  # suspicious, not broken
    warnings = messages(report, "sync", "warning")
    assert len(warnings) == 3
    assert any("max offset 80.0 ms, expected at most 50.0 ms" in w for w in warnings)
    assert any("5 of 26 messages dropped" in w for w in warnings)
    assert any("clock offset -25.0 ms" in w and "--clock-offsets correct subtracts it" in w for w in warnings)


@pytest.mark.parametrize(("kind", "corrected", "advice"), [
    ("image", False, "--clock-offsets correct subtracts it"),
    ("image", True, None),  # subtracted before matching: nothing left to say
    ("state", False, "Robot state keeps its stamps (--clock-offsets correct shifts images only)"),
])
def test_clock_offset_advice_follows_the_stream(dataset, kind, corrected, advice):
    """Before, every stream's offset said that --clock-offsets correct fixes it; for joint states it changes
    nothing (only images are shifted), and after the correction the warning stayed."""
    ep = episode_dir(dataset)
    edit_json(ep / "episode.json", lambda d: d["sync"]["/front/color/image_raw"].update(
        clock_offset_ms=-25.0, kind=kind, clock_offset_corrected=corrected))
    warnings = [w for w in messages(validate(dataset), "sync", "warning") if "clock offset" in w]
    if advice is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and advice in warnings[0]


def test_keyframe_count_out_of_range_warns(dataset):
    ep = episode_dir(dataset)
    edit_json(ep / "keyframes.json", lambda d: d.update(keyframes=[20], next_keyframe=[20] * 21))
    report = validate(dataset)
    assert report.ok
    warnings = messages(report, "keyframes", "warning")
    assert len(warnings) == 1 and "1 keyframe(s), expected 2 to 30" in warnings[0]


def test_end_effector_outside_the_workspace_warns(dataset):
    ep = episode_dir(dataset)
    root = zarr.open_group(str(ep / "episode.zarr"), mode="r+")
    ee = root["state/ee_pose"][...]
    ee[:15, 2] += 5.0  # 15 of 21 frames 5 m up
    root["state/ee_pose"][...] = ee
    report = validate(dataset)
    warnings = messages(report, "end_effector", "warning")
    assert any("inside the workspace" in w and "in 29% of 21 frames" in w for w in warnings), warnings
    assert any("inside the image of a fixed camera" in w for w in warnings)
    assert report.summary["ee_inside_workspace_min"] == pytest.approx(6 / 21)


def test_augment_masks_and_frames(dataset):
    ep = episode_dir(dataset)
    kf = json.loads((ep / "keyframes.json").read_text())["keyframes"][0]
    folder = dataset / "augment" / ep.name / f"{kf:06d}" / "00"
    for kind in ("rgb", "depth", "mask"):
        (folder / "warp" / kind).mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(folder / "warp/rgb" / f"{i:02d}.png"), np.zeros((30, 40, 3), np.uint8))
        cv2.imwrite(str(folder / "warp/depth" / f"{i:02d}.png"), np.full((30, 40), 900, np.uint16))
        mask = np.zeros((30, 40), np.uint8)
        mask[:, : 10 * (i + 1)] = 255
        cv2.imwrite(str(folder / "warp/mask" / f"{i:02d}.png"), mask)
    K = [[30.0, 0.0, 19.5], [0.0, 30.0, 14.5], [0.0, 0.0, 1.0]]
    AugmentTrajectory(
        episode=ep.name, keyframe=kf, trajectory=0, seed=0, base_camera="front", orbit_center=(0.2, 0.0, 0.8),
        radius_m=1.0, offset_azimuth_deg=10.0, offset_elevation_deg=5.0,
        calibration=CameraCalibration(width=40, height=30, K=K), poses=[np.eye(4).tolist()] * 3,
    ).save(folder / "poses.json")
    report = validate(dataset)
    assert report.ok, report.to_text()
    assert report.summary["augment_views"] == 3
    assert report.summary["mask_coverage"] == pytest.approx({"min": 0.25, "median": 0.5, "max": 0.75})
    mask = cv2.imread(str(folder / "warp/mask/01.png"), cv2.IMREAD_UNCHANGED)
    mask[0, 0] = 7
    cv2.imwrite(str(folder / "warp/mask/01.png"), mask)
    (folder / "warp/rgb/02.png").unlink()
    report = validate(dataset)
    assert any("mask/01.png" in e and "binary" in e for e in messages(report, "augment"))
    assert any("warp/rgb" in e and "missing [2]" in e for e in messages(report, "files"))


def test_config_thresholds_are_used(dataset):
    edit_json(episode_dir(dataset) / "episode.json", lambda d: _shift(d, "front", 0.005))  # 5 mm
    assert validate(dataset).ok
    strict = ValidateConfig(cross_camera_error=0.002, cross_camera_warning=0.001)
    report = validate(dataset, config=strict)
    assert any("camera 'front'" in e for e in messages(report, "cross_camera"))
