"""The augment stage on a synthetic dataset: layout, quality against ground truth, resume, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.augment.stage import AugmentConfig, run_augment, trajectory_dir
from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import AugmentError
from dynarend_data.formats import AugmentTrajectory, DatasetManifest
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.keyframes.heuristics import KeyframeConfig
from dynarend_data.keyframes.stage import run_keyframes
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.run import synthesize


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("aug")
    cfg = SynthConfig(seed=3, duration_s=3.0, width=320, height=240, camera_rate_hz=10.0, robot_rate_hz=50.0)
    rec = synthesize([cfg], root / "rec", "mcap").episodes[0].recording
    run_ingest(IngestConfig(), [rec], root / "ds")
    run_keyframes(KeyframeConfig(), root / "ds")
    return root / "ds", generate_episode(cfg)


def _read(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return img[..., ::-1] if img.ndim == 3 else img


def test_layout_quality_and_resume(dataset, tmp_path):
    ds, ep = dataset
    import shutil

    work = tmp_path / "ds"
    shutil.copytree(ds, work)
    cfg = AugmentConfig(trajectories=1, frames=3, layout="see3d", seed=1)
    report = run_augment(cfg, work)
    reader = EpisodeReader(next((work / "episodes").iterdir()))
    kfs = [int(p.name) for p in sorted((work / "augment" / reader.id).iterdir())]
    assert report.written == len(kfs) and not report.failures
    ws = DatasetManifest.load(work / DatasetManifest.FILENAME).workspace  # "auto", resolved once by run_augment
    assert ws is not None and ws.setting == "auto"
    resolved = cfg.model_copy(update={"workspace": Workspace.from_bounds(ws.lower, ws.upper)})
    psnrs, depth_err = [], []
    for k in kfs:
        assert (trajectory_dir(work, reader.id, k, 0).parent / "cloud.ply").stat().st_size > 10_000
        for t in range(1):
            d = trajectory_dir(work, reader.id, k, t)
            meta = AugmentTrajectory.load(d / "poses.json")
            assert len(meta.poses) == 3 and meta.config_hash == resolved.warp_hash()
            assert np.allclose(meta.poses[0], reader.T_base_cam(meta.base_camera, k), atol=1e-9)
            assert abs(meta.offset_azimuth_deg) <= 30 and abs(meta.offset_elevation_deg) <= 30
            K = CameraIntrinsics.from_K(np.array(meta.calibration.K), 256, 256)
            t_ns = int(reader.state()["t_ns"][k])
            for n in (0, 2):
                rgb = _read(d / "warp" / "rgb" / f"{n:02d}.png")
                depth = _read(d / "warp" / "depth" / f"{n:02d}.png") / 1000.0
                mask = _read(d / "warp" / "mask" / f"{n:02d}.png") > 0
                assert (d / "see3d" / f"warp_{n:02d}.png").exists() and (d / "see3d" / f"mask_{n:02d}.png").exists()
                truth = ep.render(K, np.array(meta.poses[n]), t_ns)
                sel = mask & (truth.depth_m > 0)
                mse = np.mean((rgb[sel].astype(float) - truth.rgb[sel].astype(float)) ** 2)
                psnrs.append(10 * np.log10(255**2 / mse))
                depth_err.append(np.median(np.abs(depth[sel] - truth.depth_m[sel])))
            assert (d / "see3d" / "ref.png").exists()
    assert min(psnrs) >= 28.0, psnrs
    assert max(depth_err) < 0.005, depth_err
    assert "augment" in DatasetManifest.load(work / "dataset.json").stages
    # a rerun does nothing; another angle redoes everything
    again = run_augment(cfg, work)
    assert again.written == 0 and again.skipped_done == len(kfs)
    other = run_augment(cfg.model_copy(update={"max_angle_deg": 10.0, "layout": "default"}), work)
    assert other.written == len(kfs)


def test_bad_input(dataset, tmp_path, capsys):
    ds, _ = dataset
    import shutil

    work = tmp_path / "ds"
    shutil.copytree(ds, work)
    far = Workspace.from_bounds((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))  # nothing of the scene is in it
    with pytest.raises(AugmentError, match=r"episode synth_0003 keyframe \d+: .*empty"):
        run_augment(AugmentConfig(trajectories=1, frames=2, workspace=far), work)
    report = run_augment(AugmentConfig(trajectories=1, frames=2, workspace=far, on_error="skip"), work)
    assert report.written == 0 and len(report.failures) == report.keyframes > 0
    with pytest.raises(ValueError, match="max_angle_deg"):
        AugmentConfig(max_angle_deg=95)
    with pytest.raises(ValueError, match="unknown generator 'see4d'"):
        AugmentConfig(generator="see4d")
    code = main(["augment", str(work), "--max-angle", "0"])
    assert code == 1 and "max_angle_deg" in capsys.readouterr().err
    for kf in (work / "episodes").glob("*/keyframes.json"):
        kf.unlink()
    with pytest.raises(AugmentError, match="run `dynarend keyframe"):
        run_augment(AugmentConfig(), work)
