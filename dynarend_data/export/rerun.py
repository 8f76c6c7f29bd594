"""``dynarend export DATASET --to rerun --out FILE.rrd``: a recording for the rerun viewer (``rerun FILE.rrd``).

Entities, per episode ``E`` (world = robot base, metres; cameras OpenCV: x right, y down, z forward)::

    E/world/cameras/<cam>          Transform3D T_base_cam (per frame for moving cameras) + Pinhole (K, size)
    E/world/cameras/<cam>/rgb      Image (JPEG-compressed unless ``jpeg_quality=None``)
    E/world/cameras/<cam>/depth    DepthImage (uint16 units, ``meter`` = 1 / depth_scale)
    E/world/cloud                  Points3D, the fused cloud of each keyframe (at the keyframe's time)
    E/world/ee                     Transform3D of the end effector per frame; E/world/ee_path the whole path
    E/keyframes                    TextLog at each keyframe;  E/gripper_open  Scalars per frame

Timelines: ``frame`` (index) and ``time`` (seconds since the episode's first frame). ``every`` keeps every n-th frame
for images (keyframes are always kept). Requires the extra ``dynarend-data[rerun]`` (``rerun-sdk``). The file is
written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import ExportError, OwnershipError
from dynarend_data.export.common import ExportReport, checked_readers, keyframe_cloud
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.io import apply_umask, locked_output
from dynarend_data.progress import track


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError as err:
        raise ExportError("export --to rerun needs rerun-sdk: pip install 'dynarend-data[rerun]'") from err
    return rr


def _log_episode(rr: Any, rec: Any, dataset: Path, reader: Any, keyframes: list[int], *, every: int,
                 jpeg_quality: int | None, workspace: Workspace | None, report: ExportReport) -> None:
    E = reader.id
    state = reader.state()
    t_ns = state["t_ns"]
    kf_set = set(keyframes)
    ee = state["ee_pose"]
    ok = np.isfinite(ee).all(axis=1)
    if ok.any():
        rec.log(f"{E}/world/ee_path", rr.LineStrips3D([ee[ok, :3]]), static=True)
    for name, c in reader.manifest.cameras.items():
        K = np.asarray(c.calibration.K, dtype=np.float64)
        rec.log(f"{E}/world/cameras/{name}", rr.Pinhole(image_from_camera=K, width=c.calibration.width,
                                                          height=c.calibration.height), static=True)
        if c.T_base_cam is not None:
            T = np.asarray(c.T_base_cam, dtype=np.float64)
            rec.log(f"{E}/world/cameras/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                    static=True)
    for i in range(reader.frame_count):
        keep_images = i % every == 0 or i in kf_set
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(t_ns[i] - t_ns[0]) / 1e9)
        if ok[i]:
            q = ee[i, 3:7]
            rec.log(f"{E}/world/ee", rr.Transform3D(translation=ee[i, :3], quaternion=rr.Quaternion(xyzw=q)))
        g = int(state["gripper_open"][i])
        if g in (0, 1):
            rec.log(f"{E}/gripper_open", rr.Scalars(float(g)))
        for name, c in reader.manifest.cameras.items():
            if c.poses_key is not None:
                T = reader.T_base_cam(name, i)
                rec.log(f"{E}/world/cameras/{name}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            if not keep_images:
                continue
            img = rr.Image(reader.rgb(name, i))
            rec.log(f"{E}/world/cameras/{name}/rgb", img.compress(jpeg_quality) if jpeg_quality else img)
            if c.depth_key is not None:
                rec.log(f"{E}/world/cameras/{name}/depth",
                        rr.DepthImage(reader.depth_units(name, i), meter=1.0 / c.depth_scale))
            report.images += 1
        if i in kf_set:
            rec.log(f"{E}/keyframes", rr.TextLog(f"keyframe at frame {i}", level="INFO"))
            cloud = keyframe_cloud(dataset, reader, i, workspace=workspace)
            rec.log(f"{E}/world/cloud", rr.Points3D(cloud.points, colors=cloud.colors, radii=0.002))
            report.points += len(cloud.points)
    report.episodes.append(E)


@locked_output("out", "dynarend export", inputs=("dataset",))
def export_rerun(dataset: Path, out: Path, *, episode: str | None = None, every: int = 1,
                 jpeg_quality: int | None = 90, workspace: Workspace | None = None,
                 overwrite: bool = False) -> ExportReport:
    """Write every episode (or ``episode``) of ``dataset`` into one ``.rrd`` file."""
    rr = _rerun()
    out = Path(out)
    if every < 1:
        raise ExportError(f"export --to rerun: --every must be >= 1, found {every}")
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists: pass --overwrite or choose another --out")
    if out.exists():
        _check_rrd(out)
    eps = checked_readers(dataset, episode, keyframes=False)  # every input checked before the file is started
    report = ExportReport(out=out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".rrd", dir=out.parent)
    os.close(fd)
    apply_umask(Path(tmp))  # mkstemp's 0600 would survive the rename
    try:
        rec = rr.RecordingStream("dynarend-data", recording_id=f"dynarend:{Path(dataset).resolve().name}")
        rec.save(tmp)
        for reader, keyframes in track(eps, "exporting rerun"):
            _log_episode(rr, rec, Path(dataset), reader, keyframes, every=every, jpeg_quality=jpeg_quality,
                         workspace=workspace, report=report)
        rec.flush()
        rec.disconnect()
        del rec
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    report.files.append(out)
    return report


def _check_rrd(out: Path) -> None:
    """``--overwrite`` replaces an ``.rrd`` file only: not a folder, not any other file (a user's notes.txt)."""
    if out.is_dir():
        raise OwnershipError(f"{out}: is a folder; export --to rerun writes one .rrd file: choose another --out")
    try:
        with open(out, "rb") as f:
            head = f.read(4)
    except OSError as err:
        raise ExportError(f"{out}: cannot read the file --overwrite would replace ({err})") from err
    if not head.startswith(b"RRF"):
        raise OwnershipError(f"{out}: not a rerun recording (it starts with {head!r}, an .rrd starts with b'RRF'); "
                             f"dynarend will not replace it: choose another --out or remove it yourself")


def rrd_entities(path: Path) -> dict[str, list[str]]:
    """Entity path -> component names of an ``.rrd`` file, read with rerun's own reader (``rerun.chunk``)."""
    _rerun()
    try:
        from rerun.chunk import RrdReader
    except ImportError as err:  # pragma: no cover - older rerun-sdk
        raise ExportError(f"{path}: this rerun-sdk has no RrdReader (rerun.chunk); upgrade rerun-sdk") from err
    out: dict[str, list[str]] = {}
    for col in RrdReader(Path(path)).store().schema().component_columns():
        out.setdefault(str(col.entity_path), []).append(str(col.component))
    return out
