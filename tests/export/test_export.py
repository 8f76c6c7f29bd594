"""dynarend export: each format round-trips through the library that reads it (open3d, pycolmap, rerun)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.colmap_io import intrinsics_to_colmap, read_model
from dynarend_data.dataset.episodes import EpisodeReader, list_episodes
from dynarend_data.formats import KeyframesManifest
from dynarend_data.geometry.pointcloud import PointCloud
from dynarend_data.io import OWNER_MARKER


@pytest.fixture(scope="module")
def episode(augmented_dataset: Path) -> tuple[EpisodeReader, list[int]]:
    ep = list_episodes(augmented_dataset)[0]
    return EpisodeReader(ep), KeyframesManifest.load(ep / KeyframesManifest.FILENAME).keyframes


def test_ply_roundtrip_open3d(augmented_dataset: Path, episode, tmp_path: Path, capsys) -> None:
    import open3d as o3d

    reader, keyframes = episode
    assert main(["export", str(augmented_dataset), "--to", "ply", "--out", str(tmp_path / "ply")]) == 0
    assert f"{len(keyframes)} file(s)" in capsys.readouterr().out
    for k in keyframes:
        path = tmp_path / "ply" / reader.id / f"{k:06d}.ply"
        assert path.read_bytes()[:200].find(b"format binary_little_endian") > 0  # what MeshLab reads
        pcd = o3d.io.read_point_cloud(str(path))
        ref = PointCloud.load_ply(augmented_dataset / "augment" / reader.id / f"{k:06d}" / "cloud.ply")
        assert len(pcd.points) == len(ref.points) > 100
        assert np.abs(np.asarray(pcd.points) - ref.points).max() < 1e-6
        assert np.array_equal(np.round(np.asarray(pcd.colors) * 255).astype(np.uint8), ref.colors)
    assert [p.name for p in (tmp_path / "ply" / reader.id).glob(".*")] == [OWNER_MARKER]  # no temporaries


def test_ply_without_augment_fuses_the_keyframes(augmented_dataset: Path, episode, tmp_path: Path) -> None:
    from dynarend_data.export.ply import export_ply
    from dynarend_data.geometry.pointcloud import fuse_episode_frame

    reader, keyframes = episode
    ds = tmp_path / "ds"
    shutil.copytree(augmented_dataset, ds, ignore=shutil.ignore_patterns("augment"))
    report = export_ply(ds, tmp_path / "ply")
    fused = fuse_episode_frame(reader, keyframes[0], voxel_size=0.005)
    assert report.points > 0
    assert PointCloud.load_ply(report.files[0]).points.shape == fused.points.shape


def test_colmap_roundtrip_pycolmap(augmented_dataset: Path, episode, tmp_path: Path) -> None:
    import pycolmap

    reader, keyframes = episode
    out = tmp_path / "colmap"
    assert main(["export", str(augmented_dataset), "--to", "colmap", "--out", str(out)]) == 0
    root = out / reader.id
    for sub in ("sparse/0", "sparse_text/0"):
        rec = pycolmap.Reconstruction(str(root / sub))
        assert rec.num_cameras() == 3
        assert rec.num_images() == len(keyframes) * 3
        assert rec.num_points3D() > 1000
        names = {c: i + 1 for i, c in enumerate(reader.cameras)}
        for image in rec.images.values():
            cam, k = image.name.split("/")[0], int(Path(image.name).stem)
            assert (root / "images" / image.name).is_file()
            assert image.camera_id == names[cam]
            T_cam_base = image.cam_from_world().matrix()  # (3, 4)
            T_base_cam = reader.T_base_cam(cam, k)
            assert np.abs(T_cam_base[:, :3] @ T_base_cam[:3, :3] - np.eye(3)).max() < 1e-6
            assert np.abs(T_cam_base[:, :3] @ T_base_cam[:3, 3] + T_cam_base[:, 3]).max() < 1e-6
        for cam, cid in names.items():
            model, params = intrinsics_to_colmap(reader.intrinsics(cam))
            assert rec.cameras[cid].model.name == model
            assert np.allclose(rec.cameras[cid].params, params, atol=1e-9)
    # conventions end to end: project the exported points with pycolmap into the front camera at the first keyframe
    # and compare their depth with the recorded depth at those pixels (pixel origin and pose direction both matter)
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    image = next(im for im in rec.images.values() if im.name == f"front/{keyframes[0]:06d}.png")
    cam = rec.cameras[image.camera_id]
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    pc = (image.cam_from_world().matrix() @ np.c_[xyz, np.ones(len(xyz))].T).T
    front = pc[:, 2] > 0.1
    uv = np.asarray(cam.img_from_cam(pc[front])) - 0.5  # COLMAP pixel centres at +0.5
    depth = reader.depth_m("front", keyframes[0])
    u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    err = depth[v[inside], u[inside]] - pc[front][inside, 2]
    visible = np.abs(err) < 0.05  # points in front of the surface the camera sees (others are occluded)
    assert visible.mean() > 0.5
    assert np.median(np.abs(err[visible])) < 0.01
    # our own reader (the one ingest uses for COLMAP calibrations) reads the same model
    model = read_model(root / "sparse_text" / "0")
    assert len(model.images) == len(keyframes) * 3 and len(model.points) == rec.num_points3D()
    # existing output: refused without --overwrite, nothing changed
    assert main(["export", str(augmented_dataset), "--to", "colmap", "--out", str(out)]) == 1
    assert main(["export", str(augmented_dataset), "--to", "colmap", "--out", str(out), "--overwrite"]) == 0


def test_rerun_roundtrip(augmented_dataset: Path, episode, tmp_path: Path) -> None:
    from rerun.chunk import RrdReader

    from dynarend_data.export.rerun import rrd_entities

    reader, keyframes = episode
    rrd = tmp_path / "x.rrd"
    assert main(["export", str(augmented_dataset), "--to", "rerun", "--out", str(rrd), "--every", "2"]) == 0
    ents = rrd_entities(rrd)
    E = f"/{reader.id}"
    for cam in reader.cameras:
        assert {"Pinhole:image_from_camera", "Transform3D:translation"} <= set(ents[f"{E}/world/cameras/{cam}"])
        assert "EncodedImage:blob" in ents[f"{E}/world/cameras/{cam}/rgb"]
        assert "DepthImage:buffer" in ents[f"{E}/world/cameras/{cam}/depth"]
    assert "Points3D:positions" in ents[f"{E}/world/cloud"]
    assert "LineStrips3D:strips" in ents[f"{E}/world/ee_path"]
    assert "TextLog:text" in ents[f"{E}/keyframes"]
    # the fused clouds come back point for point, at the keyframes' frame indices
    n_points, frames = 0, []
    for chunk in RrdReader(rrd).stream():
        if str(chunk.entity_path) == f"{E}/world/cloud":
            batch = chunk.to_record_batch()
            n_points += sum(len(p) for p in batch.column("Points3D:positions").to_pylist())
            frames += batch.column("frame").to_pylist()
    expected = sum(len(PointCloud.load_ply(augmented_dataset / "augment" / reader.id / f"{k:06d}" / "cloud.ply")
                       .points) for k in keyframes)
    assert n_points == expected
    assert sorted(frames) == keyframes


def test_export_bad_input(augmented_dataset: Path, tmp_path: Path, capsys) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(augmented_dataset, ds)
    for ep in list_episodes(ds):
        (ep / KeyframesManifest.FILENAME).unlink()
    assert main(["export", str(ds), "--to", "ply", "--out", str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err
    assert "keyframes.json: missing" in err and "dynarend keyframe" in err and "Traceback" not in err
    assert main(["export", str(tmp_path), "--to", "colmap", "--out", str(tmp_path / "c")]) == 1
    assert "expected a dataset folder" in capsys.readouterr().err
    assert main(["export", str(augmented_dataset), "--to", "ply", "--out", str(tmp_path / "p"),
                 "--voxel-size", "-1"]) == 1
    assert "--voxel-size" in capsys.readouterr().err
    rrd = tmp_path / "x.rrd"
    rrd.write_bytes(b"keep me")
    assert main(["export", str(augmented_dataset), "--to", "rerun", "--out", str(rrd)]) == 1
    assert "exists" in capsys.readouterr().err and rrd.read_bytes() == b"keep me"
    assert main(["export", str(augmented_dataset), "--to", "rerun", "--out", str(tmp_path / "y.rrd"),
                 "--episode", "nope"]) == 1
    assert "no episode 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "y.rrd").exists() and not list(tmp_path.glob(".*.rrd"))
