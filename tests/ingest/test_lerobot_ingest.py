"""dynarend ingest of a LeRobot dataset folder: our export reads back exact; missing depth / calibration are said."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.errors import IngestError
from dynarend_data.ingest.run import IngestConfig, run_ingest

pytest.importorskip("av")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")


@pytest.fixture(scope="module")
def export(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("lerobot_ingest")
    cfg = SynthConfig(seed=5, duration_s=2.0, width=64, height=48, camera_rate_hz=8.0, robot_rate_hz=40.0,
                      num_cameras=1, wrist_camera=True)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0]
    run_ingest(IngestConfig(instruction="stack"), [rec.recording], tmp / "ds")
    run_keyframes(KeyframeConfig(), tmp / "ds")
    assert main(["export", str(tmp / "ds"), "--to", "lerobot", "--out", str(tmp / "lr"), "--vcodec", "h264",
                 "--pix-fmt", "yuv444p", "--crf", "0"]) == 0
    return tmp / "ds", tmp / "lr"


def test_round_trip(export: tuple[Path, Path], tmp_path: Path) -> None:
    ds, lr = export
    report = run_ingest(IngestConfig(), [lr], tmp_path / "back")
    assert report.warnings == []
    a, b = EpisodeReader(list_episodes(ds)[0]), EpisodeReader(list_episodes(tmp_path / "back")[0])
    assert b.id == "lr_ep000000" and b.frame_count == a.frame_count == 17 and b.cameras == a.cameras
    assert b.manifest.instruction == "stack" and b.manifest.robot.joint_names == a.manifest.robot.joint_names
    sa, sb = a.state(), b.state()
    assert np.array_equal(sb["t_ns"], sa["t_ns"]) and np.array_equal(sb["gripper_open"], sa["gripper_open"])
    for key in ("joint_pos", "ee_pose"):  # float32 in LeRobot: equal to the float32 values
        assert np.array_equal(sb[key].astype(np.float32), sa[key].astype(np.float32))
    for cam in a.cameras:
        assert np.array_equal(b.depth_units(cam, slice(None)), a.depth_units(cam, slice(None)))
        assert np.array_equal(b.intrinsics(cam).K, a.intrinsics(cam).K)
        for i in range(a.frame_count):
            assert np.array_equal(b.T_base_cam(cam, i), a.T_base_cam(cam, i))
        err = b.rgb(cam, slice(None)).astype(np.float64) - a.rgb(cam, slice(None))
        assert 10 * np.log10(255**2 / (err**2).mean()) >= 40.0
    assert (b.manifest.cameras["wrist"].poses_key is not None) and b.manifest.cameras["front"].T_base_cam is not None


def _strip(lr: Path, out: Path, prefixes: tuple[str, ...]) -> Path:
    """A copy of the export without the columns/features starting with ``prefixes`` (as plain LeRobot has)."""
    shutil.copytree(lr, out)
    info = json.loads((out / "meta/info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items() if not k.startswith(prefixes)}
    (out / "meta/info.json").write_text(json.dumps(info))
    path = out / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path)
    pq.write_table(t.select([n for n in t.column_names if not n.startswith(prefixes)]), path)
    return out


def test_no_calibration_says_calib(export: tuple[Path, Path], tmp_path: Path) -> None:
    plain = _strip(export[1], tmp_path / "plain", ("observation.intrinsics.", "observation.T_base_cam."))
    with pytest.raises(IngestError, match=r"camera 'front' has no calibration .*pass --calib FILE"):
        run_ingest(IngestConfig(), [plain], tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_no_depth_warns_depth_estimator(export: tuple[Path, Path], tmp_path: Path) -> None:
    plain = _strip(export[1], tmp_path / "plain", ("observation.depth.",))
    report = run_ingest(IngestConfig(), [plain], tmp_path / "out")
    assert len(report.warnings) == 2 and all("depth estimator plugin" in w for w in report.warnings)
    b = EpisodeReader(list_episodes(tmp_path / "out")[0])
    assert b.manifest.cameras["front"].depth_key is None and b.frame_count == 17
