"""Sample building: which samples a build writes, and the arrays of each (views, points, action, features).

:func:`plan_samples` lists the samples of a dataset in write order (episodes sorted by id, frames ascending). The
next keyframe of frame t is ``keyframes.json``'s ``next_keyframe[t]``, except that a keyframe's own sample targets
the *following* keyframe (the nearest strictly future one; the last keyframe targets itself), as PerAct pairs an
observation at keyframe i with the action at keyframe i + 1.

:class:`_EpisodeSamples` makes the fields of one episode's samples (see :mod:`dynarend_data.records.layout`): the
real views at t and k(t) resized and centre-cropped, a seeded choice of augment views of k(t), the fused input
cloud at t, the action and state. Every random choice is seeded from ``RecordsConfig.seed`` and the sample's key, so
a sample depends only on its key. Robots of every kind: an unknown gripper is written as ``-1`` with
``meta.gripper_known`` false, and an episode without any end-effector pose (a camera-only recording) gives samples
without action members (``meta.has_action`` false).

Heavy libraries (cv2, zarr) are imported inside the functions that need them.
"""

from __future__ import annotations

import hashlib
import re
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.dataset.augment_views import finished_trajectories
from dynarend_data.dataset.depth import rescale_units, to_metres
from dynarend_data.dataset.layout import AUGMENT_DEPTH_SCALE, episode_dir
from dynarend_data.errors import FormatError, GeometryError, RecordsError
from dynarend_data.formats.augment import AugmentTrajectory
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.records.config import RecordsConfig
from dynarend_data.records.layout import FEATURE_PREFIX, GRIPPER_UNKNOWN_VALUE, SampleMeta, ViewMeta

if TYPE_CHECKING:
    from dynarend_data.geometry.cameras import CameraIntrinsics, ResizeCrop

__all__ = ["SampleSource", "plan_samples"]

_FEATURE_NAME_RE = re.compile(r"^[a-z0-9_\-]+$")


# ------------------------------------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class SampleSource:
    """One planned sample: frame ``frame`` of ``episode`` with its next keyframe ``keyframe``."""

    episode: str
    frame: int
    keyframe: int


def plan_samples(cfg: RecordsConfig, keyframes: dict[str, KeyframesManifest]) -> list[SampleSource]:
    """Return the samples a build writes, in order: episodes sorted by id, then frames ascending.

    Args:
        cfg: the records config (its frame selection).
        keyframes: episode id -> its keyframes manifest.

    Returns:
        One :class:`SampleSource` per selected frame.
    """
    plan: list[SampleSource] = []
    for ep in sorted(keyframes):
        kf = keyframes[ep]
        if cfg.frames == "keyframes":
            frames: Sequence[int] = kf.keyframes
        else:
            frames = range(0, kf.frame_count, cfg.every)
        plan.extend(SampleSource(ep, t, kf.target_of(t)) for t in frames)
    return plan


def _augment_manifests(dataset: Path, episode: str) -> list[tuple[Path, AugmentTrajectory]]:
    """Every finished augment trajectory of an episode (:func:`~.augment_views.finished_trajectories`)."""
    try:
        return finished_trajectories(dataset, episode)
    except FormatError as err:
        raise RecordsError(str(err)) from err


# ------------------------------------------------------------------------------------------------ geometry


