"""The augment stage: for every keyframe, the fused cloud and T perturbed-pose trajectories of F warped views.

``run_augment(cfg, dataset)`` writes, per episode and keyframe (layout in ``docs/augment_layout.md``)::

    augment/<episode>/<keyframe:06d>/cloud.ply
    augment/<episode>/<keyframe:06d>/<trajectory:02d>/warp/{rgb,depth,mask}/NN.png, [see3d/], poses.json (last)

Every trajectory is written into a temporary folder and renamed when complete, with ``poses.json`` (which records
the warp config hash) written last; a rerun skips trajectories whose ``poses.json`` has the same config hash, so an
interrupted run resumes. The rendered views use the base camera's intrinsics without distortion, resized (short
edge) and centre-cropped to ``resolution`` x ``resolution``, as the paper's real-data pre-processing does.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import shutil
import tempfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from dynarend_data import __version__
from dynarend_data.errors import AugmentError, DynarendError
from dynarend_data.formats import AugmentTrajectory, CameraCalibration, DatasetManifest, KeyframesManifest, StageRecord
from dynarend_data.formats.base import Frozen, config_hash
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.progress import track

GENERATORS = ("none",)


class AugmentConfig(Frozen):
    """Options of ``dynarend augment`` (frozen; validated at construction; touches no disk)."""

    trajectories: int = Field(4, ge=1, le=1000, description="trajectories T per keyframe (paper: 4)")
    frames: int = Field(25, ge=2, le=1000, description="poses F per trajectory (paper: 25)")
    max_angle_deg: float = Field(30.0, gt=0.0, lt=90.0, description="largest azimuth/elevation offset (paper: 30)")
    base_camera: str = Field(
        "random", description="input camera each trajectory starts at, or 'random' (among the fixed cameras)"
    )
    center: Literal["workspace", "cloud"] = Field("cloud", description="orbit centre")
    resolution: int = Field(256, ge=16, le=4096, description="rendered views are resolution x resolution")
    splat_radius: float | Literal["auto"] = Field("auto", description="world-space splat radius (m) or 'auto'")
    max_splat_px: float = Field(4.0, gt=0, le=16, description="largest splat radius in pixels")
    workspace: Workspace = Field(default_factory=Workspace)
    voxel_size: float | None = Field(0.005, gt=0, description="voxel size of the fused cloud (m); None = off")
    drop_flying: bool = Field(True, description="drop depth-edge flying pixels before fusion (GEN3C's test)")
    outlier_removal: tuple[int, float] | None = Field(None, description="(neighbours, std ratio) or None")
    layout: Literal["default", "see3d"] = Field("default", description="see3d also writes See3D's input layout")
    generator: str = Field("none", description="novel-view generator that completes the warped views")
    seed: int = 0
    on_error: Literal["raise", "skip"] = Field("raise", description="skip: record a failing keyframe and go on")
    device: str = Field("cpu", description="torch device of the splat renderer")

    @field_validator("generator")
    @classmethod
    def _known_generator(cls, v: str) -> str:
        if v not in GENERATORS:
            raise ValueError(f"unknown generator {v!r}; available: {', '.join(GENERATORS)}")
        return v

    def warp_hash(self) -> str:
        """Hash of everything that changes the warped views (not on_error/device)."""
        return config_hash(self.model_dump(mode="json", exclude={"on_error", "device"}))


@dataclass
class AugmentReport:
    """What ``run_augment`` did."""

    dataset: Path
    written: int = 0
    skipped_done: int = 0
    keyframes: int = 0
    failures: list[str] = field(default_factory=list)
    mask_coverage: list[float] = field(default_factory=list)

    def summary(self) -> str:
        """One line for people."""
        cov = f", mask coverage median {np.median(self.mask_coverage):.2f}" if self.mask_coverage else ""
        return (f"{self.keyframes} keyframes: {self.written} trajectories written, {self.skipped_done} already done"
                f", {len(self.failures)} keyframes failed{cov}")


def trajectory_dir(dataset: Path, episode: str, keyframe: int, trajectory: int) -> Path:
    """``DATASET/augment/<episode>/<keyframe:06d>/<trajectory:02d>``."""
    return Path(dataset) / "augment" / episode / f"{keyframe:06d}" / f"{trajectory:02d}"


def _rng(seed: int, episode: str, keyframe: int, trajectory: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(episode.encode()), keyframe, trajectory])


def _save_png(path: Path, image: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    arr = image[..., ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), np.ascontiguousarray(arr)):
        raise AugmentError(f"{path}: writing the PNG failed")


def _render_intrinsics(reader: Any, cam: str, resolution: int) -> Any:
    K = reader.intrinsics(cam)
    K = K.without_distortion() if K.is_distorted else K
    return K.resize_short_edge_center_crop(resolution)


def run_augment(
    cfg: AugmentConfig, dataset: Path, *, overwrite: bool = False, log: Callable[[str], None] | None = None
) -> AugmentReport:
    """Fuse, orbit and warp every keyframe of every episode of ``dataset``."""
    from dynarend_data.ingest.store import EpisodeReader, list_episodes

    dataset = Path(dataset)
    manifest = DatasetManifest.load(dataset / DatasetManifest.FILENAME)
    episodes = list_episodes(dataset)
    if not episodes:
        raise AugmentError(f"{dataset}: no episodes (run dynarend ingest first)")
    report = AugmentReport(dataset=dataset)
    if overwrite and (dataset / "augment").exists():
        shutil.rmtree(dataset / "augment")
    work = []
    for ep_dir in episodes:
        kf_path = ep_dir / KeyframesManifest.FILENAME
        if not kf_path.exists():
            raise AugmentError(f"{kf_path}: missing: run `dynarend keyframe {dataset}` before augment")
        work += [(ep_dir, k) for k in KeyframesManifest.load(kf_path).keyframes]
    whash = cfg.warp_hash()
    readers: dict[Path, Any] = {}
    for ep_dir, k in track(work, "augmenting keyframes"):
        reader = readers.setdefault(ep_dir, EpisodeReader(ep_dir))
        report.keyframes += 1
        try:
            _augment_keyframe(cfg, dataset, reader, k, whash, report)
        except AugmentError as err:
            msg = f"episode {reader.id} keyframe {k}: {err}"
            if cfg.on_error == "raise":
                raise AugmentError(msg) from err
            report.failures.append(msg)
            if log:
                log(f"skipped: {msg}")
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    inputs = hashlib.sha256(
        "".join((ep / KeyframesManifest.FILENAME).read_text() for ep in episodes).encode()
    ).hexdigest()
    stages = {**manifest.stages, "augment": StageRecord(config_hash=config_hash(cfg), input_hash=inputs,
                                                         finished_at=now, version=__version__)}
    manifest.model_copy(update={"stages": stages}).save(dataset / DatasetManifest.FILENAME)
    return report


def _augment_keyframe(
    cfg: AugmentConfig, dataset: Path, reader: Any, k: int, whash: str, report: AugmentReport
) -> None:
    from dynarend_data.geometry.orbit import choose_base_camera, orbit_center, perturbed_trajectory
    from dynarend_data.geometry.pointcloud import PointCloud, fuse_episode_frame
    from dynarend_data.geometry.splat import render_points

    kf_dir = trajectory_dir(dataset, reader.id, k, 0).parent
    todo = []
    for t in range(cfg.trajectories):
        poses_json = trajectory_dir(dataset, reader.id, k, t) / AugmentTrajectory.FILENAME
        if poses_json.exists():
            try:
                done = AugmentTrajectory.load(poses_json).config_hash == whash
            except DynarendError:
                done = False
            if done:
                report.skipped_done += 1
                continue
        todo.append(t)
    if not todo:
        return
    cloud_path = kf_dir / "cloud.ply"
    cloud: PointCloud = fuse_episode_frame(
        reader, k, workspace=cfg.workspace, voxel_size=cfg.voxel_size, drop_flying=cfg.drop_flying,
        outlier_removal=cfg.outlier_removal,
    )
    cloud.save_ply(cloud_path)
    # Trajectories start at fixed cameras when there are any: a wrist camera sees the scene from centimetres, where
    # a voxelised cloud is sparse (and its pose changes every frame); it can still be named with --base-camera.
    cams = reader.manifest.cameras
    with_depth = [c for c in reader.cameras if cams[c].depth_key is not None] or list(reader.cameras)
    fixed = [c for c in with_depth if cams[c].T_base_cam is not None]
    cameras = with_depth if cfg.base_camera != "random" or not fixed else fixed
    lo, hi = cfg.workspace.lower, cfg.workspace.upper
    center = orbit_center(cfg.center, points=cloud.points, bounds=np.stack([lo, hi]))
    for t in todo:
        rng = _rng(cfg.seed, reader.id, k, t)
        base = choose_base_camera(cameras, rng, cfg.base_camera)
        K_r, crop = _render_intrinsics(reader, base, cfg.resolution)
        traj = perturbed_trajectory(reader.T_base_cam(base, k), center, rng=rng, max_angle_deg=cfg.max_angle_deg,
                                    frames=cfg.frames)
        res = render_points(cloud.points, cloud.colors, K_r, traj.poses, splat_radius=cfg.splat_radius,
                            device=cfg.device, max_radius_px=cfg.max_splat_px)
        if not np.isfinite(res.depth).all():  # pragma: no cover - the renderer guarantees it
            raise AugmentError("the renderer produced non-finite depth")
        final = trajectory_dir(dataset, reader.id, k, t)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent))
        try:
            _write_trajectory(tmp, res, cfg, reader, base, k, crop)
            AugmentTrajectory(
                episode=reader.id, keyframe=k, trajectory=t, seed=cfg.seed, base_camera=base,
                orbit_center=tuple(float(c) for c in center), radius_m=traj.radius_m,
                offset_azimuth_deg=traj.offset_azimuth_deg, offset_elevation_deg=traj.offset_elevation_deg,
                calibration=CameraCalibration(width=K_r.width, height=K_r.height, K=K_r.K.tolist()),
                poses=[p.tolist() for p in traj.poses], config_hash=whash,
            ).save(tmp / AugmentTrajectory.FILENAME)
            if final.exists():
                shutil.rmtree(final)
            tmp.rename(final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        report.written += 1
        report.mask_coverage.append(float(res.mask.mean()))


def _write_trajectory(out: Path, res: Any, cfg: AugmentConfig, reader: Any, base: str, k: int, crop: Any) -> None:
    from dynarend_data.ingest.decode import metres_to_uint16

    for n in range(res.rgb.shape[0]):
        _save_png(out / "warp" / "rgb" / f"{n:02d}.png", res.rgb[n])
        _save_png(out / "warp" / "depth" / f"{n:02d}.png", metres_to_uint16(res.depth[n]))
        _save_png(out / "warp" / "mask" / f"{n:02d}.png", (res.mask[n] * 255).astype(np.uint8))
    if cfg.layout == "see3d":
        # See3D's inference reads a reference view plus warp_NN.png with same-named mask_NN.png (white = valid)
        ref = reader.rgb(base, k)
        K = reader.intrinsics(base)
        if K.is_distorted:
            ref, _ = K.undistort_image(ref)
        _save_png(out / "see3d" / "ref.png", crop.apply(ref, "area"))
        for n in range(res.rgb.shape[0]):
            _save_png(out / "see3d" / f"warp_{n:02d}.png", res.rgb[n])
            _save_png(out / "see3d" / f"mask_{n:02d}.png", (res.mask[n] * 255).astype(np.uint8))
