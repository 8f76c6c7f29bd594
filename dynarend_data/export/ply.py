"""``dynarend export DATASET --to ply``: the fused cloud of every keyframe as a PLY file, written by open3d.

Layout: ``OUT/<episode>/<keyframe:06d>.ply`` (binary little-endian, ``double`` x/y/z, ``uchar`` red/green/blue, in the
robot base frame, metres), readable by open3d, MeshLab, CloudCompare and Blender. The cloud is the augment stage's
(``augment/<episode>/<keyframe>/cloud.ply``: cropped, flying pixels dropped, voxelised) when augment has run, else
fused from the keyframe's RGB-D views with the same defaults. Each episode's folder is written whole under a temporary
name and swapped in; an existing one is replaced only with ``overwrite``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import ExportError
from dynarend_data.export.common import ExportReport, checked_readers, keyframe_cloud
from dynarend_data.geometry.pointcloud import PointCloud, Workspace
from dynarend_data.io import apply_umask, locked_output
from dynarend_data.progress import track


def write_ply_open3d(cloud: PointCloud, path: Path) -> Path:
    """Write ``cloud`` as a binary PLY with open3d, atomically (temporary ``.ply`` beside it, then rename)."""
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(cloud.points.astype(np.float64))
    pcd.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255.0)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".ply", dir=path.parent)
    os.close(fd)
    apply_umask(Path(tmp))  # mkstemp's 0600 would survive the rename
    try:
        if not o3d.io.write_point_cloud(Path(tmp), pcd, write_ascii=False, compressed=False):
            raise ExportError(f"{path}: open3d could not write the PLY file")
        n, written = len(cloud.points), os.path.getsize(tmp)
        if written < n * 15:  # each vertex holds at least 3 float32 and 3 uint8: a full disk leaves less (or 0 bytes)
            st = os.statvfs(path.parent)
            if st.f_bavail * st.f_frsize < n * 15:  # open3d says nothing of why: the free space does
                raise ExportError(f"{path}: no space left on device: {n * 15} bytes needed, "
                                  f"{st.f_bavail * st.f_frsize} free")
            raise ExportError(f"{path}: open3d wrote {written} bytes for {n} points, expected at least {n * 15}")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


@locked_output("out", "dynarend export", inputs=("dataset",))
def export_ply(dataset: Path, out: Path, *, episode: str | None = None, workspace: Workspace | None = None,
               voxel_size: float | None = 0.005, overwrite: bool = False) -> ExportReport:
    """Write the fused cloud of every keyframe of every episode (or ``episode``) under ``out``.

    Each episode's folder ``out/<episode>/`` is written beside its final name and swapped in when all its PLYs are
    written (``io.atomic_output``), so a failure (a full disk, an empty cloud) leaves no partial folder and an old
    export whole. An existing ``out/<episode>`` is refused without ``overwrite``, as the other exporters do.
    """
    out = Path(out)
    report = ExportReport(out=out)
    # every input checked before the first file is written
    readers = list(checked_readers(dataset, episode))
    for reader, _ in readers:
        if (out / reader.id).exists() and not overwrite:
            raise ExportError(f"{out / reader.id} exists: pass --overwrite or choose another --out")
    created = not out.exists()
    try:
        _write_episodes(dataset, out, readers, workspace, voxel_size, report)
    except BaseException:
        if created and out.is_dir() and not any(out.iterdir()):  # made by this run and left empty
            out.rmdir()
        raise
    return report


def _write_episodes(dataset: Path, out: Path, readers: list[Any], workspace: Workspace | None,
                    voxel_size: float | None, report: ExportReport) -> None:
    from dynarend_data.io import atomic_output

    for reader, keyframes in readers:
        final = out / reader.id
        with atomic_output(final, overwrite=True, is_dir=True) as tmp:
            for k in track(list(keyframes), f"exporting PLY ({reader.id})"):
                cloud = keyframe_cloud(dataset, reader, k, workspace=workspace, voxel_size=voxel_size)
                if len(cloud.points) == 0:
                    raise ExportError(f"episode {reader.id} keyframe {k}: the fused cloud is empty (nothing inside "
                                      f"the workspace {workspace or Workspace()})")
                write_ply_open3d(cloud, tmp / f"{k:06d}.ply")
                report.points += len(cloud.points)
        report.files += [final / f"{k:06d}.ply" for k in keyframes]
        report.episodes.append(reader.id)
