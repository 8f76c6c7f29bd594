"""The augment stage: for every keyframe, the fused cloud and T perturbed-pose trajectories of F warped views.

``run_augment(cfg, dataset)`` writes, per episode and keyframe (layout in ``docs/augment_layout.md``)::

    augment/<episode>/<keyframe:06d>/cloud.ply
    augment/<episode>/<keyframe:06d>/<trajectory:02d>/warp/{rgb,depth,mask}/NN.png, [see3d/], poses.json (last)

Every trajectory is written into a temporary folder and renamed when complete, with ``poses.json`` (which records
the warp config hash) written last; a rerun skips trajectories whose ``poses.json`` has the same config hash, so an
interrupted run resumes. The rendered views use the base camera's intrinsics without distortion, resized (short
edge) and centre-cropped to ``resolution`` x ``resolution``, as the paper's real-data pre-processing does.

Then the plugins (``docs/plugins.md``) complete every trajectory: a novel-view generator writes
``generated/<generator>/rgb/NN.png``, a depth estimator ``depth/<estimator>/NN.png`` (+ ``confidence/NN.png``), and
a feature teacher ``augment/<episode>/<keyframe:06d>/features/<teacher>_<camera>.npy`` for the real views at the
keyframe. Each output is cached by content: its key hashes the plugin's name, arguments and origin with the bytes of
its inputs (the warped views, the reference image, the generated views), is recorded in ``poses.json`` ``outputs``
(``features/<teacher>.json`` for features), and a rerun whose key matches skips the work.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import re
import shutil
import tempfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator

from dynarend_data import __version__
from dynarend_data.dataset.hashes import augment_input_hash
from dynarend_data.dataset.layout import CLOUD_FILE, augment_dir, trajectory_dir
from dynarend_data.errors import AugmentError, DynarendError, GeometryError
from dynarend_data.formats import AugmentTrajectory, CameraCalibration, DatasetManifest, KeyframesManifest, StageRecord
from dynarend_data.formats.augment import GeneratedOutput
from dynarend_data.formats.base import Frozen, config_hash
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.geometry.workspace import WorkspaceSetting, describe_setting, parse_workspace
from dynarend_data.io import atomic_write_text, locked_output
from dynarend_data.progress import track

#: Median mask coverage of the warped views below which augment and ``validate`` warn, and below which validate fails.
COVERAGE_WARN = 0.3
COVERAGE_FAIL = 0.1

_PLUGIN_FIELDS = {"generator", "generator_args", "depth", "depth_args", "teacher", "teacher_args"}
_FOLDER_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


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
    splat_method: Literal["footprint", "pullpush"] = Field(
        "pullpush", description="hole filling of the renderer: the pull-push pyramid (default; its C kernel is 7x "
        "faster end to end), or footprint splats (the default before 2026-12-20)")
    workspace: WorkspaceSetting = Field(
        "auto", description="crop box of the fused cloud: 'auto' (fitted to the first keyframe, or the PerAct box "
        "when the scene lies in it), 'peract', or bounds [[x0, y0, z0], [x1, y1, z1]] (base frame, metres)")
    up: tuple[float, float, float] | None = Field(
        None, description="the world's up direction (base frame); None: +z, or the image up (-y) when the base "
        "frame is a camera's optical frame (camera-only recordings)")
    voxel_size: float | None = Field(0.005, gt=0, description="voxel size of the fused cloud (m); None = off")
    drop_flying: bool = Field(True, description="drop depth-edge flying pixels before fusion (GEN3C's test)")
    outlier_removal: tuple[int, float] | None = Field(None, description="(neighbours, std ratio) or None")
    layout: Literal["default", "see3d"] = Field("default", description="see3d also writes See3D's input layout")
    generator: str = Field("none", description="novel-view generator that completes the warped views (none: as is)")
    generator_args: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the generator")
    depth: str | None = Field(None, description="depth estimator of the completed views (None/'none': warped depth)")
    depth_args: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the depth estimator")
    teacher: str = Field("none", description="semantic feature teacher of the keyframe's real views (none: off)")
    teacher_args: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the teacher")
    seed: int = Field(0, description="seed of the trajectories (base cameras, offsets) and the generators")
    on_error: Literal["raise", "skip"] = Field("raise", description="skip: record a failing keyframe and go on")
    device: str = Field("cpu", description="torch device of the splat renderer")

    @field_validator("workspace", mode="before")
    @classmethod
    def _workspace(cls, v: Any) -> Any:
        return parse_workspace(v)

    @field_validator("up")
    @classmethod
    def _up(cls, v: tuple[float, float, float] | None) -> tuple[float, float, float] | None:
        if v is None:
            return v
        n = math.sqrt(sum(c * c for c in v))
        if not math.isfinite(n) or n < 1e-9:
            raise ValueError(f"up: expected a non-zero finite direction such as 0,0,1, found {v}")
        return v

    @field_validator("generator", "teacher")
    @classmethod
    def _known_plugin(cls, v: str, info: Any) -> str:
        return _check_plugin("generator" if info.field_name == "generator" else "feature", v)

    @field_validator("depth")
    @classmethod
    def _known_depth(cls, v: str | None) -> str | None:
        return None if v in (None, "", "none") else _check_plugin("depth", str(v))

    @field_validator("generator_args", "depth_args", "teacher_args")
    @classmethod
    def _json_args(cls, v: dict[str, Any], info: Any) -> dict[str, Any]:
        try:
            json.dumps(v, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{info.field_name}: values must be JSON-like (str, number, bool, list, dict): {err}") \
                from err
        return v

    def warp_hash(self) -> str:
        """Hash of everything that changes the warped views (not on_error/device, not the plugins).

        Call it on the resolved config (``workspace`` a :class:`Workspace`, as :func:`run_augment` does). The
        default ``up`` (+z) is left out, so trajectories made before the option existed are still current.
        """
        skip = {"on_error", "device", *_PLUGIN_FIELDS}
        if self.up is None or tuple(self.up) == (0.0, 0.0, 1.0):
            skip.add("up")
        if self.splat_method == "footprint":  # the first default: trajectories made before the option stay current
            skip.add("splat_method")
        return config_hash(self.model_dump(mode="json", exclude=skip))


def _check_plugin(kind: str, name: str) -> str:
    from dynarend_data.errors import PluginNotFoundError
    from dynarend_data.plugins import check_name

    try:
        check_name(kind, name)
    except PluginNotFoundError as err:
        raise ValueError(str(err)) from err
    if not _FOLDER_NAME_RE.fullmatch(name):
        raise ValueError(f"plugin name {name!r} cannot name an output folder (letters, digits, . _ -)")
    return name


@dataclass
class AugmentReport:
    """What ``run_augment`` did."""

    dataset: Path
    written: int = 0
    skipped_done: int = 0
    keyframes: int = 0
    failures: list[str] = field(default_factory=list)
    mask_coverage: list[float] = field(default_factory=list)
    workspace: str = ""
    generated: int = 0
    generated_cached: int = 0
    depth_estimated: int = 0
    depth_cached: int = 0
    features_written: int = 0
    features_cached: int = 0

    def summary(self) -> str:
        """One line for people."""
        cov = f", mask coverage median {np.median(self.mask_coverage):.2f}" if self.mask_coverage else ""
        plug = ""
        for what, done, cached in (("generated", self.generated, self.generated_cached),
                                   ("depth estimated", self.depth_estimated, self.depth_cached),
                                   ("features", self.features_written, self.features_cached)):
            if done or cached:
                plug += f"; {what}: {done} new, {cached} cached"
        return (f"{self.keyframes} keyframes: {self.written} trajectories written, {self.skipped_done} already done"
                f", {len(self.failures)} keyframes failed{cov}{plug}")

    def coverage_warning(self) -> str | None:
        """A warning when the median mask coverage is below :data:`COVERAGE_WARN` (None otherwise)."""
        if not self.mask_coverage or float(np.median(self.mask_coverage)) >= COVERAGE_WARN:
            return None
        return (f"warning: median mask coverage {np.median(self.mask_coverage):.2f} (expected at least "
                f"{COVERAGE_WARN:g}): most of the scene lies outside the {self.workspace}; set another "
                "workspace (--workspace auto, or x0,y0,z0,x1,y1,z1 in metres in the base frame)")


def _rng(seed: int, episode: str, keyframe: int, trajectory: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(episode.encode()), keyframe, trajectory])


#: Writer threads of the augment stage (PNG encoding overlapped with rendering).
_WRITERS = 2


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


@locked_output("dataset", "dynarend augment", create_parent=False)
def run_augment(
    cfg: AugmentConfig, dataset: Path, *, overwrite: bool = False, log: Callable[[str], None] | None = None
) -> AugmentReport:
    """Fuse, orbit and warp every keyframe of every episode of ``dataset``."""
    from dynarend_data.dataset.episodes import EpisodeReader, list_episodes

    dataset = Path(dataset)
    manifest = DatasetManifest.load(dataset / DatasetManifest.FILENAME)
    episodes = list_episodes(dataset)
    if not episodes:
        raise AugmentError(f"{dataset}: no episodes (run dynarend ingest first)")
    report = AugmentReport(dataset=dataset)
    setting_cfg = cfg
    # everything is checked before --overwrite removes the old trajectories: the keyframes, the workspace, the up
    # axis and the plugins' arguments (the plugins themselves are built on first use)
    work = []
    for ep_dir in episodes:
        kf_path = ep_dir / KeyframesManifest.FILENAME
        if not kf_path.exists():
            raise AugmentError(f"{kf_path}: missing: run `dynarend keyframe {dataset}` before augment")
        work += [(ep_dir, k) for k in KeyframesManifest.load(kf_path).keyframes]
    readers: dict[Path, Any] = {ep: EpisodeReader(ep) for ep in episodes}
    fit = _resolve_workspace(cfg, dataset)
    report.workspace = fit.describe()
    if log:
        log(f"{report.workspace} (setting: {describe_setting(cfg.workspace)})")
    up, why_up = resolve_up(cfg.up, list(readers.values()))
    if why_up and log:
        log(why_up)
    cfg = cfg.model_copy(update={"workspace": fit.workspace, "up": up})  # resolved: what every keyframe uses
    whash = cfg.warp_hash()
    plugins = _Plugins(cfg)
    plugins.check()
    generation = _generation(dataset, whash, overwrite)
    root = dataset if generation is None else generation  # trajectories go to ROOT/augment/...
    if generation is not None and log:
        log(f"writing the new trajectories beside the old ones ({generation.name}); they replace augment/ when "
            f"every keyframe is done")
    for ep_dir, k in track(work, "augmenting keyframes"):
        reader = readers[ep_dir]
        report.keyframes += 1
        try:
            _augment_keyframe(cfg, root, reader, k, whash, report)
            _complete_keyframe(cfg, plugins, root, reader, k, report)
        except (AugmentError, GeometryError) as err:  # geometry's errors become this stage's, once, here
            msg = f"episode {reader.id} keyframe {k}: {err}"
            if cfg.on_error == "raise":
                raise AugmentError(msg) from err
            report.failures.append(msg)
            if log:
                log(f"skipped: {msg}")
    if generation is not None:  # complete: one atomic exchange puts it in place of the old augment/
        from dynarend_data.io import _replace

        _replace(augment_dir(generation), augment_dir(dataset))
        shutil.rmtree(generation, ignore_errors=True)
    now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    inputs = augment_input_hash(episodes)
    stages = {**manifest.stages, "augment": StageRecord(
        config_hash=config_hash(setting_cfg), input_hash=inputs, finished_at=now, version=__version__,
        settings={"trajectories": cfg.trajectories, "frames": cfg.frames, "warp_hash": whash})}
    manifest.model_copy(update={"stages": stages, "workspace": fit.record()}).save(dataset / DatasetManifest.FILENAME)
    warning = report.coverage_warning()
    if warning and log:
        log(warning)
    return report


#: Where augment writes a new generation of trajectories (``--overwrite``, or a changed config) while the old
#: ``augment/`` stays whole; a dot-name, so the other stages and the pipeline's merge never read it.
GENERATION_DIR = ".augment-next"


def _generation(dataset: Path, whash: str, overwrite: bool) -> Path | None:
    """The folder a new generation of trajectories is written in, or None to write into ``augment/`` in place.

    In place: no ``augment/`` yet, or one whose trajectories all have this config (an interrupted run resumes).
    Otherwise (``overwrite``, or trajectories of another config) a new generation is written under
    ``DATASET/.augment-next/augment/`` and swapped in at the end, so a kill or a failure leaves the old trajectories
    whole and never a mix of two configs. A generation left by a killed run of the same config is resumed.
    """
    current = augment_dir(dataset)
    root = dataset / GENERATION_DIR
    marker = root / "generation.json"
    mixed = current.is_dir() and (overwrite or any(
        _trajectory_hash(p) != whash for p in current.glob(f"*/*/*/{AugmentTrajectory.FILENAME}")))
    if not mixed:
        if root.exists():  # a generation a killed run left, superseded
            shutil.rmtree(root, ignore_errors=True)
        return None
    if root.exists():
        try:
            same = json.loads(marker.read_text(encoding="utf-8")).get("warp_hash") == whash and not overwrite
        except (OSError, ValueError, AttributeError):
            same = False
        if same:
            return root
        shutil.rmtree(root)
    augment_dir(root).mkdir(parents=True)
    atomic_write_text(marker, json.dumps({"warp_hash": whash}) + "\n")
    return root


def _trajectory_hash(poses_json: Path) -> str:
    try:
        return str(json.loads(poses_json.read_text(encoding="utf-8")).get("config_hash", ""))
    except (OSError, ValueError, AttributeError):
        return ""


def resolve_up(
    up: tuple[float, float, float] | None, readers: Sequence[Any]
) -> tuple[tuple[float, float, float], str]:
    """The up axis the orbits turn about, and a line saying why when it was not given.

    Given: as it is. Not given: the base frame's +z, except when the base frame is a camera's own optical frame in
    every episode (a fixed camera with the identity pose: ingest's camera-only recordings, where the reference
    camera is the base). An optical frame has +z along the view and +y down the image, so +z would make every orbit
    turn about the view axis; there up is the image's up, -y, and the line says so (``--up`` overrides it).
    """
    if up is not None:
        return (float(up[0]), float(up[1]), float(up[2])), ""
    names = []
    for reader in readers:
        cams = reader.manifest.cameras
        ident = [n for n, c in cams.items() if c.T_base_cam is not None
                 and np.allclose(np.asarray(c.T_base_cam, dtype=np.float64), np.eye(4), rtol=0.0, atol=1e-9)]
        if not ident:
            return (0.0, 0.0, 1.0), ""
        names.append(ident[0])
    if not names:
        return (0.0, 0.0, 1.0), ""
    return (0.0, -1.0, 0.0), (
        f"up: the base frame is camera {names[0]}'s optical frame (y down the image; a camera-only recording): the "
        f"orbits turn about -y, the image's up; give --up X,Y,Z for the scene's own up"
    )


def _resolve_workspace(cfg: AugmentConfig, dataset: Path) -> Any:
    """The workspace of ``cfg`` resolved once for the dataset (AugmentError naming the dataset)."""
    from dynarend_data.errors import ConfigError
    from dynarend_data.geometry.workspace import resolve_workspace

    try:
        return resolve_workspace(cfg.workspace, dataset)
    except ConfigError as err:
        raise AugmentError(f"{dataset}: {err}") from err
    except GeometryError as err:  # its message names the dataset already
        raise AugmentError(str(err)) from err


def _augment_keyframe(
    cfg: AugmentConfig, dataset: Path, reader: Any, k: int, whash: str, report: AugmentReport
) -> None:
    from dynarend_data.geometry.orbit import choose_base_camera, orbit_center, perturbed_trajectory
    from dynarend_data.geometry.pointcloud import PointCloud, fuse_episode_frame
    from dynarend_data.geometry.splat import point_radii, render_points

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
    cloud_path = kf_dir / CLOUD_FILE
    assert isinstance(cfg.workspace, Workspace)  # resolved by run_augment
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
    # "auto" radii depend on the cloud only: computed once per keyframe, shared by its trajectories (both methods
    # use them: the pull-push's fill reach and surface tolerance)
    radii = point_radii(cloud.points) if cfg.splat_radius == "auto" else cfg.splat_radius
    # PNG encoding (cv2 releases the GIL) runs on a writer thread while the next trajectory renders; at most two
    # rendered trajectories wait in memory.
    from collections import deque
    from concurrent.futures import Future, ThreadPoolExecutor

    def publish(t: int, res: Any, base: str, crop: Any, K_r: Any, traj: Any) -> float:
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
        return float(res.mask.mean())

    def collect(job: Future[float]) -> None:
        report.mask_coverage.append(job.result())
        report.written += 1

    # Two writer threads: PNG encoding (cv2 releases the GIL) of one trajectory took longer than rendering the next
    # (pull-push on the CPU: 78 ms per 25 views), so one writer left a core idle; outputs do not depend on the order.
    with ThreadPoolExecutor(_WRITERS, thread_name_prefix="augment-writer") as writer:
        pending: deque[Future[float]] = deque()
        for t in todo:
            rng = _rng(cfg.seed, reader.id, k, t)
            base = choose_base_camera(cameras, rng, cfg.base_camera)
            K_r, crop = _render_intrinsics(reader, base, cfg.resolution)
            traj = perturbed_trajectory(reader.T_base_cam(base, k), center, rng=rng, max_angle_deg=cfg.max_angle_deg,
                                        frames=cfg.frames, up=cfg.up)
            res = render_points(cloud.points, cloud.colors, K_r, traj.poses, splat_radius=radii,
                                device=cfg.device, max_radius_px=cfg.max_splat_px, method=cfg.splat_method)
            if not np.isfinite(res.depth).all():  # pragma: no cover - the renderer guarantees it
                raise AugmentError("the renderer produced non-finite depth")
            pending.append(writer.submit(publish, t, res, base, crop, K_r, traj))
            while len(pending) > _WRITERS or (pending and pending[0].done()):
                collect(pending.popleft())
        while pending:
            collect(pending.popleft())


def _write_trajectory(out: Path, res: Any, cfg: AugmentConfig, reader: Any, base: str, k: int, crop: Any) -> None:
    from dynarend_data.dataset.depth import to_units
    from dynarend_data.dataset.layout import AUGMENT_DEPTH_SCALE

    for n in range(res.rgb.shape[0]):
        _save_png(out / "warp" / "rgb" / f"{n:02d}.png", res.rgb[n])
        _save_png(out / "warp" / "depth" / f"{n:02d}.png", to_units(res.depth[n], AUGMENT_DEPTH_SCALE)[0])
        _save_png(out / "warp" / "mask" / f"{n:02d}.png", (res.mask[n] * 255).astype(np.uint8))
    if cfg.layout == "see3d":
        # See3D's inference reads a reference view plus warp_NN.png with same-named mask_NN.png (white = valid)
        _save_png(out / "see3d" / "ref.png", _reference_image(reader, base, k, crop))
        for n in range(res.rgb.shape[0]):
            _save_png(out / "see3d" / f"warp_{n:02d}.png", res.rgb[n])
            _save_png(out / "see3d" / f"mask_{n:02d}.png", (res.mask[n] * 255).astype(np.uint8))


def _reference_image(reader: Any, cam: str, k: int, crop: Any) -> np.ndarray:
    """The real image of ``cam`` at frame ``k``, undistorted, resized and cropped as the rendered views are."""
    ref = reader.rgb(cam, k)
    K = reader.intrinsics(cam)
    if K.is_distorted:
        ref, _ = K.undistort_image(ref)
    return np.ascontiguousarray(crop.apply(ref, "area"))


# ------------------------------------------------------------------------------------------------ plugins


#: Plugins built in this process, one per kind, keyed by :meth:`_Plugins.key`: a long-lived worker (a Ray actor, a
#: pool process) that augments many recordings with the same configuration loads each model once. Built-ins are
#: stateless between calls (seeds are per view), so reuse does not change their outputs; a third-party plugin must
#: be too (docs/plugins.md).
_PROCESS_PLUGINS: dict[str, tuple[str, Any]] = {}


class _Plugins:
    """The configured plugins, built on first use (a fully cached rerun loads no model)."""

    def __init__(self, cfg: AugmentConfig) -> None:
        self.cfg = cfg
        self._made: dict[str, Any] = {}
        self._keys: dict[str, str] = {}

    def _args(self, kind: str, args: dict[str, Any], fn: Any) -> dict[str, Any]:
        import inspect

        out = dict(args)
        try:
            params = inspect.signature(fn).parameters
        except (TypeError, ValueError):  # pragma: no cover
            params = {}  # type: ignore[assignment]
        if "device" in params and "device" not in out:
            out["device"] = self.cfg.device  # plugins run where the renderer does unless told otherwise
        if "seed" in params and "seed" not in out and kind == "generator":
            out["seed"] = self.cfg.seed
        return out

    def _spec(self, kind: str) -> tuple[str | None, dict[str, Any]]:
        c = self.cfg
        return {"generator": (c.generator, c.generator_args), "depth": (c.depth, c.depth_args),
                "feature": (c.teacher, c.teacher_args)}[kind]

    def get(self, kind: str) -> Any:
        """The plugin of ``kind`` (built with its arguments on the first call)."""
        from dynarend_data.plugins import create, factory

        if kind not in self._made:
            key = self.key(kind)
            hit = _PROCESS_PLUGINS.get(kind)
            if hit is not None and hit[0] == key:
                self._made[kind] = hit[1]
            else:
                name, args = self._spec(kind)
                assert name is not None
                _PROCESS_PLUGINS.pop(kind, None)  # free the previous model before loading another
                self._made[kind] = create(kind, name, **self._args(kind, args, factory(kind, name)))
                _PROCESS_PLUGINS[kind] = (key, self._made[kind])
        return self._made[kind]

    def check(self) -> None:
        """Check every configured plugin's name and arguments against its factory, loading no model.

        Raises:
            AugmentError: naming the plugin and the unknown or missing argument.
        """
        from dynarend_data.plugins import _check_kwargs, factory

        for kind in ("generator", "depth", "feature"):
            name, args = self._spec(kind)
            if name is None:
                continue
            try:
                fn = factory(kind, name)
                _check_kwargs(fn, self._args(kind, args, fn), f"{kind} plugin {name!r}")
            except DynarendError as err:
                raise AugmentError(str(err)) from err

    def key(self, kind: str) -> str:
        """Hash of what the plugin is (name, origin and version, arguments as configured); no model is loaded."""
        from dynarend_data.plugins import origin

        if kind not in self._keys:
            name, args = self._spec(kind)
            assert name is not None
            self._keys[kind] = config_hash({"plugin": name, "origin": origin(kind, name), "args": args,
                                            "device": self.cfg.device if "device" not in args else None})
        return self._keys[kind]


def _digest(paths: list[Path], *arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    for a in arrays:
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _frame_files(folder: Path, F: int) -> list[Path]:
    return [folder / f"{n:02d}.png" for n in range(F)]


def _output_done(meta: AugmentTrajectory, traj: Path, folder: str, key: str, F: int, sub: str = "") -> bool:
    out = next((o for o in meta.outputs if o.folder == folder), None)
    if out is None or out.config_hash != key:
        return False
    return all(p.exists() for p in _frame_files(traj / folder / sub, F))


def _publish(tmp: Path, final: Path) -> None:
    """Replace ``final`` by the finished ``tmp`` folder."""
    if final.exists():
        shutil.rmtree(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp.rename(final)


def _record_output(meta: AugmentTrajectory, traj: Path, plugin: str, folder: str, key: str) -> AugmentTrajectory:
    """``poses.json`` with this output first (the default a reader picks), any older run of the folder dropped."""
    outs = [GeneratedOutput(plugin=plugin, config_hash=key, folder=folder),
            *(o for o in meta.outputs if o.folder != folder)]
    meta = meta.model_copy(update={"outputs": outs})
    meta.save(traj / AugmentTrajectory.FILENAME)
    return meta


def _run_plugin(what: str, fn: Callable[[], Any]) -> Any:
    """Run a plugin call; an unexpected exception becomes an :class:`AugmentError` naming the plugin."""
    try:
        return fn()
    except DynarendError:
        raise
    except Exception as err:
        raise AugmentError(f"{what} failed: {type(err).__name__}: {err}") from err


def _complete_keyframe(cfg: AugmentConfig, plugins: _Plugins, dataset: Path, reader: Any, k: int,
                       report: AugmentReport) -> None:
    """Run the generator and the depth estimator on every trajectory of keyframe ``k``, the teacher on its views."""
    if cfg.generator != "none" or cfg.depth is not None:
        for t in range(cfg.trajectories):
            traj = trajectory_dir(dataset, reader.id, k, t)
            if (traj / AugmentTrajectory.FILENAME).exists():
                _complete_trajectory(cfg, plugins, traj, reader, k, report)
    if cfg.teacher != "none":
        _keyframe_features(cfg, plugins, trajectory_dir(dataset, reader.id, k, 0).parent, reader, k, report)


def _complete_trajectory(cfg: AugmentConfig, plugins: _Plugins, traj: Path, reader: Any, k: int,
                         report: AugmentReport) -> None:
    from dynarend_data.augment.depth.base import as_estimate
    from dynarend_data.augment.generators.base import WarpedTrajectory, read_image
    from dynarend_data.dataset.depth import to_units
    from dynarend_data.dataset.layout import AUGMENT_DEPTH_SCALE

    meta = AugmentTrajectory.load(traj / AugmentTrajectory.FILENAME)
    F = len(meta.poses)
    warp_files = [p for sub in ("rgb", "depth", "mask") for p in _frame_files(traj / "warp" / sub, F)]
    warp_digest = _digest(warp_files)
    warped: WarpedTrajectory | None = None
    images_digest = warp_digest
    gen_folder: str | None = None
    if cfg.generator != "none":
        gen_folder = f"generated/{cfg.generator}"
        _, crop = _render_intrinsics(reader, meta.base_camera, cfg.resolution)
        reference = _reference_image(reader, meta.base_camera, k, crop)
        gkey = config_hash({"plugin": plugins.key("generator"), "warp": warp_digest,
                            "reference": _digest([], reference)})
        images_digest = gkey
        if _output_done(meta, traj, gen_folder, gkey, F, "rgb"):
            report.generated_cached += 1
        else:
            gen = plugins.get("generator")
            warped = WarpedTrajectory.load(traj)
            what = f"generator {cfg.generator!r} on {traj}"
            rgb = np.asarray(_run_plugin(what, lambda: gen.generate(reference, warped)))
            if rgb.shape != warped.rgb.shape or rgb.dtype != np.uint8:
                raise AugmentError(f"{what}: expected {warped.rgb.shape} uint8 views, found {rgb.shape} {rgb.dtype}")
            tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.generator}.", suffix=".partial", dir=traj))
            try:
                for n in range(F):
                    _save_png(tmp / "rgb" / f"{n:02d}.png", rgb[n])
                _write_provenance(tmp, "generator", cfg.generator, cfg.generator_args, gen, gkey,
                                  {"warp": warp_digest})
                _publish(tmp, traj / gen_folder)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
            meta = _record_output(meta, traj, cfg.generator, gen_folder, gkey)
            report.generated += 1
    if cfg.depth is None:
        return
    dep_folder = f"depth/{cfg.depth}"
    dkey = config_hash({"plugin": plugins.key("depth"), "images": images_digest, "warp": warp_digest})
    if _output_done(meta, traj, dep_folder, dkey, F):
        report.depth_cached += 1
        return
    est = plugins.get("depth")
    warped = warped or WarpedTrajectory.load(traj)
    if gen_folder is not None:
        images = np.stack([read_image(p, "rgb") for p in _frame_files(traj / gen_folder / "rgb", F)])
    else:
        images = warped.rgb
    what = f"depth estimator {cfg.depth!r} on {traj}"
    result = as_estimate(_run_plugin(what, lambda: est.estimate(images, warped.depth, warped.mask)),
                         warped.depth.shape, what)
    tmp = Path(tempfile.mkdtemp(prefix=f".{cfg.depth}.", suffix=".partial", dir=traj))
    try:
        for n in range(F):
            _save_png(tmp / f"{n:02d}.png", to_units(result.depth[n], AUGMENT_DEPTH_SCALE)[0])
            if result.confidence is not None:
                _save_png(tmp / "confidence" / f"{n:02d}.png",
                          np.round(result.confidence[n] * 255).astype(np.uint8))
        _write_provenance(tmp, "depth", cfg.depth, cfg.depth_args, est, dkey,
                          {"warp": warp_digest, "images": images_digest, "images_from": gen_folder or "warp/rgb"})
        _publish(tmp, traj / dep_folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    _record_output(meta, traj, cfg.depth, dep_folder, dkey)
    report.depth_estimated += 1


def _write_provenance(folder: Path, kind: str, name: str, args: dict[str, Any], plugin: Any, key: str,
                      inputs: dict[str, Any]) -> None:
    """``config.json`` beside a plugin's outputs: what made them (for people; the cache key is in poses.json)."""
    from dynarend_data.io import atomic_write_text
    from dynarend_data.plugins import origin

    cfg_fn = getattr(plugin, "config", None)
    try:
        resolved = cfg_fn() if callable(cfg_fn) else {}
        json.dumps(resolved)
    except (TypeError, ValueError):
        resolved = {"unserialisable": repr(resolved)}
    doc = {"plugin": name, "kind": kind, "origin": origin(kind, name), "args": args, "config": resolved,
           "key": key, "inputs": inputs}
    atomic_write_text(folder / "config.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")


