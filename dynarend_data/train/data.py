"""Training data: records samples -> SE(3)-augmented, ray-sampled, collated batches, in an exactly resumable order.

**Order.** :class:`BatchStream` takes the records reader's epoch order (a function of seed and epoch only), keeps
the training positions (held-out ones removed), gives position ``i`` to rank ``i % world``, cuts each rank's list
into whole batches (the same count on every rank, the remainder dropped) and gives batch ``b`` to DataLoader worker
``b % num_workers``; PyTorch yields workers' batches in turn, so the loader yields batches ``0, 1, 2, ...`` in order
whatever the number of workers, and a run resumes at ``(epoch, batch)`` exactly.

**Randomness.** Every random choice of a sample (augmentation, target views, pixels) comes from
``numpy.random.default_rng([seed, epoch, g])`` with ``g`` its records index: the same on any worker or rank.

**Augmentation** (both phases, as the paper): a rotation about z by ``U(-r, r)`` about the workspace centre and a
translation ``U(-t, t)`` per axis, applied to points, camera poses (``T_base_cam' = T_aug T_base_cam``) and the
action; drawn again (up to 10 times, else none) while the action position would leave the workspace (PerAct/RVT).

**Robots of every kind.** A sample without an action (a camera-only episode, ``meta.has_action`` false) gives
only the pretraining arrays (its SE(3) augmentation is not constrained by an action); the fine-tuning phase leaves
such samples out (:func:`~dynarend_data.train.loop.train`). An unknown gripper state (``-1`` in the records) gives
``gripper_known = False``, which masks the sample out of the gripper loss, and a proprioceptive input of 0 (open
is +1, closed -1).

**Rays.** One target view at t and one at the next keyframe (any of the real and generated views) per sample;
``rays_per_view`` pixels drawn with replacement among the pixels with valid depth whose point lies inside the
workspace box; rays are ``o = t_base_cam``, ``d = R K^-1 [u, v, 1]`` (so the ray parameter is z-depth).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset

from dynarend_data.errors import TrainError
from dynarend_data.records.reader import RecordsDataset

__all__ = ["ACTION_FIELDS", "CACHE_BYTES", "FIELDS", "BatchStream", "PrepConfig", "SampleCache", "collate",
           "prepare_sample", "sample_nbytes", "se3_augmentation", "view_rays"]

#: Members every training sample needs (both phases).
FIELDS = ("points", "colors", "t.rgb", "t.depth", "t.mask", "t.intrinsics", "t.t_base_cam", "k.rgb", "k.depth",
          "k.mask", "k.intrinsics", "k.t_base_cam")
#: Members of a sample with an action (``meta.has_action``); camera-only samples lack them and are pretraining only.
ACTION_FIELDS = ("action.position", "action.quaternion", "action.gripper_open")


@dataclass(frozen=True)
class PrepConfig:
    """What :func:`prepare_sample` does: workspace, phase, rays, augmentation, rotation bins, seed."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    phase: str
    rays_per_view: int
    augment: bool
    aug_translation: float
    aug_rotation_deg: float
    rotation_bin_deg: float
    seed: int
    semantic: bool = False


