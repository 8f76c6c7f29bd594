"""Round trips: synthetic recording -> every source format -> dynarend ingest -> episode == ground truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.ingest.topics import TopicMap
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.run import synthesize

# camera frames at 10 Hz fall on robot samples at 50 Hz, so interpolated state equals the analytic truth
SMALL = dict(duration_s=3.0, width=64, height=48, camera_rate_hz=10.0, robot_rate_hz=50.0, wrist_camera=True)


def ingest(tmp_path, fmt, cfg=None, *, depth_encoding="16UC1", ingest_cfg=None):
    cfg = cfg or SynthConfig(seed=11, **SMALL)
    rec = synthesize([cfg], tmp_path / "rec", fmt, depth_encoding=depth_encoding).episodes[0]
    report = run_ingest(ingest_cfg or IngestConfig(), [rec.recording], tmp_path / "ds")
    return generate_episode(cfg), EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id), report


def quat_close(a, b, tol=1e-6):
    return np.allclose(a, b, atol=tol) or np.allclose(a, -b, atol=tol)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench"])
def test_round_trip_matches_ground_truth(tmp_path, fmt):
    rate = 20.0 if fmt == "rlbench" else SMALL["camera_rate_hz"]  # RLBench runs at 20 Hz and stores no times
    ep, reader, _ = ingest(tmp_path, fmt, SynthConfig(seed=11, **{**SMALL, "camera_rate_hz": rate}))
    n_expected = int(SMALL["duration_s"] * rate) + 1
    assert reader.frame_count == n_expected
    assert reader.cameras == ["front", "left_shoulder", "wrist"]
    state = reader.state()
    for cam in ep.cameras:
        K = reader.intrinsics(cam.name)
        assert np.allclose(K.K, cam.intrinsics.K, atol=1e-9) and not K.is_distorted
    for i in range(reader.frame_count):
        t = int(state["t_ns"][i])
        truth = ep.frames_at(t)
        for cam in ep.cameras:
            T = reader.T_base_cam(cam.name, i)
            assert np.abs(T - ep.camera_pose_at(cam, t)).max() < 1e-6
            assert np.array_equal(reader.rgb(cam.name, i), truth[cam.name].rgb)
            want_mm = np.floor(truth[cam.name].depth_m.astype(np.float64) * 1000 + 0.5).astype(np.uint16)
            got = reader.depth_units(cam.name, i)
            if fmt == "rlbench":  # depth normalised to 24 bits between near and far: within (far-near)/2**24
                assert np.abs(reader.depth_m(cam.name, i) - truth[cam.name].depth_m).max() < 0.0006
            else:
                assert np.array_equal(got, want_mm)  # exact: the recorded millimetres
        rs = ep.robot_state_at(t)
        assert np.allclose(state["joint_pos"][i], rs["joint_pos"], atol=1e-9)
        assert np.allclose(state["joint_vel"][i], rs["joint_vel"], atol=1e-9)
        assert np.allclose(state["ee_pose"][i][:3], rs["ee_pose"][:3], atol=1e-6)
        assert quat_close(state["ee_pose"][i][3:], rs["ee_pose"][3:])
    events = [e.t_ns for e in ep.meta.keyframe_events if e.kind == "gripper"]
    for i, t in enumerate(state["t_ns"]):
        near_event = any(0 <= t - e < 50_000_000 for e in events)  # fingers take ~17 ms to move 2 mm
        if not near_event:
            assert bool(state["gripper_open"][i]) == ep.script.gripper_open_at(t / 1e9)
    m = reader.manifest
    assert m.instruction == ep.meta.instruction
    if fmt != "rlbench":
        assert m.robot.joint_names == list(ep.robot.joint_names)
        assert m.robot.base_frame == "panda_link0" and m.robot.ee_frame == "panda_hand"
    ds = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert ds["episodes"][0]["frame_count"] == n_expected and "ingest" in ds["stages"]


def test_32fc1_depth_and_sync_report_of_an_ideal_recording(tmp_path):
    ep, reader, _ = ingest(tmp_path, "ros2-mcap", depth_encoding="32FC1")
    for i in (0, 7, reader.frame_count - 1):
        t = int(reader.state()["t_ns"][i])
        truth = ep.frames_at(t)["front"].depth_m
        assert np.abs(reader.depth_m("front", i) - truth).max() <= 0.0005 + 1e-7
    sync = reader.manifest.sync
    img = sync["/front/color/image_raw"]
    assert img.kept == reader.frame_count and img.dropped == 0 and img.max_offset_ms == 0.0
    assert abs(sync["/left_shoulder/color/image_raw"].clock_offset_ms) < 0.01


def test_realistic_recording_reports_clock_offset_and_drops(tmp_path):
    real = RealismConfig(clock_offset_ms=(0.0, 30.0), drop_rate=0.15)
    cfg = SynthConfig(
        seed=3, **{**SMALL, "camera_rate_hz": 30.0, "robot_rate_hz": 90.0, "wrist_camera": False}, realism=real
    )
    ep, reader, report = ingest(tmp_path, "ros1", cfg)
    sync = reader.manifest.sync
    off = sync["/left_shoulder/color/image_raw"].clock_offset_ms
    assert off == pytest.approx(30.0, abs=0.01)
    assert any("offset by +30.0 ms" in w for w in report.warnings)
    n_front = ep.frame_count("front")
    n_left = ep.frame_count("left_shoulder")
    assert sync["/front/color/image_raw"].seen == n_front and sync["/left_shoulder/color/image_raw"].seen == n_left
    # frames exist only where both cameras have an image within half a period
    assert reader.frame_count < n_front
    # with the offset corrected, every frame pairs images of the same true instant
    assert sync["/left_shoulder/color/image_raw"].kind == "image" and sync["/joint_states"].kind == "state"
    assert not sync["/left_shoulder/color/image_raw"].clock_offset_corrected
    _, fixed, _ = ingest(tmp_path / "corrected", "ros1", cfg, ingest_cfg=IngestConfig(clock_offsets="correct"))
    assert fixed.manifest.sync["/left_shoulder/color/image_raw"].clock_offset_corrected
    assert not fixed.manifest.sync["/joint_states"].clock_offset_corrected  # robot state is never shifted
    st = fixed.state()
    gt_left = {t for (_, t, _) in [(s.index, s.t_true_ns, s.t_ns) for s in ep.frame_slots if s.camera_index == 1]}
    for i in range(0, fixed.frame_count, 5):
        t = int(st["t_ns"][i])
        if t in gt_left:
            assert np.array_equal(fixed.rgb("left_shoulder", i), ep.frames_at(t)["left_shoulder"].rgb)


def test_topic_map_file_and_print_topics(tmp_path):
    cfg = SynthConfig(seed=1, **{**SMALL, "wrist_camera": False})
    rec = synthesize([cfg], tmp_path / "rec", "mcap").episodes[0]
    from dynarend_data.ingest.rosbag import list_topics
    from dynarend_data.ingest.topics import propose_topic_map

    proposed = propose_topic_map(list_topics(rec.recording))
    assert set(proposed.cameras) == {"front", "left_shoulder"}
    assert proposed.cameras["front"].depth == "/front/aligned_depth_to_color/image_raw"
    assert proposed.cameras["front"].camera_info == "/front/color/camera_info"
    assert proposed.robot.joint_states == "/joint_states" and proposed.instruction_topic == "/instruction"
    path = tmp_path / "map.yaml"
    only_front = proposed.model_copy(update={"cameras": {"front": proposed.cameras["front"]}, "reference": "front"})
    path.write_text(only_front.to_yaml())
    tmap = TopicMap.load(path)
    report = run_ingest(IngestConfig(topic_map=tmap, rate_hz=5.0), [rec.recording], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    assert reader.cameras == ["front"] and reader.frame_count == 16
    assert reader.manifest.frame_rate_hz == 5.0


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_printed_topic_map_ingests_what_ingest_proposes(tmp_path, capsys, fmt):
    """``--print-topics`` > map.yaml, then ``--topics map.yaml``: the same episode as with no map.

    Before, the printed map had no ``ee_frame`` (ingest guesses it from the tf frames, which the printer did not
    read), so the saved map ingested no end-effector pose and the records no actions.
    """
    from dynarend_cli.main import main

    cfg = SynthConfig(seed=3, **{**SMALL, "wrist_camera": False})
    ep = generate_episode(cfg)
    rec = synthesize([cfg], tmp_path / "rec", fmt).episodes[0].recording
    assert main(["ingest", str(rec), "--print-topics"]) == 0
    printed = capsys.readouterr().out
    (tmp_path / "map.yaml").write_text(printed)
    assert TopicMap.load(tmp_path / "map.yaml").robot.ee_frame == ep.meta.ee_frame
    assert main(["ingest", str(rec), "--out", str(tmp_path / "plain")]) == 0
    assert main(["ingest", str(rec), "--out", str(tmp_path / "mapped"), "--topics", str(tmp_path / "map.yaml")]) == 0
    states = [EpisodeReader(next((tmp_path / d / "episodes").iterdir())).state() for d in ("plain", "mapped")]
    assert np.isfinite(states[1]["ee_pose"]).all()
    for key in ("t_ns", "ee_pose", "joint_pos", "gripper_open"):
        assert np.array_equal(states[0][key], states[1][key]), key


def test_real_kuka_joint_states_bag(tmp_path, real_fixtures):
    bag = real_fixtures / "kuka_lwr_joint_states.bag"
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    assert reader.frame_count == 4101 and reader.cameras == []
    st = reader.state()
    assert st["joint_pos"].shape == (4101, 7)
    assert reader.manifest.robot.joint_names == [f"lwr_arm_{i}_joint" for i in range(7)]
    dt = np.diff(st["t_ns"]) / 1e9
    assert np.median(dt) == pytest.approx(0.01, abs=1e-4)
    assert np.isfinite(st["joint_vel"]).all()
    assert reader.manifest.frame_rate_hz == pytest.approx(100.0, rel=0.01)
