"""Records for every robot: an unknown gripper, a camera-only episode, a one-frame episode (issue 16).

Each episode is written through the public episode writer from the ingested synthetic one
(:mod:`fixtures.robot_variants`), then goes through the real keyframe stage, records writer, reader and validate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fixtures.robot_variants import box_in_camera, derive_dataset

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.dataset.layout import GRIPPER_UNKNOWN
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.keyframes.heuristics import KeyframeConfig
from dynarend_data.keyframes.stage import run_keyframes
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig
from dynarend_data.records.layout import check_sample
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.records.samples import plan_samples
from dynarend_data.validate.run import validate

CFG = dict(resolution=32, max_points=1500, generated_views=0, shard_size=400_000)


def _samples(out: Path) -> list[dict]:
    return list(RecordsDataset(out, decode="numpy"))


def _episode(ds: Path) -> EpisodeReader:
    return EpisodeReader(next((ds / "episodes").iterdir()))


def test_unknown_gripper_keeps_pose_actions(records_dataset: Path, tmp_path: Path) -> None:
    ds = derive_dataset(records_dataset, tmp_path / "ds", gripper=False)
    reader = _episode(ds)
    st = reader.state()
    assert (st["gripper_open"] == GRIPPER_UNKNOWN).all() and np.isfinite(st["ee_pose"]).all()
    run_keyframes(KeyframeConfig(), ds)
    cfg = RecordsConfig(**CFG)
    report = build_records(cfg, ds, tmp_path / "rec")
    kf = {reader.id: KeyframesManifest.load(reader.path / KeyframesManifest.FILENAME)}
    plan = plan_samples(cfg, kf)
    assert report.skipped == [] and report.samples == len(plan) == reader.frame_count
    assert any("gripper state unknown at the next keyframe" in n for n in report.notes)
    samples = _samples(tmp_path / "rec")
    worst = 0.0
    for s, src in zip(samples, plan):
        meta = s["meta"]
        assert meta["frame"] == src.frame and meta["next_keyframe"] == src.keyframe
        assert meta["has_action"] and not meta["gripper_known"] and not meta["state_gripper_known"]
        assert s["action.gripper_open"].tolist() == [-1.0] and s["state.gripper_open"].tolist() == [-1.0]
        ee_k = st["ee_pose"][src.keyframe]
        worst = max(worst, float(np.abs(s["action.position"] - ee_k[:3]).max()),
                    float(np.abs(s["action.quaternion"] - ee_k[3:7]).max()),
                    float(np.abs(s["state.ee_pose"] - st["ee_pose"][src.frame]).max()))
        assert check_sample(s) == []
    assert worst < 1e-6, worst
    rep = validate(tmp_path / "rec")
    assert rep.ok, rep.to_text() if hasattr(rep, "to_text") else rep


def test_camera_only_episode_gives_reconstruction_only_samples(records_dataset: Path, tmp_path: Path) -> None:
    src_reader = _episode(records_dataset)
    T_base_front = src_reader.T_base_cam("front", 0)
    ds = derive_dataset(records_dataset, tmp_path / "ds", robot=False, base_camera="front")
    reader = _episode(ds)
    st = reader.state()
    assert np.isnan(st["ee_pose"]).all() and "joint_vel" not in st
    np.testing.assert_allclose(reader.T_base_cam("front", 0), np.eye(4), atol=1e-12)
    report_kf = run_keyframes(KeyframeConfig(), ds)
    # 25 frames at 8 Hz, no robot state: a keyframe every 1 s (frames 8, 16) and the last frame
    assert report_kf.episodes[0].keyframes == [8, 16, 24]
    assert report_kf.episodes[0].criterion == "time"
    assert any("no robot state" in w for w in report_kf.warnings)
    lo, hi = box_in_camera(T_base_front)  # the same scene volume, in the front camera's frame
    cfg = RecordsConfig(**CFG, workspace_min=lo, workspace_max=hi, points_dtype="float32")
    report = build_records(cfg, ds, tmp_path / "rec")
    assert report.skipped == [] and report.samples == 25
    assert any("no end-effector pose in any frame" in n for n in report.notes)
    samples = _samples(tmp_path / "rec")
    for s in samples:
        assert not s["meta"]["has_action"]
        assert not [f for f in s if f.startswith(("action.", "state."))]
        assert s["points"].shape[0] > 500  # the scene is there, in the camera's frame
        assert check_sample(s) == []
    assert [s["meta"]["next_keyframe"] for s in samples[:9]] == [8] * 8 + [16]
    rep = validate(tmp_path / "rec")
    assert rep.ok, rep
    assert validate(ds).ok
    assert RecordsDataset(tmp_path / "rec").has_member("action.position").sum() == 0


def test_one_frame_episode_has_one_keyframe_and_one_sample(records_dataset: Path, tmp_path: Path) -> None:
    # frame 15: at frames 10 and 20 the wrist view overlaps left_shoulder's only along an occlusion edge, and one
    # frame is all validate's cross-camera check then has
    ds = derive_dataset(records_dataset, tmp_path / "ds", frames=[15])
    report_kf = run_keyframes(KeyframeConfig(), ds)
    assert report_kf.episodes[0].keyframes == [0] and report_kf.episodes[0].reasons == ["last"]
    kf = KeyframesManifest.load(_episode(ds).path / KeyframesManifest.FILENAME)
    assert kf.next_keyframe == [0]
    report = build_records(RecordsConfig(**CFG), ds, tmp_path / "rec")
    assert report.samples == 1 and report.skipped == []
    (s,) = _samples(tmp_path / "rec")
    assert s["meta"]["frame"] == s["meta"]["next_keyframe"] == 0
    src_ee = _episode(records_dataset).state()["ee_pose"][15]
    assert np.abs(s["action.position"] - src_ee[:3]).max() < 1e-6
    np.testing.assert_array_equal(s["t.rgb"], s["k.rgb"])
    assert check_sample(s) == []
    assert validate(tmp_path / "rec").ok
    assert validate(ds).ok


def test_a_stray_action_member_is_a_layout_problem(records_dataset: Path, tmp_path: Path) -> None:
    ds = derive_dataset(records_dataset, tmp_path / "ds", robot=False, frames=[0, 1, 2])
    run_keyframes(KeyframeConfig(), ds)
    build_records(RecordsConfig(**CFG), ds, tmp_path / "rec")
    s = _samples(tmp_path / "rec")[0]
    s["action.position"] = np.zeros(3, np.float32)
    assert any("present although meta.has_action is false" in p for p in check_sample(s))
    s2 = {k: v for k, v in s.items() if k != "action.position"}
    s2["meta"] = {**s2["meta"], "has_action": True}
    assert any("action.position: missing" in p for p in check_sample(s2))


@pytest.mark.parametrize("flag,value", [(True, -1.0), (False, 1.0)])
def test_gripper_value_must_match_its_flag(built_records, flag: bool, value: float) -> None:
    _, out, _ = built_records
    s = next(iter(RecordsDataset(out, decode="numpy")))
    s["meta"] = {**s["meta"], "gripper_known": flag}
    s["action.gripper_open"] = np.array([value], np.float32)
    assert any("action.gripper_open: expected" in p for p in check_sample(s))