def se3_augmentation(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, max_t: float, max_rot_deg: float,
                     action_pos: np.ndarray | None = None, tries: int = 10) -> np.ndarray:
    """A random ``T_aug (4, 4)``: rotation about z through the workspace centre, then a translation.

    Redrawn while ``action_pos`` would leave the box; identity after ``tries`` failures.
    """
    c = (lo + hi) / 2.0
    for _ in range(tries):
        th = np.radians(rng.uniform(-max_rot_deg, max_rot_deg))
        t = rng.uniform(-max_t, max_t, size=3)
        R = np.array([[np.cos(th), -np.sin(th), 0.0], [np.sin(th), np.cos(th), 0.0], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ c + t
        if action_pos is None:
            return T
        p = T[:3, :3] @ action_pos + T[:3, 3]
        if np.all(p >= lo) and np.all(p < hi):
            return T
    return np.eye(4)


def view_rays(K: np.ndarray, T_base_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays ``(R, 3)`` origins and directions (unit camera z) of pixels ``uv (R, 2)`` (u = column)."""
    pix = np.concatenate([uv.astype(np.float64), np.ones((len(uv), 1))], axis=1)
    d_cam = pix @ np.linalg.inv(K.astype(np.float64)).T
    dirs = d_cam @ T_base_cam[:3, :3].astype(np.float64).T
    origins = np.broadcast_to(T_base_cam[:3, 3], dirs.shape)
    return origins.astype(np.float32), dirs.astype(np.float32)


def _valid_pixels(depth: np.ndarray, mask: np.ndarray, K: np.ndarray, T: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray) -> np.ndarray:
    """``(H, W) bool``: valid depth whose back-projected point lies inside the box."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    o, d = view_rays(K, T, uv)
    p = o + d * depth.reshape(-1, 1)
    inside = np.all((p >= lo) & (p < hi), axis=1).reshape(H, W)
    return (mask > 0) & (depth > 0) & inside


def _sample_view(rng: np.random.Generator, s: dict[str, Any], prefix: str, v: int, T_aug: np.ndarray, n: int,
                 lo: np.ndarray, hi: np.ndarray) -> dict[str, np.ndarray]:
    rgb, depth, mask = s[f"{prefix}.rgb"][v], s[f"{prefix}.depth"][v], s[f"{prefix}.mask"][v]
    K = s[f"{prefix}.intrinsics"][v].astype(np.float64)
    T = T_aug @ s[f"{prefix}.t_base_cam"][v].astype(np.float64)
    ok = _valid_pixels(depth, mask, K, T, lo, hi)
    flat = np.flatnonzero(ok.ravel())
    W = depth.shape[1]
    if len(flat):
        pick = flat[rng.integers(0, len(flat), size=n)]
        valid = np.ones(n, bool)
    else:
        pick = rng.integers(0, depth.size, size=n)
        valid = np.zeros(n, bool)
    uv = np.stack([pick % W, pick // W], axis=1)
    o, d = view_rays(K, T, uv)
    return {"origins": o, "dirs": d, "rgb": rgb.reshape(-1, 3)[pick].astype(np.float32) / 255.0,
            "depth": depth.reshape(-1)[pick].astype(np.float32), "valid": valid, "uv": uv, "view": np.int64(v)}


def prepare_sample(s: dict[str, Any], cfg: PrepConfig, epoch: int) -> dict[str, Any]:
    """One records sample (numpy, depth in metres) -> the arrays of one batch row (see :func:`collate`)."""
    from dynarend_data.model.action import quat_to_bins

    g = int(s["__index__"])
    rng = np.random.default_rng([cfg.seed, epoch, g])
    lo, hi = np.asarray(cfg.lo), np.asarray(cfg.hi)
    if "points" not in s:
        raise TrainError(f"{s.get('__shard__')}: sample {s.get('__key__')}: no 'points' (records built with "
                         f"input = 'views'; the trainer needs input = 'points')")
    has_action = "action.position" in s  # false for camera-only samples (the fine-tuning loop leaves them out)
    pos = s["action.position"].astype(np.float64) if has_action else None
    T_aug = se3_augmentation(rng, lo, hi, cfg.aug_translation, cfg.aug_rotation_deg, pos) if cfg.augment \
        else np.eye(4)
    pts = s["points"].astype(np.float64) @ T_aug[:3, :3].T + T_aug[:3, 3]
    out: dict[str, Any] = {
        "points": pts.astype(np.float32), "colors": s["colors"].astype(np.float32) / 255.0,
        "instruction": str(s["meta"]["instruction"]), "index": g, "key": s["__key__"],
    }
    from dynarend_data.geometry.se3 import matrix_to_quat_xyzw, quat_xyzw_to_matrix

    out["has_action"] = np.bool_(has_action)
    if pos is not None:
        R_act = T_aug[:3, :3] @ quat_xyzw_to_matrix(s["action.quaternion"].astype(np.float64))
        quat = matrix_to_quat_xyzw(R_act)
        out["action_pos"] = (T_aug[:3, :3] @ pos + T_aug[:3, 3]).astype(np.float32)
        out["action_quat"] = quat.astype(np.float32)
        out["rot_bins"] = quat_to_bins(quat, cfg.rotation_bin_deg)
        g_k = float(s["action.gripper_open"].reshape(-1)[0])  # 1 open, 0 closed, -1 unknown
        out["gripper"] = np.int64(g_k > 0.5)
        out["gripper_known"] = np.bool_(g_k >= 0.0)
    if "state.gripper_open" in s or not has_action:  # ``proprio = gripper``: open +1, closed -1, unknown 0
        g_t = float(s["state.gripper_open"].reshape(-1)[0]) if "state.gripper_open" in s else -1.0
        out["proprio"] = np.array([0.0 if g_t < 0 else 1.0 if g_t > 0.5 else -1.0], np.float32)
    if cfg.phase == "pretrain":
        vt = int(rng.integers(0, s["t.rgb"].shape[0]))
        vk = int(rng.integers(0, s["k.rgb"].shape[0]))
        t = _sample_view(rng, s, "t", vt, T_aug, cfg.rays_per_view, lo, hi)
        k = _sample_view(rng, s, "k", vk, T_aug, cfg.rays_per_view, lo, hi)
        for name, d in (("t", t), ("k", k)):
            for f in ("origins", "dirs", "rgb", "depth", "valid"):
                out[f"{name}_{f}"] = d[f]
        if cfg.semantic:
            feats = [key for key in s if key.startswith("k.features.")]
            if feats:
                fm = np.asarray(s[sorted(feats)[0]], dtype=np.float32)  # (V, h, w, C')
                R = s["k.rgb"].shape[1]
                h, w = fm.shape[1], fm.shape[2]
                fu = np.clip(np.round((k["uv"][:, 0] + 0.5) * w / R - 0.5), 0, w - 1).astype(int)
                fv = np.clip(np.round((k["uv"][:, 1] + 0.5) * h / R - 0.5), 0, h - 1).astype(int)
                out["k_sem"] = fm[vk, fv, fu]
                out["k_sem_valid"] = k["valid"].copy()
    return out


def collate(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack rows into a batch.

    Points are padded to the largest cloud (``point_valid`` says which are real); arrays become tensors;
    ``instruction`` and ``key`` are lists.
    """
    B = len(rows)
    n = max(len(r["points"]) for r in rows)
    pts = np.zeros((B, n, 3), np.float32)
    cols = np.zeros((B, n, 3), np.float32)
    valid = np.zeros((B, n), bool)
    for i, r in enumerate(rows):
        m = len(r["points"])
        pts[i, :m], cols[i, :m], valid[i, :m] = r["points"], r["colors"], True
    out: dict[str, Any] = {"points": torch.from_numpy(pts), "colors": torch.from_numpy(cols),
                           "point_valid": torch.from_numpy(valid), "instruction": [r["instruction"] for r in rows],
                           "key": [r["key"] for r in rows], "index": torch.tensor([r["index"] for r in rows])}
    for k in rows[0]:
        if k in out or k in ("instruction", "key", "index"):
            continue
        if all(k in r for r in rows):
            out[k] = torch.from_numpy(np.stack([np.asarray(r[k]) for r in rows]))
    return out


#: Decoded samples are kept in memory (:class:`SampleCache`) when the training set's estimate is below this.
CACHE_BYTES = 2 << 30


def sample_nbytes(s: dict[str, Any]) -> int:
    """Bytes the arrays of one decoded sample hold (what caching it costs)."""
    return sum(int(v.nbytes) for v in s.values() if isinstance(v, np.ndarray))


class SampleCache:
    """Decoded records samples by records index ``g``, kept across epochs (each sample is read and decoded once).

    The samples are the reader's own dicts; :func:`prepare_sample` only reads them. In DataLoader workers each worker
    process fills its own copy, which ends with the epoch: the cache pays off in the main process
    (``num_workers = 0``, the default).
    """

    def __init__(self) -> None:
        self.samples: dict[int, dict[str, Any]] = {}

    @staticmethod
    def fits(first: dict[str, Any], n: int, budget: int = CACHE_BYTES) -> bool:
        """Whether ``n`` samples the size of ``first`` fit in ``budget`` bytes."""
        return sample_nbytes(first) * n <= budget

    def read(self, records: RecordsDataset, positions: np.ndarray) -> list[dict[str, Any]]:
        """The samples at records indices ``positions``, in that order (the missing ones read and kept)."""
        missing = [int(g) for g in positions if int(g) not in self.samples]
        if missing:
            for g, s in zip(missing, records.iter_positions(missing), strict=True):
                self.samples[g] = s
        return [self.samples[int(g)] for g in positions]


class BatchStream(IterableDataset):
    """Collated training batches ``(epoch, batch_index, batch)`` of one epoch, from ``start_batch`` on.

    Args:
        records: the records reader (numpy decode, depth in metres).
        positions: the training positions (records indices ``g``) to draw from.
        prep: what to do with each sample.
        batch_size: samples per batch and rank.
        epoch: the epoch (shuffled order and per-sample randomness).
        start_batch: first batch to yield (resume).
        rank: this process's rank. world: the world size.
        cache: decoded samples kept across epochs (None: every sample is read and decoded each time).
    """

    def __init__(self, records: RecordsDataset, positions: np.ndarray, prep: PrepConfig, *, batch_size: int,
                 epoch: int, start_batch: int = 0, rank: int = 0, world: int = 1,
                 cache: SampleCache | None = None) -> None:
        super().__init__()
        self.records = records
        self.cache = cache
        self.allowed = np.zeros(records.total_samples, bool)
        self.allowed[positions] = True
        self.prep = prep
        self.batch_size = batch_size
        self.epoch = epoch
        self.start_batch = start_batch
        self.rank = rank
        self.world = world

    def batches_per_epoch(self) -> int:
        """Whole batches per rank and epoch (the same on every rank)."""
        return int(self.allowed.sum()) // (self.batch_size * self.world)

    def _batches(self) -> list[np.ndarray]:
        self.records.set_epoch(self.epoch)
        order = self.records.epoch_order()
        order = order[self.allowed[order]]
        nb = self.batches_per_epoch()
        mine = order[: nb * self.batch_size * self.world][self.rank :: self.world]
        return [mine[b * self.batch_size : (b + 1) * self.batch_size] for b in range(nb)]

    def __iter__(self) -> Iterator[tuple[int, int, dict[str, Any]]]:
        """Yield this worker's batches (``b % num_workers == worker``) in order."""
        info = torch.utils.data.get_worker_info()
        worker, workers = (0, 1) if info is None else (info.id, info.num_workers)
        for b, pos in enumerate(self._batches()):
            if b < self.start_batch or (b - self.start_batch) % workers != worker:
                continue
            samples = self.cache.read(self.records, pos) if self.cache is not None else \
                self.records.iter_positions(pos)
            rows = [prepare_sample(s, self.prep, self.epoch) for s in samples]
            yield self.epoch, b, collate(rows)