def _seed(cfg_seed: int, episode: str, frame: int, purpose: str) -> int:
    """A 64-bit seed derived from the config seed and a sample's key (stable across machines and runs)."""
    digest = hashlib.sha256(f"{cfg_seed}|{episode}|{frame}|{purpose}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def _fuse(
    raws: Sequence[tuple[np.ndarray, np.ndarray, CameraIntrinsics, np.ndarray, str]], cfg: RecordsConfig, key_seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """Fuse ``(depth_m, rgb, intrinsics, T_base_cam, name)`` views into a sample's input cloud.

    Uses :func:`dynarend_data.geometry.pointcloud.fuse_views` (valid depth without flying pixels when
    ``cfg.drop_flying``, crop to the workspace, voxel averaging sorted by voxel index, then a seeded random subset
    of at most ``cfg.max_points`` points in that order), so the result is deterministic.

    Returns:
        ``points (N, 3) float32`` in the base frame (metres) and ``colors (N, 3) uint8``, ``N <= max_points``.

    Raises:
        GeometryError: from the fusion, e.g. when no valid point lies in the workspace.
    """
    from dynarend_data.geometry.pointcloud import View, Workspace, fuse_views

    cloud = fuse_views(
        [View(*r) for r in raws],
        workspace=Workspace.from_bounds(*cfg.bounds),
        voxel_size=cfg.voxel_size or None,
        drop_flying=cfg.drop_flying,
        max_points=cfg.max_points,
        seed=key_seed,
    )
    return np.ascontiguousarray(cloud.points, dtype=np.float32), np.ascontiguousarray(cloud.colors, dtype=np.uint8)


class _Cache:
    """A small thread-safe LRU cache; values are computed outside the lock (a race computes one twice, equally)."""

    def __init__(self, size: int) -> None:
        self._data: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.size = size

    def get(self, key: Any, make: Any) -> Any:
        """Return the cached value of ``key``, computing it with ``make()`` when missing."""
        with self._lock:
            hit = self._data.get(key)
            if hit is not None:
                self._data.move_to_end(key)
                return hit
        value = make()
        with self._lock:
            self._data[key] = value
            while len(self._data) > self.size:
                self._data.popitem(last=False)
        return value


@dataclass
class _ViewOp:
    """Undistort (optionally), resize the short edge and centre-crop one camera's images; the resulting K."""

    source: CameraIntrinsics
    crop: ResizeCrop
    K: np.ndarray  # (3, 3) float32 after the crop
    maps: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def make(cls, intr: CameraIntrinsics, resolution: int, undistort: bool) -> _ViewOp:
        """Build the operation for images of ``intr``."""
        maps = None
        base = intr
        if undistort and intr.is_distorted:
            maps = intr.undistort_maps()
            base = intr.without_distortion()
        new, crop = base.resize_short_edge_center_crop(resolution)
        if new.is_distorted:
            raise RecordsError(f"camera intrinsics {intr}: distorted views need undistort=True (records store "
                               f"pinhole K only)")
        return cls(source=intr, crop=crop, K=new.K.astype(np.float32), maps=maps)

    def _undistort(self, img: np.ndarray, nearest: bool) -> np.ndarray:
        if self.maps is None:
            return img
        import cv2

        flag = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return np.asarray(cv2.remap(img, self.maps[0], self.maps[1], interpolation=flag,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0))

    def rgb(self, img: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (R, R, 3) uint8 (area interpolation)."""
        return self.crop.apply(self._undistort(img, nearest=False), "area")

    def nearest(self, img: np.ndarray) -> np.ndarray:
        """(H, W) depth or mask -> (R, R) of the same dtype (nearest neighbour)."""
        return self.crop.apply(self._undistort(img, nearest=True), "nearest")


def _depth_out(units: np.ndarray, scale_in: float, cfg: RecordsConfig) -> np.ndarray:
    """Convert uint16 depth in units of ``scale_in`` metres to the configured encoding (0 stays 0)."""
    if cfg.depth_encoding == "float16":
        return (units.astype(np.float64) * scale_in).astype(np.float16)
    return rescale_units(units, scale_in, cfg.depth_scale)


@dataclass
class _View:
    """One processed target view."""

    rgb: np.ndarray  # (R, R, 3) uint8
    depth: np.ndarray  # (R, R) uint16 or float16
    mask: np.ndarray  # (R, R) uint8
    K: np.ndarray  # (3, 3) float32
    T: np.ndarray  # (4, 4) float32
    meta: ViewMeta


@dataclass
class _AugView:
    """A candidate augment view of a keyframe: trajectory folder, its manifest and the pose index."""

    folder: Path
    traj: AugmentTrajectory
    index: int


def _gripper_value(stored: int) -> np.ndarray:
    """``(1,) float32`` of a stored gripper state: 1 open, 0 closed, -1 unknown (the store's 255 or anything else)."""
    return np.array([float(stored) if stored in (0, 1) else GRIPPER_UNKNOWN_VALUE], dtype=np.float32)


def _imread(path: Path, flags: int) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), flags)
    if img is None:
        raise RecordsError(f"{path}: missing or not a readable image")
    return np.asarray(img)


class _EpisodeSamples:
    """Makes the samples of one episode; caches processed real views and augment views of recent frames."""

    def __init__(self, cfg: RecordsConfig, dataset: Path, episode: str, kf: KeyframesManifest) -> None:
        from dynarend_data.dataset.episodes import EpisodeReader

        self.cfg = cfg
        self.dataset = dataset
        self.episode = episode
        self.kf = kf
        try:
            self.reader = EpisodeReader(episode_dir(dataset, episode))
            self.state = self.reader.state()
        except (FormatError, OSError) as err:
            raise RecordsError(f"episode {episode!r}: {err}") from err
        # an episode without any end-effector pose (camera-only, or joints without an end effector) gives
        # samples without action (see records.layout); otherwise a frame missing its pose is skipped
        self.has_action = bool(np.isfinite(self.state["ee_pose"]).all(axis=1).any())
        cams = self.reader.cameras
        self.cameras = list(cfg.cameras) if cfg.cameras is not None else cams
        missing = [c for c in self.cameras if c not in cams]
        if missing:
            raise RecordsError(f"episode {episode!r}: target camera(s) {missing} not in the episode (it has {cams})")
        with_depth = [c for c in cams if self.reader.manifest.cameras[c].depth_key is not None]
        if cfg.input == "points":
            self.input_cameras = list(cfg.input_cameras) if cfg.input_cameras is not None else with_depth
            bad = [c for c in self.input_cameras if c not in with_depth]
            if bad:
                raise RecordsError(f"episode {episode!r}: input camera(s) {bad} have no depth or do not exist (cameras "
                                   f"with depth: {with_depth})")
            if not self.input_cameras:
                raise RecordsError(f"episode {episode!r}: no camera with depth to fuse into the input points")
        else:
            self.input_cameras = list(self.cameras)
        self.ops = {c: _ViewOp.make(self.reader.intrinsics(c), cfg.resolution, cfg.undistort) for c in self.cameras}
        self.intrinsics = {c: self.reader.intrinsics(c) for c in cams}
        n = max(1, len(cams))
        self._raw = _Cache(8 * n)  # (cam, frame) -> (rgb, depth units or None) as stored
        # keyframes apart: a keyframe's frames are read for the samples that target it, well before its own sample
        # (which needs them again for its input cloud); targets only grow along the plan, so a few suffice
        self._raw_keyframes = _Cache(4 * n)
        self._keyframes = set(kf.keyframes) | set(kf.next_keyframe)
        self._real = _Cache(16 * n)  # (cam, frame) -> _View
        self._aug = _Cache(256)  # (trajectory folder, pose) -> _View
        self._aug_ops = _Cache(64)  # calibration -> _ViewOp
        self.augment: dict[int, list[_AugView]] = {}
        for folder, traj in _augment_manifests(dataset, episode):
            self.augment.setdefault(traj.keyframe, []).extend(
                _AugView(folder, traj, i) for i in range(1, len(traj.poses))  # pose 0 is the real base camera's
            )

    # ----------------------------------------------------------------------------------- real and augment views
    def raw(self, cam: str, i: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Camera ``cam`` at frame ``i`` as stored: (H, W, 3) uint8 RGB and (H, W) uint16 depth units (or None)."""

        def make() -> tuple[np.ndarray, np.ndarray | None]:
            has_depth = self.reader.manifest.cameras[cam].depth_key is not None
            return self.reader.rgb(cam, i), self.reader.depth_units(cam, i) if has_depth else None

        return (self._raw_keyframes if i in self._keyframes else self._raw).get((cam, i), make)

    def real_view(self, cam: str, i: int) -> _View:
        """Camera ``cam`` at frame ``i``, resized and cropped (cached for a few frames)."""

        def make() -> _View:
            op, r = self.ops[cam], self.reader
            rgb_raw, units_raw = self.raw(cam, i)
            rgb = op.rgb(rgb_raw)
            if units_raw is not None:
                units = op.nearest(units_raw)
                depth = _depth_out(units, r.manifest.cameras[cam].depth_scale, self.cfg)
                mask = (units > 0).astype(np.uint8)
            else:
                R = self.cfg.resolution
                depth = np.zeros((R, R), np.float16 if self.cfg.depth_encoding == "float16" else np.uint16)
                mask = np.zeros((R, R), np.uint8)
            meta = ViewMeta(camera=cam, frame=i, origin="real", generated=False, depth_origin="real")
            return _View(rgb, depth, mask, op.K, r.T_base_cam(cam, i).astype(np.float32), meta)

        return self._real.get((cam, i), make)

    def points(self, t: int, key_seed: int) -> tuple[np.ndarray, np.ndarray]:
        """The fused input cloud at frame ``t`` (:func:`_fuse` of the cached raw frames)."""
        raws = []
        for c in self.input_cameras:
            rgb, units = self.raw(c, t)
            assert units is not None
            depth_m = to_metres(units, self.reader.manifest.cameras[c].depth_scale)
            raws.append((depth_m, rgb, self.intrinsics[c], self.reader.T_base_cam(c, t), c))
        return _fuse(raws, self.cfg, key_seed)

    def _pick_output(self, traj: AugmentTrajectory, kind: str, wanted: str | None) -> tuple[str, str] | None:
        """(plugin, folder) of the generator (``kind="generated"``) or depth estimator (``"depth"``) to use."""
        outs = [o for o in traj.outputs if o.folder.replace("\\", "/").split("/")[0] == kind]
        if wanted is not None:
            outs = [o for o in outs if o.plugin == wanted]
        if not outs:
            return None
        o = outs[0]
        if ".." in o.folder.replace("\\", "/").split("/") or o.folder.startswith("/"):
            raise RecordsError(f"augment output folder {o.folder!r}: expected a folder inside the trajectory")
        return o.plugin, o.folder

    def aug_view(self, av: _AugView) -> _View:
        """An augment view, resized and cropped (cached)."""
        return self._aug.get((str(av.folder), av.index), lambda: self._load_aug_view(av))

    def _load_aug_view(self, av: _AugView) -> _View:
        import cv2

        traj, nn = av.traj, f"{av.index:02d}"
        calib = traj.calibration
        op_key = (calib.width, calib.height, tuple(map(tuple, calib.K)), calib.distortion_model, tuple(calib.D))

        def make_op() -> _ViewOp:
            from dynarend_data.geometry.cameras import CameraIntrinsics

            return _ViewOp.make(CameraIntrinsics.from_dict(calib.model_dump()), self.cfg.resolution, self.cfg.undistort)

        op: _ViewOp = self._aug_ops.get(op_key, make_op)
        gen = self._pick_output(traj, "generated", self.cfg.generator)
        est = self._pick_output(traj, "depth", self.cfg.depth_estimator)
        rgb_path = av.folder / gen[1] / "rgb" / f"{nn}.png" if gen else av.folder / "warp" / "rgb" / f"{nn}.png"
        depth_path = av.folder / est[1] / f"{nn}.png" if est else av.folder / "warp" / "depth" / f"{nn}.png"
        rgb = _imread(rgb_path, cv2.IMREAD_COLOR)[:, :, ::-1]
        depth = _imread(depth_path, cv2.IMREAD_UNCHANGED)
        mask = _imread(av.folder / "warp" / "mask" / f"{nn}.png", cv2.IMREAD_UNCHANGED)
        shape = (calib.height, calib.width)
        for what, img, path in (("rgb", rgb, rgb_path), ("depth", depth, depth_path)):
            if img.shape[:2] != shape:
                raise RecordsError(f"{path}: expected a {calib.width}x{calib.height} {what} image (poses.json "
                                   f"calibration), found {img.shape[1]}x{img.shape[0]}")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise RecordsError(f"{depth_path}: expected a 16-bit single-channel depth PNG (mm), found "
                               f"{depth.dtype} with shape {depth.shape}")
        if mask.ndim != 2 or mask.shape != shape:
            raise RecordsError(f"{av.folder / 'warp' / 'mask' / (nn + '.png')}: expected a {calib.width}x"
                               f"{calib.height} single-channel mask")
        units = op.nearest(depth)
        out_mask = (op.nearest(mask) > 127).astype(np.uint8)
        meta = ViewMeta(
            camera=traj.base_camera,
            frame=traj.keyframe,
            origin=f"generated:{gen[0]}" if gen else "warp",
            generated=gen is not None,
            depth_origin=f"estimated:{est[0]}" if est else "warp",
            trajectory=traj.trajectory,
            view=av.index,
        )
        T = np.asarray(traj.poses[av.index], dtype=np.float32)
        return _View(op.rgb(np.ascontiguousarray(rgb)), _depth_out(units, AUGMENT_DEPTH_SCALE, self.cfg), out_mask,
                     op.K, T, meta)

    def features(self, k: int) -> list[tuple[str, np.ndarray]]:
        """Teacher features of keyframe ``k`` (``augment/<ep>/<k:06d>/features/*.npy``), loaded without pickles."""
        folder = self.dataset / "augment" / self.episode / f"{k:06d}" / "features"
        if not self.cfg.features or not folder.is_dir():
            return []
        out = []
        for path in sorted(folder.glob("*.npy")):
            if not _FEATURE_NAME_RE.fullmatch(path.stem):
                raise RecordsError(f"{path}: feature file names must match [a-z0-9_-]+.npy (lowercase: webdataset "
                                   f"lowercases member names)")
            try:
                arr = np.load(path, allow_pickle=False)
            except (ValueError, OSError) as err:
                raise RecordsError(f"{path}: not a plain .npy array: {err}") from err
            if arr.dtype not in (np.float16, np.float32):
                raise RecordsError(f"{path}: expected float16 or float32 features, found {arr.dtype}")
            out.append((path.stem, arr))
        return out

    # ------------------------------------------------------------------------------------------------ a sample
    def sample(self, src: SampleSource) -> tuple[dict[str, Any], int] | str:
        """Build the arrays of one sample: ``(fields, generated view count)``, or a reason it is skipped."""
        cfg, t, k, st = self.cfg, src.frame, src.keyframe, self.state
        key = f"{self.episode}/{t:06d}"
        ee_k, ee_t = st["ee_pose"][k], st["ee_pose"][t]
        g_k, g_t = int(st["gripper_open"][k]), int(st["gripper_open"][t])
        if self.has_action:
            if not np.all(np.isfinite(ee_k)):
                return f"{key}: no end-effector pose at its next keyframe {k}"
            if not np.all(np.isfinite(ee_t)):
                return f"{key}: no end-effector pose at the frame itself"
        t_views = [self.real_view(c, t) for c in self.cameras]
        k_views = [self.real_view(c, k) for c in self.cameras]
        candidates = self.augment.get(k, [])
        n_gen = min(cfg.generated_views, len(candidates))
        if n_gen:
            rng = np.random.default_rng(_seed(cfg.seed, self.episode, t, "generated_views"))
            chosen = np.sort(rng.choice(len(candidates), size=n_gen, replace=False))
            k_views += [self.aug_view(candidates[int(j)]) for j in chosen]
        fields: dict[str, Any] = {}
        if cfg.input == "points":
            try:
                P, C = self.points(t, _seed(cfg.seed, self.episode, t, "points"))
            except GeometryError as err:
                return f"{key}: no input point cloud: {err}"
            fields["points"] = P.astype(np.float16) if cfg.points_dtype == "float16" else P
            fields["colors"] = C
            n_points = len(P)
        else:
            n_points = 0
        for prefix, views in (("t", t_views), ("k", k_views)):
            fields[f"{prefix}.rgb"] = np.stack([v.rgb for v in views])
            fields[f"{prefix}.depth"] = np.stack([v.depth for v in views])
            fields[f"{prefix}.mask"] = np.stack([v.mask for v in views])
            fields[f"{prefix}.intrinsics"] = np.stack([v.K for v in views]).astype(np.float32)
            fields[f"{prefix}.t_base_cam"] = np.stack([v.T for v in views]).astype(np.float32)
        if self.has_action:
            fields["action.position"] = ee_k[:3].astype(np.float32)
            fields["action.quaternion"] = ee_k[3:7].astype(np.float32)
            fields["action.gripper_open"] = _gripper_value(g_k)
            fields["state.ee_pose"] = ee_t.astype(np.float32)
            fields["state.gripper_open"] = _gripper_value(g_t)
        feats = self.features(k)
        for name, arr in feats:
            fields[f"{FEATURE_PREFIX}{name}"] = arr
        meta = SampleMeta(
            key=key,
            episode=self.episode,
            frame=t,
            next_keyframe=k,
            t_ns=int(st["t_ns"][t]),
            next_keyframe_t_ns=int(st["t_ns"][k]),
            instruction=self.reader.manifest.instruction,
            input=cfg.input,
            input_cameras=self.input_cameras,
            cameras=self.cameras,
            resolution=cfg.resolution,
            depth_encoding=cfg.depth_encoding,
            depth_scale=cfg.depth_scale if cfg.depth_encoding == "uint16" else 1.0,
            num_points=n_points,
            t_views=[v.meta for v in t_views],
            k_views=[v.meta for v in k_views],
            generated=[v.meta.generated for v in k_views],
            features=[n for n, _ in feats],
            has_action=self.has_action,
            gripper_known=self.has_action and g_k in (0, 1),
            state_gripper_known=self.has_action and g_t in (0, 1),
        )
        fields = {"meta": meta.model_dump(mode="json"), **fields}
        return fields, sum(v.meta.generated or v.meta.origin == "warp" for v in k_views[len(self.cameras):])
