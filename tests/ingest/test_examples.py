"""The worked examples of docs/own_logs.md, run as a user runs them, on inputs built from the synthetic generator.

Each input is written from one synthetic episode (which knows the truth): a UR-RTDE-style ``robot.npz`` (q, qd and
the TCP pose as a rotation vector, at 100 Hz, on a controller clock that starts at 1234.5 s) with a fixed and a
tool camera, and a folder of RGB-D PNGs with a TUM poses file. The example runs as a subprocess; the episode it
writes is compared with the truth, then goes through keyframe -> (augment) -> records -> validate.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.dataset.layout import GRIPPER_UNKNOWN
from dynarend_data.errors import IngestError
from dynarend_data.geometry.se3 import (
    matrix_to_axis_angle,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rotation_distance,
)
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.types import CameraFrame

REPO = Path(__file__).resolve().parents[2]
# cameras at 10 Hz and the robot at 100 Hz over 2 s: every camera stamp is a robot sample, so the resampled state
# is the recorded one exactly (21 frames)
CFG = SynthConfig(seed=3, duration_s=2.0, width=64, height=48, num_cameras=1, wrist_camera=True, camera_rate_hz=10,
                  robot_rate_hz=100, episode_id="ur_demo")
T0_S = 1234.5  # RTDE getTimestamp(): seconds since the controller started
N_FRAMES = 21


@pytest.fixture(scope="module")
def synth():  # type: ignore[no-untyped-def]
    ep = generate_episode(CFG)
    frames: dict[str, list[CameraFrame]] = {c.name: [] for c in ep.cameras}
    for f in ep.camera_frames(workers=1):
        frames[f.camera].append(f)
    return ep, frames


def _camera_info_yaml(path: Path, name: str, K: np.ndarray, width: int, height: int) -> None:
    """What ROS camera_calibration writes (camera_calibration_parsers' YAML spelling)."""
    P = np.hstack([K, np.zeros((3, 1))])
    path.write_text(yaml.safe_dump({
        "image_width": width, "image_height": height, "camera_name": name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": K.reshape(-1).tolist()},
        "distortion_model": "plumb_bob", "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5},
        "rectification_matrix": {"rows": 3, "cols": 3, "data": np.eye(3).reshape(-1).tolist()},
        "projection_matrix": {"rows": 3, "cols": 4, "data": P.reshape(-1).tolist()},
    }, sort_keys=False))


def _write_images(folder: Path, frames: list[CameraFrame]) -> None:
    import cv2

    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(folder / "rgb" / f"{i:06d}.png"), f.rgb[:, :, ::-1])
        mm = np.round(f.depth_m.astype(np.float64) * 1000.0).astype(np.uint16)  # uint16 millimetres
        assert cv2.imwrite(str(folder / "depth" / f"{i:06d}.png"), mm)


def _run(script: str, *args: str | Path) -> str:
    done = subprocess.run([sys.executable, str(REPO / "examples" / script), *map(str, args)], capture_output=True,
                          text=True, timeout=120, cwd=REPO)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _depth_checks(reader: EpisodeReader, cam: str, frames: list[CameraFrame]) -> None:
    for i, f in enumerate(frames):
        got = reader.frame(i)
        assert np.array_equal(got.rgb[cam], f.rgb)  # exact, RGB order
        mm = np.round(f.depth_m.astype(np.float64) * 1000.0)
        assert np.max(np.abs(got.depth_m[cam] - mm * 0.001)) < 1e-6  # the PNG's millimetres, in metres
        assert np.max(np.abs(got.depth_m[cam] - f.depth_m)) <= 0.0005 + 1e-6  # the truth, to half a mm


def _pipeline(ds: Path, tmp_path: Path, *, augment: bool = False) -> tuple[int, bool]:
    """keyframe -> (augment) -> records -> validate on ``ds``: (record samples, whether records has actions)."""
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.reader import RecordsDataset
    from dynarend_data.validate.run import validate

    kf = run_keyframes(KeyframeConfig(), ds)
    assert kf.episodes[0].keyframes and kf.episodes[0].keyframes[-1] == N_FRAMES - 1
    views = 0
    if augment:
        from dynarend_data.augment.stage import AugmentConfig, run_augment

        run_augment(AugmentConfig(trajectories=1, frames=2, resolution=32, seed=1), ds)
        views = 1
    cfg = RecordsConfig(resolution=32, max_points=1500, generated_views=views, shard_size=400_000)
    report = build_records(cfg, ds, tmp_path / "rec")
    assert report.skipped == [] and report.samples > 0
    rep = validate(tmp_path / "rec")
    assert rep.ok, rep
    assert validate(ds).ok
    samples = list(RecordsDataset(tmp_path / "rec", decode="numpy"))
    assert len(samples) == report.samples
    return report.samples, all(s["meta"]["has_action"] for s in samples)


