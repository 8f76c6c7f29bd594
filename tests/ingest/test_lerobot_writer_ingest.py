"""A LeRobot v3 dataset written by LeRobot's own writer (lerobot-dataset 0.4.4) ingests, keyframes, augments, records.

The frames come from a synthetic 2-camera RGB-D episode (front fixed, wrist moving; 64x48, 17 frames at 8 Hz);
``lerobot_write.py`` runs in ``.venv-lerobot`` with only numpy + LeRobot and writes them with
``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize`` at LeRobot's default codec.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.formats import KeyframesManifest

pytest.importorskip("av")
pytest.importorskip("pyarrow")

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
pytestmark = pytest.mark.skipif(not LEROBOT_PY.exists(),
                                reason=f"{LEROBOT_PY} missing: `make lerobot-venv` builds LeRobot's venv")
FPS = 8


def _write(frames: Path, out: Path, *args: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    res = subprocess.run([str(LEROBOT_PY), str(Path(__file__).with_name("lerobot_write.py")), str(frames), str(out),
                          str(FPS), *args], capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The synthetic episode (ingested: the truth) and its frames as .npy files for the LeRobot writer."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("lerobot_writer")
    cfg = SynthConfig(seed=7, duration_s=2.0, width=64, height=48, camera_rate_hz=float(FPS), robot_rate_hz=40.0,
                      num_cameras=1, wrist_camera=True)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0]
    run_ingest(IngestConfig(instruction="pick up the cube"), [rec.recording], tmp / "truth")
    reader = EpisodeReader(list_episodes(tmp / "truth")[0])
    st, T = reader.state(), reader.frame_count
    frames = tmp / "frames"
    frames.mkdir()
    np.save(frames / "state.npy", np.concatenate([st["joint_pos"], st["gripper_open"][:, None]], 1).astype(np.float32))
    np.save(frames / "ee_pose.npy", st["ee_pose"].astype(np.float32))
    np.save(frames / "t_ns.npy", st["t_ns"].astype(np.int64))
    for cam in reader.cameras:
        np.save(frames / f"rgb_{cam}.npy", reader.rgb(cam, slice(None)))
        np.save(frames / f"depth_{cam}.npy", reader.depth_units(cam, slice(None)).astype(np.uint16))
        np.save(frames / f"K_{cam}.npy", reader.intrinsics(cam).K.astype(np.float64))
        np.save(frames / f"T_{cam}.npy", np.stack([reader.T_base_cam(cam, i) for i in range(T)]))
    (frames / "names.json").write_text(json.dumps({
        "state_names": [*reader.manifest.robot.joint_names, "gripper_open"], "task": "pick up the cube",
        "cameras": list(reader.cameras), "depth_scale_m": 0.001}))
    return tmp / "truth", frames


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255**2 / ((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean()))


def test_lerobot_written_dataset_ingests_augments_records(source: tuple[Path, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    truth, frames = source
    lr = tmp_path / "lr"
    made = _write(frames, lr, "--extras")
    assert made["frames"] == 17 and made["episodes"] == 1 and (made["codec"], made["pix_fmt"]) == ("av1", "yuv420p")
    assert {"observation.depth.wrist", "observation.intrinsics.front", "observation.T_base_cam.wrist"} <= set(
        made["features"])
    ds = tmp_path / "ds"
    assert main(["ingest", str(lr), "--out", str(ds)]) == 0  # no options: the extras carry depth and calibration
    a, b = EpisodeReader(list_episodes(truth)[0]), EpisodeReader(list_episodes(ds)[0])
    assert b.id == "lr_ep000000" and b.frame_count == a.frame_count == 17 and b.cameras == a.cameras
    assert b.manifest.instruction == "pick up the cube"
    assert b.manifest.robot.joint_names == a.manifest.robot.joint_names
    sa, sb = a.state(), b.state()
    assert np.array_equal(sb["t_ns"], sa["t_ns"]) and np.array_equal(sb["gripper_open"], sa["gripper_open"])
    for key in ("joint_pos", "ee_pose"):  # float32 in LeRobot: equal to the float32 values
        assert np.array_equal(sb[key].astype(np.float32), sa[key].astype(np.float32))
    psnr = {}
    for cam in a.cameras:
        assert np.array_equal(b.depth_units(cam, slice(None)), a.depth_units(cam, slice(None)))
        assert np.array_equal(b.intrinsics(cam).K, a.intrinsics(cam).K)
        for i in range(a.frame_count):
            assert np.array_equal(b.T_base_cam(cam, i), a.T_base_cam(cam, i))
        psnr[cam] = _psnr(b.rgb(cam, slice(None)), a.rgb(cam, slice(None)))
    assert min(psnr.values()) >= 30.0, psnr  # LeRobot's default (libsvtav1 yuv420p crf 30): 31.2 / 30.7 dB
    assert b.manifest.cameras["wrist"].poses_key is not None and b.manifest.cameras["front"].T_base_cam is not None

    assert main(["keyframe", str(ds)]) == 0
    assert main(["augment", str(ds), "--trajectories", "1", "--frames", "2", "--resolution", "32"]) == 0
    keyframes = [p for p in (ds / "augment").glob("*/*") if p.is_dir()]
    assert len(keyframes) >= 2
    rec = tmp_path / "records"
    assert main(["records", str(ds), "--out", str(rec), "--resolution", "32", "--max-points", "1000",
                 "--generated-views", "0", "--frames", "keyframes"]) == 0
    assert json.loads((rec / "index.json").read_text())["total_samples"] == len(keyframes) > 0
    for target in (ds, rec):
        capsys.readouterr()
        assert main(["validate", str(target), "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["sound"] and report["counts"]["error"] == 0, report


def test_plain_lerobot_dataset_takes_calib_and_says_depth(source: tuple[Path, Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """No extras (as LeRobot records): intrinsics from a camera_info YAML, the pose from a second file."""
    truth, frames = source
    lr = tmp_path / "plain"
    made = _write(frames, lr, "--cameras", "front")
    assert not [f for f in made["features"] if f.startswith(("observation.depth", "observation.intrinsics",
                                                              "observation.T_base_cam", "observation.ee_pose"))]
    a = EpisodeReader(list_episodes(truth)[0])
    K, T = a.intrinsics("front").K, a.T_base_cam("front", 0)
    (tmp_path / "front.yaml").write_text(json.dumps({
        "header": {"frame_id": "front"}, "width": 64, "height": 48, "distortion_model": "plumb_bob",
        "D": [0.0] * 5, "K": K.ravel().tolist()}))
    (tmp_path / "T_base_front.yaml").write_text(json.dumps({"parent": "base", "child": "front",
                                                           "matrix": T.tolist()}))
    ds = tmp_path / "ds"
    capsys.readouterr()
    assert main(["ingest", str(lr), "--out", str(ds)]) == 1
    err = capsys.readouterr().err
    assert "camera 'front' has no calibration" in err and "--calib FILE" in err, err
    assert main(["ingest", str(lr), "--out", str(ds), "--calib", str(tmp_path / "front.yaml")]) == 1
    err = capsys.readouterr().err
    assert "front.yaml: camera 'front': expected intrinsics and a pose" in err and "found no pose" in err, err
    assert main(["ingest", str(lr), "--out", str(ds), "--calib", str(tmp_path / "front.yaml"),
                 "--calib", str(tmp_path / "T_base_front.yaml")]) == 0
    err = capsys.readouterr().err
    assert "no depth (observation.depth.front)" in err and "depth estimator plugin" in err, err
    assert "no end-effector pose (observation.ee_pose)" in err, err
    b = EpisodeReader(list_episodes(ds)[0])
    assert b.cameras == ["front"] and b.frame_count == 17 and b.manifest.cameras["front"].depth_key is None
    assert np.array_equal(b.intrinsics("front").K, K)
    pose_err = max(float(np.abs(b.T_base_cam("front", i) - T).max()) for i in range(17))
    assert pose_err < 1e-12, pose_err  # measured 1.1e-16: the calibration loader re-orthonormalises (SVD)
    assert np.array_equal(b.state()["joint_pos"].astype(np.float32), a.state()["joint_pos"].astype(np.float32))
    assert main(["keyframe", str(ds)]) == 0
    kf = KeyframesManifest.load(list_episodes(ds)[0] / KeyframesManifest.FILENAME)
    assert len(kf.keyframes) >= 2 and kf.keyframes[-1] == 16
