"""``dynarend export DATASET --to colmap``: an episode's keyframes as a COLMAP model (cameras, posed images, points).

Layout, per episode (COLMAP's own, which nerfstudio's ``ns-process-data``/``colmap`` dataparser and gsplat read)::

    OUT/<episode>/images/<camera>/<keyframe:06d>.png   the RGB of every camera at every keyframe (as recorded)
    OUT/<episode>/sparse/0/{cameras,images,points3D}.bin   the model, binary
    OUT/<episode>/sparse_text/0/{cameras,images,points3D}.txt   the same model as text (for people and diffs)

One COLMAP camera per physical camera (a wrist camera is one camera with a different pose per image), with its
distortion (``OPENCV`` / ``FULL_OPENCV`` / ``OPENCV_FISHEYE``), because the images are the recorded, distorted ones.
The world frame is the robot base; poses come from the calibration (``T_base_cam``, per frame for moving cameras).
Points are the union of the keyframes' fused clouds, voxel-downsampled again so overlapping keyframes do not stack
up; they have no tracks (they come from depth, not from feature matching). Written with pycolmap through
:mod:`dynarend_data.colmap_io`, the same code ingest reads COLMAP calibrations with. Each episode is built under a
temporary name and renamed when complete.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.colmap_io import ColmapImage, ColmapPoints, write_model
from dynarend_data.errors import ColmapError, ExportError
from dynarend_data.export.common import ExportReport, checked_readers, keyframe_cloud
from dynarend_data.geometry.pointcloud import PointCloud, Workspace, voxel_downsample
from dynarend_data.io import locked_output
from dynarend_data.progress import track


@locked_output("out", "dynarend export", inputs=("dataset",))
def export_colmap(dataset: Path, out: Path, *, episode: str | None = None, workspace: Workspace | None = None,
                  voxel_size: float = 0.005, overwrite: bool = False) -> ExportReport:
    """Write one COLMAP model per episode (or only ``episode``) under ``out``."""
    report = ExportReport(out=Path(out))
    episodes = checked_readers(dataset, episode)  # every input checked before the first file is written
    for reader, _ in episodes:
        if (Path(out) / reader.id).exists() and not overwrite:
            raise ExportError(f"{Path(out) / reader.id} exists: pass --overwrite or choose another --out")
    created = not Path(out).exists()
    try:
        _write_models(dataset, Path(out), episodes, workspace, voxel_size, report)
    except OSError as err:  # pycolmap and cv2 raise without the file: the model folder being written is it
        raise ExportError(f"{Path(out)}: writing the COLMAP model failed: {err}") from err
    except ColmapError as err:  # colmap_io's errors become this stage's, once, here
        raise ExportError(str(err)) from err
    finally:
        if created and Path(out).is_dir() and not report.episodes and not any(Path(out).iterdir()):
            Path(out).rmdir()  # made by this run and left empty
    return report


def _write_models(dataset: Path, out: Path, episodes: Any, workspace: Workspace | None, voxel_size: float,
                  report: ExportReport) -> None:
    import cv2

    from dynarend_data.io import atomic_output

    for reader, keyframes in track(episodes, "exporting COLMAP"):
        final = out / reader.id
        cameras = {i + 1: reader.intrinsics(c) for i, c in enumerate(reader.cameras)}
        cam_ids = {c: i + 1 for i, c in enumerate(reader.cameras)}
        with atomic_output(final, overwrite=True, is_dir=True) as tmp:
            images: list[ColmapImage] = []
            clouds: list[PointCloud] = []
            for k in keyframes:
                for cam in reader.cameras:
                    name = f"{cam}/{k:06d}.png"
                    path = tmp / "images" / name
                    path.parent.mkdir(parents=True, exist_ok=True)
                    if not cv2.imwrite(str(path), np.ascontiguousarray(reader.rgb(cam, k)[..., ::-1])):
                        raise ExportError(f"{path}: writing the image failed")
                    images.append(ColmapImage(image_id=len(images) + 1, name=name, camera_id=cam_ids[cam],
                                              T_world_cam=reader.T_base_cam(cam, k)))
                clouds.append(keyframe_cloud(dataset, reader, k, workspace=workspace, voxel_size=voxel_size))
            merged = PointCloud(np.concatenate([c.points for c in clouds]), np.concatenate([c.colors for c in clouds]))
            if len(clouds) > 1 and len(merged.points):
                merged = voxel_downsample(merged, voxel_size)
            points = ColmapPoints(xyz=merged.points.astype(np.float64), rgb=merged.colors)
            write_model(tmp / "sparse" / "0", cameras, images, points)
            write_model(tmp / "sparse_text" / "0", cameras, images, points, text=True)
        report.episodes.append(reader.id)
        report.images += len(images)
        report.points += len(points)
        report.files += [final / "sparse" / "0", final / "sparse_text" / "0", final / "images"]