def test_ur_rtde_npy_example(synth, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ep, frames = synth
    robot = ep.robot
    src = tmp_path / "ur_demo"
    src.mkdir()
    axis, angle = matrix_to_axis_angle(quat_xyzw_to_matrix(robot.ee_pose[:, 3:]))
    np.savez(src / "robot.npz", timestamps=T0_S + robot.t_ns / 1e9, q=robot.joint_pos, qd=robot.joint_vel,
             tcp_pose=np.concatenate([robot.ee_pose[:, :3], axis * angle[:, None]], axis=1),
             joint_names=np.array(robot.joint_names))  # 7 joints (a Panda): not UR's 6, so they are named
    for cam in ep.cameras:
        folder = src / "cameras" / cam.name
        _write_images(folder, frames[cam.name])
        _camera_info_yaml(folder / "intrinsics.yaml", cam.name, cam.intrinsics.K, CFG.width, CFG.height)
        mount = ("T_tcp_cam.txt", cam.T_ee_cam) if cam.is_wrist else ("T_base_cam.txt", cam.T_base_cam)
        np.savetxt(folder / mount[0], mount[1], fmt="%.17g")
        np.savetxt(folder / "times.txt", [T0_S + f.t_ns / 1e9 for f in frames[cam.name]], fmt="%.9f")

    out = _run("ur_rtde_npy.py", src, "--out", tmp_path / "ds", "--instruction", ep.meta.instruction)
    reader = EpisodeReader(Path(out.strip()))
    m = reader.manifest
    assert reader.frame_count == N_FRAMES and m.frame_rate_hz == pytest.approx(10.0)
    assert m.source.kind == "ur_rtde" and m.instruction == ep.meta.instruction
    assert m.robot.joint_names == list(robot.joint_names) and m.robot.base_frame == "base"
    assert m.cameras["front"].depth_to_color is not None and m.cameras["front"].depth_to_color.source == "driver"
    st = reader.state()
    rows = np.searchsorted(robot.t_ns, [f.t_ns for f in frames["front"]])  # the robot samples at the frame times
    assert np.array_equal(rows, np.arange(N_FRAMES) * 10)
    t_expected = np.round((T0_S + robot.t_ns[rows] / 1e9) * 1e9).astype(np.int64)
    assert np.array_equal([reader.frame(i).t_ns for i in range(N_FRAMES)], t_expected)
    assert np.max(np.abs(st["joint_pos"] - robot.joint_pos[rows])) < 1e-6
    assert np.max(np.abs(st["joint_vel"] - robot.joint_vel[rows])) < 1e-6
    assert np.max(np.abs(st["ee_pose"][:, :3] - robot.ee_pose[rows, :3])) < 1e-6
    rot_err = rotation_distance(quat_xyzw_to_matrix(st["ee_pose"][:, 3:7]),
                                quat_xyzw_to_matrix(robot.ee_pose[rows, 3:]))
    assert np.max(rot_err) < 1e-6  # rad, after rotvec -> quaternion
    assert (st["gripper_open"] == GRIPPER_UNKNOWN).all()  # RTDE has no gripper signal: unknown, not guessed
    front = next(c for c in ep.cameras if c.name == "front")
    assert np.max(np.abs(reader.T_base_cam("front", 0) - front.T_base_cam)) < 1e-9
    for i, f in enumerate(frames["wrist"]):  # the tool camera: T_base_tcp(t) @ T_tcp_cam
        assert np.max(np.abs(reader.T_base_cam("wrist", i) - f.T_base_cam)) < 1e-6
    for cam in ("front", "wrist"):
        _depth_checks(reader, cam, frames[cam])
    samples, actions = _pipeline(tmp_path / "ds", tmp_path, augment=True)
    assert samples == N_FRAMES and actions  # gripper unknown: pose actions still (the gripper masked)


def test_rgbd_folder_example(synth, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ep, frames = synth
    wrist = frames["wrist"]  # a moving camera
    src = tmp_path / "scan"
    _write_images(src, wrist)
    cam = next(c for c in ep.cameras if c.name == "wrist")
    _camera_info_yaml(src / "intrinsics.yaml", "wrist", cam.intrinsics.K, CFG.width, CFG.height)
    t0 = 1_700_000_000.0  # Unix epoch seconds, with TUM's six decimals: float64 alone would be off by ~0.1 us
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for f in wrist:
        p, q = f.T_base_cam[:3, 3], matrix_to_quat_xyzw(f.T_base_cam[:3, :3])
        lines.append(f"{t0 + f.t_ns / 1e9:.6f} " + " ".join(f"{v:.17g}" for v in (*p, *q)))
    (src / "poses.txt").write_text("\n".join(lines) + "\n")

    out = _run("rgbd_folder.py", src, "--out", tmp_path / "ds", "--camera", "hand")
    reader = EpisodeReader(Path(out.strip()))
    m = reader.manifest
    assert reader.frame_count == N_FRAMES and m.robot.base_frame == "world" and m.source.kind == "rgbd_folder"
    assert m.cameras["hand"].T_base_cam is None  # moving
    assert [reader.frame(i).t_ns for i in range(N_FRAMES)] == [1_700_000_000_000_000_000 + f.t_ns for f in wrist]
    for i, f in enumerate(wrist):
        assert np.max(np.abs(reader.T_base_cam("hand", i) - f.T_base_cam)) < 1e-6
    st = reader.state()
    assert np.isnan(st["ee_pose"]).all() and (st["gripper_open"] == GRIPPER_UNKNOWN).all()
    _depth_checks(reader, "hand", wrist)
    samples, actions = _pipeline(tmp_path / "ds", tmp_path)
    assert samples == N_FRAMES and not actions  # camera-only: reconstruction-only samples


def test_examples_refuse_bad_input_by_name(synth, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ep, frames = synth
    src = tmp_path / "scan"
    _write_images(src, frames["wrist"][:3])
    cam = next(c for c in ep.cameras if c.name == "wrist")
    _camera_info_yaml(src / "intrinsics.yaml", "wrist", cam.intrinsics.K, CFG.width, CFG.height)
    (src / "poses.txt").write_text("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n")
    done = subprocess.run([sys.executable, str(REPO / "examples" / "rgbd_folder.py"), str(src), "--out",
                           str(tmp_path / "ds")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1
    assert "poses.txt: expected one pose per image (3), found 2" in done.stderr
    assert not (tmp_path / "ds").exists()
    (src / "poses.txt").write_text("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0.1 0.2 0.3 0\n0.2 0 0 0 0 0 0 1\n")
    done = subprocess.run([sys.executable, str(REPO / "examples" / "rgbd_folder.py"), str(src), "--out",
                           str(tmp_path / "ds")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and "poses.txt:2: expected a unit quaternion qx qy qz qw, found norm 0.374" in \
        done.stderr


def test_ur_log_layouts(synth, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import importlib.util

    spec = importlib.util.spec_from_file_location("ur_rtde_npy", REPO / "examples" / "ur_rtde_npy.py")
    assert spec is not None and spec.loader is not None
    ur = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ur)
    robot = synth[0].robot
    t, q, qd = T0_S + robot.t_ns / 1e9, robot.joint_pos[:, :6], robot.joint_vel[:, :6]  # a six-joint arm
    tcp = np.concatenate([robot.ee_pose[:, :3], np.zeros((len(t), 3))], axis=1)
    np.save(tmp_path / "cols.npy", np.column_stack([t, q, qd, tcp]))  # [t, q*6, qd*6, x y z rx ry rz]
    rec = np.zeros(len(t), dtype=[("timestamp", "f8"), ("actual_q", "f8", 6), ("actual_TCP_pose", "f8", 6)])
    rec["timestamp"], rec["actual_q"], rec["actual_TCP_pose"] = t, q, tcp  # RTDE's names, no qd
    np.save(tmp_path / "rec.npy", rec)
    for name in ("cols.npy", "rec.npy"):
        log = ur.load_log(tmp_path / name)
        assert np.array_equal(log["q"], q) and np.array_equal(log["tcp_pose"], tcp) and np.array_equal(
            log["timestamps"], t)
        assert ("qd" in log) == (name == "cols.npy")
        assert ur.joint_names(log, tmp_path / name) == ur.UR_JOINTS
    np.savez(tmp_path / "seven.npz", timestamps=t, q=robot.joint_pos, tcp_pose=tcp)
    with pytest.raises(IngestError, match=r"seven.npz: q has 7 joints, not a UR arm's 6: store joint_names"):
        ur.joint_names(ur.load_log(tmp_path / "seven.npz"), tmp_path / "seven.npz")
    np.savez(tmp_path / "short.npz", timestamps=t, q=q, tcp_pose=tcp[:, :5])
    with pytest.raises(IngestError, match=r"short.npz: tcp_pose: expected shape \(201, 6\) .* found \(201, 5\)"):
        ur.load_log(tmp_path / "short.npz")
