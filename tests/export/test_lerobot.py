"""dynarend export --to lerobot: LeRobot v3.0 / v2.1 layout, exact state/action/depth/calibration, PSNR, stats."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.formats import KeyframesManifest

pytest.importorskip("av")
pq = pytest.importorskip("pyarrow.parquet")

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
#: LeRobot's own default video settings (lerobot 0.4.4 encode_video_frames), which the export's default is not
LEROBOT_DEFAULT = ["--vcodec", "libsvtav1", "--pix-fmt", "yuv420p", "--crf", "30"]


@pytest.fixture(scope="module")
def rgbd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A keyframed synthetic 2-camera RGB-D episode (front fixed, wrist moving; 64x48, 25 frames at 8 Hz)."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("lerobot")
    cfg = SynthConfig(seed=3, duration_s=3.0, width=64, height=48, camera_rate_hz=8.0, robot_rate_hz=40.0,
                      num_cameras=1, wrist_camera=True)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0]
    run_ingest(IngestConfig(instruction="pick up the cube"), [rec.recording], tmp / "ds")
    run_keyframes(KeyframeConfig(), tmp / "ds")
    return tmp / "ds"


@pytest.fixture(scope="module")
def exported(rgbd: Path) -> Path:
    """The episode exported with the default settings (h264, yuv444p, crf 13)."""
    out = rgbd.parent / "lr3"
    assert main(["export", str(rgbd), "--to", "lerobot", "--out", str(out)]) == 0
    return out


def _decode(path: Path) -> np.ndarray:
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(((a.astype(np.float64) - b.astype(np.float64)) ** 2).mean())
    return 10 * np.log10(255**2 / mse)


def test_v3_state_action_depth_calibration_exact(rgbd: Path, exported: Path) -> None:

    ep = list_episodes(rgbd)[0]
    reader = EpisodeReader(ep)
    kf = KeyframesManifest.load(ep / KeyframesManifest.FILENAME)
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 8 and info["total_frames"] == 25
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet").to_pydict()
    st, T = reader.state(), reader.frame_count
    g = st["gripper_open"].astype(np.float32)
    state = np.concatenate([st["joint_pos"], g[:, None]], axis=1).astype(np.float32)
    assert np.array_equal(np.array(data["observation.state"], dtype=np.float32), state)
    k = [kf.target_of(t) for t in range(T)]
    action = np.concatenate([st["ee_pose"][k], g[k][:, None]], axis=1).astype(np.float32)
    assert np.array_equal(np.array(data["action"], dtype=np.float32), action)
    assert k[kf.keyframes[0]] == kf.keyframes[1]  # a keyframe targets the following keyframe
    assert np.array_equal(np.array(data["keyframe"]).nonzero()[0], kf.keyframes)
    assert data["t_ns"] == st["t_ns"].tolist()
    assert np.allclose(data["timestamp"], np.arange(T) / 8)
    for cam in reader.cameras:
        depth = np.array(data[f"observation.depth.{cam}"], dtype=np.uint16)
        assert np.array_equal(depth, reader.depth_units(cam, slice(None)))
        assert info["features"][f"observation.depth.{cam}"]["info"]["depth_scale_m"] == 0.001
        assert np.array_equal(np.array(data[f"observation.intrinsics.{cam}"])[0], reader.intrinsics(cam).K)
        poses = np.array(data[f"observation.T_base_cam.{cam}"])
        assert np.array_equal(poses, np.stack([reader.T_base_cam(cam, i) for i in range(T)]))
        rgb = _decode(exported / f"videos/observation.images.{cam}/chunk-000/file-000.mp4")
        assert rgb.shape == (T, 48, 64, 3)
        assert psnr(rgb, reader.rgb(cam, slice(None))) >= 40.0  # measured 41.8 dB (front), 41.0 dB (wrist)
    assert info["features"]["observation.T_base_cam.wrist"]["info"]["moving"] is True
    assert info["features"]["observation.T_base_cam.front"]["info"]["moving"] is False
    tasks = pq.read_table(exported / "meta/tasks.parquet").to_pandas()
    assert list(tasks.index) == ["pick up the cube"] and tasks["task_index"].tolist() == [0]
    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["length"] == [T] and eps["dataset_from_index"] == [0] and eps["dataset_to_index"] == [T]


def test_default_codec_keeps_40_db_and_lerobots_is_one_option_away(rgbd: Path, exported: Path,
                                                                    tmp_path: Path) -> None:
    """Default h264 yuv444p crf 13 (>= 40 dB); LeRobot's default (libsvtav1, yuv420p, crf 30): 31 dB on these 64x48
    frames, chroma subsampling, in fewer bytes (measured 817 vs 1367 bytes per front frame)."""
    vinfo = json.loads((exported / "meta/info.json").read_text())["features"]["observation.images.front"]["info"]
    assert (vinfo["video.codec"], vinfo["video.pix_fmt"]) == ("h264", "yuv444p")
    out = tmp_path / "lr"
    assert main(["export", str(rgbd), "--to", "lerobot", "--out", str(out), *LEROBOT_DEFAULT]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    vinfo = info["features"]["observation.images.front"]["info"]
    assert (vinfo["video.codec"], vinfo["video.pix_fmt"]) == ("av1", "yuv420p")
    assert info["dynarend"]["video"] == {"vcodec": "libsvtav1", "pix_fmt": "yuv420p", "crf": 30, "g": 2}
    reader = EpisodeReader(list_episodes(rgbd)[0])
    video = "videos/observation.images.front/chunk-000/file-000.mp4"
    assert 28 < psnr(_decode(out / video), reader.rgb("front", slice(None))) < 35  # measured 31.4 dB
    assert (out / video).stat().st_size < (exported / video).stat().st_size


def test_yuv444p_with_another_codec_than_h264_refused(rgbd: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    assert main(["export", str(rgbd), "--to", "lerobot", "--out", str(tmp_path / "x"), "--vcodec", "libsvtav1"]) != 0
    assert "--pix-fmt yuv444p: LeRobot allows it with h264 only, found --vcodec libsvtav1" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_stats_equal_recomputation(rgbd: Path, exported: Path) -> None:
    reader = EpisodeReader(list_episodes(rgbd)[0])
    stats = json.loads((exported / "meta/stats.json").read_text())
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet").to_pydict()
    for key in ("observation.state", "action", "action.joint_targets", "observation.ee_pose"):
        x = np.array(data[key], dtype=np.float32)
        s = stats[key]
        assert s["count"] == [25]
        assert np.array_equal(np.array(s["min"], dtype=np.float32), x.min(0))
        assert np.array_equal(np.array(s["max"], dtype=np.float32), x.max(0))
        assert np.allclose(s["mean"], x.astype(np.float64).mean(0), atol=1e-6)
        assert np.allclose(s["std"], x.astype(np.float64).std(0), atol=1e-3)
        width = (x.max(0) - x.min(0)) / 5000 + 1e-9  # LeRobot's quantiles come from 5000-bin histograms
        for q, name in ((0.10, "q10"), (0.50, "q50"), (0.90, "q90")):
            ref = np.quantile(x.astype(np.float64), q, axis=0, method="inverted_cdf")
            assert (np.abs(np.array(s[name]) - ref) <= (x.max(0) - x.min(0)) / 4 + width).all()
    rgb = reader.rgb("front", slice(None)).astype(np.float64)
    s = stats["observation.images.front"]
    assert np.array(s["mean"]).shape == (3, 1, 1) and s["count"] == [25]
    assert np.allclose(np.array(s["mean"]).ravel(), rgb.mean(axis=(0, 1, 2)) / 255, atol=1e-12)
    assert np.allclose(np.array(s["max"]).ravel(), rgb.max(axis=(0, 1, 2)) / 255)


def test_v21_layout(rgbd: Path, tmp_path: Path) -> None:
    out = tmp_path / "lr21"
    assert main(["export", str(rgbd), "--to", "lerobot", "--out", str(out), "--lerobot-version", "2.1"]) == 0
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["total_videos"] == 2
    assert (out / "data/chunk-000/episode_000000.parquet").is_file()
    assert (out / "videos/chunk-000/observation.images.wrist/episode_000000.mp4").is_file()
    assert json.loads((out / "meta/tasks.jsonl").read_text()) == {"task_index": 0, "task": "pick up the cube"}
    assert json.loads((out / "meta/episodes.jsonl").read_text())["length"] == 25


def test_existing_output_refused(rgbd: Path, exported: Path) -> None:
    from dynarend_data.errors import ExportError
    from dynarend_data.export.lerobot import export_lerobot

    with pytest.raises(ExportError, match="exists: pass --overwrite"):
        export_lerobot(rgbd, exported)


@pytest.mark.skipif(not LEROBOT_PY.exists(), reason=f"{LEROBOT_PY} missing: `make lerobot-venv` builds it")
def test_lerobotdataset_reads_export_frame_for_frame(rgbd: Path, exported: Path, tmp_path: Path) -> None:
    """LeRobot's own LeRobotDataset (lerobot-dataset 0.4.4, its venv) loads the default export; frame for frame,
    RGB >= 40 dB PSNR through LeRobot's own decoder (measured 41.8 dB front, 41.0 dB wrist)."""
    reader = EpisodeReader(list_episodes(rgbd)[0])
    np.savez(tmp_path / "ref.npz", state=np.array(pq.read_table(exported / "data/chunk-000/file-000.parquet")
                                                  .column("observation.state").to_pylist(), dtype=np.float32),
             **{f"rgb_{c}": reader.rgb(c, slice(None)) for c in reader.cameras},
             **{f"depth_{c}": reader.depth_units(c, slice(None)) for c in reader.cameras})
    script = Path(__file__).with_name("lerobot_read.py")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    res = subprocess.run([str(LEROBOT_PY), str(script), str(exported), str(tmp_path / "ref.npz")],
                         capture_output=True, text=True, timeout=300, env=env)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["frames"] == 25 and out["state_equal"] and out["action_equal"] and out["depth_equal"]
    assert min(out["psnr"].values()) >= 40.0
    assert out["stats_equal"], out


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__]))