def _feature_name(teacher: str, camera: str) -> str:
    """``<teacher>_<camera>``, lower-cased, anything outside ``[a-z0-9_-]`` as ``-`` (records' rule)."""
    return re.sub(r"[^a-z0-9_\-]", "-", f"{teacher}_{camera}".lower())


def _keyframe_features(cfg: AugmentConfig, plugins: _Plugins, kf_dir: Path, reader: Any, k: int,
                       report: AugmentReport) -> None:
    """Teacher features of the real views at keyframe ``k``: ``features/<teacher>_<camera>.npy`` ``(h, w, C)``."""
    from dynarend_data.io import atomic_write_text

    cams = list(reader.cameras)
    crops = {c: _render_intrinsics(reader, c, cfg.resolution)[1] for c in cams}
    images = np.stack([_reference_image(reader, c, k, crops[c]) for c in cams])
    key = config_hash({"plugin": plugins.key("feature"), "images": _digest([], images), "cameras": cams})
    folder = kf_dir / "features"
    marker = folder / f"{_feature_name(cfg.teacher, '').rstrip('_')}.json"
    names = [_feature_name(cfg.teacher, c) for c in cams]
    if len(set(names)) != len(names):
        raise AugmentError(f"teacher {cfg.teacher!r}: cameras {cams} give clashing feature names {names}")
    if marker.exists():
        try:
            done = json.loads(marker.read_text()).get("key") == key
        except (OSError, ValueError):
            done = False
        if done and all((folder / f"{n}.npy").exists() for n in names):
            report.features_cached += 1
            return
    teacher = plugins.get("feature")
    what = f"teacher {cfg.teacher!r} on keyframe {k} of {reader.id}"
    feats = np.asarray(_run_plugin(what, lambda: teacher.features(images)))
    if feats.ndim != 4 or feats.shape[0] != len(cams) or feats.dtype not in (np.float16, np.float32):
        raise AugmentError(f"{what}: expected ({len(cams)}, h, w, C) float16 features, found {feats.shape} "
                           f"{feats.dtype}")
    folder.mkdir(parents=True, exist_ok=True)
    for name, arr in zip(names, feats):
        tmp = folder / f".{name}.npy.tmp"
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(arr.astype(np.float16)), allow_pickle=False)
        tmp.replace(folder / f"{name}.npy")
    cfg_fn = getattr(teacher, "config", None)
    from dynarend_data.plugins import origin

    doc = {"plugin": cfg.teacher, "origin": origin("feature", cfg.teacher), "args": cfg.teacher_args, "key": key,
           "config": cfg_fn() if callable(cfg_fn) else {}, "cameras": dict(zip(names, cams)),
           "shape": list(feats.shape[1:]), "resolution": cfg.resolution}
    atomic_write_text(marker, json.dumps(doc, indent=2, sort_keys=True) + "\n")
    report.features_written += 1
