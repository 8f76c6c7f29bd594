"""``dynarend export DATASET --to lerobot --out DIR``: a LeRobot dataset (v3.0 layout, or v2.1), RGB-D + calibration.

Layout (LeRobot's own, as ``lerobot/datasets/utils.py`` of lerobot 0.4.4 names it)::

    v3.0: meta/info.json, meta/stats.json, meta/tasks.parquet (index: task, column task_index),
          meta/episodes/chunk-000/file-000.parquet, data/chunk-000/file-NNN.parquet (one per episode),
          videos/observation.images.<cam>/chunk-000/file-NNN.mp4
    v2.1: meta/info.json, meta/stats.json, meta/tasks.jsonl, meta/episodes.jsonl, meta/episodes_stats.jsonl,
          data/chunk-000/episode_NNNNNN.parquet, videos/chunk-000/observation.images.<cam>/episode_NNNNNN.mp4

Features (per frame; ``docs/lerobot.md`` has the whole mapping):

* LeRobot's: ``observation.state`` (joints + gripper; end-effector pose + gripper without joints),
  ``action`` (the next keyframe's end-effector pose xyz + quat xyzw + gripper, as the records and the trainer use
  it: a keyframe targets the following keyframe), ``observation.images.<cam>`` (video written with PyAV as
  LeRobot's ``encode_video_frames`` does; by default h264, yuv444p, g=2, crf=13 (:data:`DEFAULT_VIDEO`), not
  LeRobot's own default libsvtav1, yuv420p, g=2, crf=30 (:data:`LEROBOT_VIDEO`), which keeps 31 dB PSNR on the
  synthetic test episode where ours keeps >= 40 dB: ``docs/lerobot.md`` has the measurements), ``timestamp``,
  ``frame_index``, ``episode_index``, ``index``, ``task_index`` (one task per instruction).
* Beyond LeRobot (described in ``info.json``'s ``features[...]['info']``): ``action.joint_targets`` (the next
  frame's joint positions), ``observation.ee_pose``, ``observation.depth.<cam>`` (uint16 (H, W) in the parquet:
  lossless, metres = units * ``depth_scale_m``), ``observation.intrinsics.<cam>`` (3x3 K, float64),
  ``observation.T_base_cam.<cam>`` (4x4, float64, per frame: a moving camera's changes), ``keyframe`` (bool),
  ``next_keyframe`` and ``t_ns`` (the recording's time, int64).

``meta/stats.json`` is computed as lerobot 0.4.4's ``compute_stats.py`` does (per episode, then aggregated; min,
max, mean, std, count and the histogram quantiles q01..q99; images sampled, channel-first, divided by 255),
including its arithmetic: its image ``mean_of_squares`` is taken on uint8 values, which wrap, so its image ``std``
is not the pixels' standard deviation; we reproduce it so that the file equals what LeRobot writes. The 2-D
features (depth, intrinsics, poses) and the flags get no stats (nothing normalises them). Written under a temporary
name and renamed when complete (:func:`dynarend_data.io.atomic_output`), inside the output's writer lock.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import ExportError
from dynarend_data.export.common import ExportReport, episode_dirs, keyframes_of
from dynarend_data.io import locked_output
from dynarend_data.progress import track

__all__ = ["LEROBOT_VERSIONS", "aggregate_stats", "episode_stats", "export_lerobot", "feature_stats"]

LEROBOT_VERSIONS = ("3.0", "2.1")
CHUNKS_SIZE = 1000
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_BINS = 5000
#: Features LeRobot computes stats of that we write too (the 2-D extras and flags get none).
NO_STATS_PREFIXES = ("observation.depth.", "observation.intrinsics.", "observation.T_base_cam.")
NO_STATS = ("keyframe", "next_keyframe", "t_ns")


# ------------------------------------------------------------------------------------------------ statistics
def _histogram_quantiles(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, count: int) -> list[np.ndarray]:
    """LeRobot's ``RunningQuantileStats`` quantiles of one batch: 5000-bin histograms per column, interpolated."""
    out: list[list[float]] = [[] for _ in QUANTILES]
    for i in range(x.shape[1]):
        edges = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, QUANTILE_BINS + 1)
        hist, _ = np.histogram(x[:, i], bins=edges)
        cumsum = np.cumsum(np.zeros(QUANTILE_BINS) + hist)
        for j, q in enumerate(QUANTILES):
            target = q * count
            idx = int(np.searchsorted(cumsum, target))
            if idx == 0:
                v = edges[0]
            elif idx >= len(cumsum):
                v = edges[-1]
            else:
                before = cumsum[idx - 1]
                inside = cumsum[idx] - before
                step = edges[idx + 1] - edges[idx]
                v = edges[idx] if inside == 0 else edges[idx] + (target - before) / inside * step
            out[j].append(float(v))
    return [np.array(v) for v in out]


def feature_stats(values: np.ndarray, *, image: bool = False) -> dict[str, np.ndarray]:
    """Stats of one feature of one episode, as lerobot 0.4.4's ``get_feature_stats`` computes them.

    Args:
        values: (T,) or (T, D) for a vector feature; (N, C, H, W) uint8 sampled images when ``image``.
        image: per-channel stats over (0, 2, 3), shaped (C, 1, 1) and divided by 255 as LeRobot does.
    """
    arr = np.asarray(values)
    if image:
        n, c = arr.shape[0], arr.shape[1]
        x = arr.transpose(0, 2, 3, 1).reshape(-1, c)
    else:
        n = arr.shape[0]
        x = arr.reshape(-1, 1) if arr.ndim == 1 else arr
    x = x.reshape(-1, x.shape[-1])
    if x.shape[0] < 2:
        mean = np.mean(x, axis=0)
        stats = {"min": np.min(x, axis=0), "max": np.max(x, axis=0), "mean": mean, "std": np.std(x, axis=0)}
        stats.update({_qkey(q): mean.copy() for q in QUANTILES})
    else:
        mean = np.mean(x, axis=0)
        mean_sq = np.mean(x**2, axis=0)  # as LeRobot: in the array's dtype (uint8 images wrap)
        lo, hi = np.min(x, axis=0), np.max(x, axis=0)
        stats = {"min": lo.copy(), "max": hi.copy(), "mean": mean.copy(),
                 "std": np.sqrt(np.maximum(0, mean_sq - mean**2))}
        for q, v in zip(QUANTILES, _histogram_quantiles(x, lo, hi, x.shape[0])):
            stats[_qkey(q)] = v
    if image:
        stats = {k: v.reshape(-1, 1, 1) / 255.0 for k, v in stats.items()}
    elif arr.ndim == 1:
        stats = {k: v.reshape(1) for k, v in stats.items()}
    stats["count"] = np.array([n])
    return stats


def _qkey(q: float) -> str:
    return f"q{int(q * 100):02d}"


def aggregate_stats(per_episode: Sequence[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats from episode stats, as lerobot 0.4.4's ``aggregate_stats``.

    Count-weighted mean, variance and quantiles; min of mins, max of maxes.
    """
    out: dict[str, dict[str, np.ndarray]] = {}
    for key in sorted({k for s in per_episode for k in s}):
        fts = [s[key] for s in per_episode if key in s]
        means = np.stack([s["mean"] for s in fts])
        variances = np.stack([s["std"] ** 2 for s in fts])
        counts = np.stack([s["count"] for s in fts])
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, axis=-1)
        mean = (means * counts).sum(axis=0) / total
        var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg = {"min": np.min(np.stack([s["min"] for s in fts]), axis=0),
               "max": np.max(np.stack([s["max"] for s in fts]), axis=0),
               "mean": mean, "std": np.sqrt(var), "count": total}
        for q in QUANTILES:
            agg[_qkey(q)] = (np.stack([s[_qkey(q)] for s in fts]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def sample_indices(n: int) -> list[int]:
    """The frames LeRobot samples for image stats (``estimate_num_samples``: 100 to 10000, ``n ** 0.75``)."""
    lo = min(100, n)
    num = max(lo, min(int(n**0.75), 10_000))
    return [int(i) for i in np.round(np.linspace(0, n - 1, num)).astype(int)]


def _downsample(img: np.ndarray) -> np.ndarray:
    """LeRobot's ``auto_downsample_height_width`` of a (C, H, W) image (target 150, threshold 300)."""
    _, h, w = img.shape
    if max(w, h) < 300:
        return img
    f = int(w / 150) if w > h else int(h / 150)
    return img[:, ::f, ::f]


def episode_stats(columns: dict[str, np.ndarray], images: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Stats of one episode: every numeric column (``NO_STATS`` and the 2-D extras left out) and every camera."""
    stats = {k: feature_stats(v) for k, v in columns.items()
             if k not in NO_STATS and not k.startswith(NO_STATS_PREFIXES)}
    for key, rgb in images.items():
        idx = sample_indices(len(rgb))
        sampled = np.stack([_downsample(np.ascontiguousarray(rgb[i].transpose(2, 0, 1))) for i in idx])
        stats[key] = feature_stats(sampled, image=True)
    return stats


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ------------------------------------------------------------------------------------------------ video
#: The export's default video settings: the smallest of those measured (docs/lerobot.md) that keeps RGB PSNR >= 40 dB
#: frame for frame through LeRobot's own reader (41.0 dB at 1.2 kB per 64x48 frame on the synthetic test episode;
#: crf 14 keeps 40.3 dB, too close). Every yuv420p setting stops at 32-33 dB there, whatever the crf: chroma
#: subsampling, not the crf, loses the detail; LeRobot's ``encode_video_frames`` allows yuv444p with h264 only.
DEFAULT_VIDEO: dict[str, Any] = {"vcodec": "h264", "pix_fmt": "yuv444p", "crf": 13, "g": 2}
#: LeRobot's own default (lerobot 0.4.4 ``encode_video_frames``): ``--vcodec libsvtav1 --pix-fmt yuv420p --crf 30``.
LEROBOT_VIDEO: dict[str, Any] = {"vcodec": "libsvtav1", "pix_fmt": "yuv420p", "crf": 30, "g": 2}


def encode_video(path: Path, frames: np.ndarray, fps: int, *, vcodec: str = DEFAULT_VIDEO["vcodec"],
                 pix_fmt: str = DEFAULT_VIDEO["pix_fmt"], g: int | None = DEFAULT_VIDEO["g"],
                 crf: int | None = DEFAULT_VIDEO["crf"]) -> dict[str, Any]:
    """Encode (T, H, W, 3) uint8 RGB frames as LeRobot's ``encode_video_frames`` does; return its ``info`` dict."""
    try:
        import av
    except ImportError as err:
        raise ExportError("export --to lerobot needs PyAV: pip install 'dynarend-data[lerobot]'") from err
    options: dict[str, str] = {}
    if g is not None:
        options["g"] = str(g)
    if crf is not None:
        options["crf"] = str(crf)
    if vcodec == "libsvtav1":
        options["preset"] = "12"
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames.shape[1:3]
    try:
        with av.open(str(path), "w") as out:
            stream: Any = out.add_stream(vcodec, fps, options=options)
            stream.pix_fmt = pix_fmt
            stream.width, stream.height = w, h
            for f in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
    except (av.FFmpegError, ValueError) as err:
        raise ExportError(f"{path}: encoding {w}x{h} video with {vcodec} ({pix_fmt}) failed: {err}") from err
    return {"video.height": int(h), "video.width": int(w), "video.codec": _canonical(vcodec),
            "video.pix_fmt": pix_fmt, "video.is_depth_map": False, "video.fps": int(fps), "video.channels": 3,
            "has_audio": False}


def _canonical(vcodec: str) -> str:
    return {"libsvtav1": "av1", "libx264": "h264", "libx265": "hevc"}.get(vcodec, vcodec)


# ------------------------------------------------------------------------------------------------ episodes
def _episode_columns(reader: Any, kf: Any, fps: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """The per-frame numeric columns of one episode, and what the state holds.

    The global ``index``, ``episode_index`` and ``task_index`` are added by the caller.
    """
    st = reader.state()
    T = reader.frame_count
    ee = st["ee_pose"]
    if np.isnan(ee).all():
        raise ExportError(f"episode {reader.id!r}: no end-effector pose: a LeRobot action needs one (camera-only "
                          f"recordings can go through records, not LeRobot)")
    g = st["gripper_open"].astype(np.float32)
    g[(st["gripper_open"] != 0) & (st["gripper_open"] != 1)] = -1.0
    k = np.array([kf.target_of(t) for t in range(T)], dtype=np.int64)
    cols: dict[str, np.ndarray] = {}
    if "joint_pos" in st:
        jp = st["joint_pos"]
        cols["observation.state"] = np.concatenate([jp, g[:, None]], axis=1).astype(np.float32)
        cols["action.joint_targets"] = jp[np.minimum(np.arange(T) + 1, T - 1)].astype(np.float32)
        names = "joints"
    else:
        cols["observation.state"] = np.concatenate([ee, g[:, None]], axis=1).astype(np.float32)
        names = "ee_pose"
    cols["observation.ee_pose"] = ee.astype(np.float32)
    cols["action"] = np.concatenate([ee[k], g[k][:, None]], axis=1).astype(np.float32)
    cols["timestamp"] = (np.arange(T) / fps).astype(np.float32)
    cols["frame_index"] = np.arange(T, dtype=np.int64)
    flags = np.zeros(T, dtype=bool)
    flags[list(kf.keyframes)] = True
    cols["keyframe"] = flags
    cols["next_keyframe"] = k
    cols["t_ns"] = st["t_ns"].astype(np.int64)
    for cam in reader.cameras:
        cols[f"observation.intrinsics.{cam}"] = np.repeat(reader.intrinsics(cam).K[None].astype(np.float64), T, 0)
        cols[f"observation.T_base_cam.{cam}"] = np.stack([reader.T_base_cam(cam, i) for i in range(T)])
        if reader.manifest.cameras[cam].depth_key is not None:
            cols[f"observation.depth.{cam}"] = reader.depth_units(cam, slice(None)).astype(np.uint16)
    return cols, {"state": names}


def _features(reader: Any, cols: dict[str, np.ndarray], state_kind: str, video_info: dict[str, dict[str, Any]],
              version: str) -> dict[str, Any]:
    """``info.json``'s ``features`` for an episode's columns (the same for every episode of an export)."""
    joints = list(reader.manifest.robot.joint_names)
    pose = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    names: dict[str, Any] = {
        "observation.state": (joints if state_kind == "joints" else pose) + ["gripper_open"],
        "observation.ee_pose": pose,
        "action": [*pose, "gripper_open"],
        "action.joint_targets": joints,
    }
    feats: dict[str, Any] = {}
    for cam in reader.cameras:
        c = reader.manifest.cameras[cam].calibration
        info = dict(video_info[cam])
        feats[f"observation.images.{cam}"] = {"dtype": "video", "shape": [c.height, c.width, 3],
                                              "names": ["height", "width", "channels"], "info": info}
    desc = {
        "observation.state": "joint positions (rad) + gripper (1 open, 0 closed, -1 unknown) at the frame",
        "observation.ee_pose": "end-effector pose in the robot base at the frame: xyz (m) + quaternion xyzw",
        "action": "the next keyframe's end-effector pose (xyz + quat xyzw, base frame) + gripper; a keyframe targets "
                  "the following keyframe (dynarend records' action)",
        "action.joint_targets": "the next frame's joint positions (rad); the last frame repeats its own",
        "keyframe": "true at the keyframes of keyframes.json",
        "next_keyframe": "frame index of the keyframe the action belongs to",
        "t_ns": "the recording's time of the frame, integer nanoseconds (timestamp is frame_index / fps)",
    }
    for key, arr in cols.items():
        shape = [1] if arr.ndim == 1 else list(arr.shape[1:])
        ft: dict[str, Any] = {"dtype": str(arr.dtype), "shape": shape, "names": names.get(key)}
        if key in desc:
            ft["info"] = {"dynarend.description": desc[key]}
        cam = key.split(".", 2)[-1]
        if key.startswith("observation.depth."):
            m = reader.manifest.cameras[cam]
            ft["names"] = ["height", "width"]
            ft["info"] = {"dynarend.description": "z-depth registered to observation.images." + cam + ", lossless",
                          "depth_scale_m": m.depth_scale, "unit": "metres = value * depth_scale_m",
                          "invalid": 0, "camera": cam}
        elif key.startswith("observation.intrinsics."):
            c = reader.manifest.cameras[cam].calibration
            ft["names"] = ["row", "col"]
            ft["info"] = {"dynarend.description": "pinhole K of observation.images." + cam + " (OpenCV, pixel "
                          "centres at integers)", "width": c.width, "height": c.height,
                          "distortion_model": c.distortion_model, "D": list(c.D), "camera": cam}
        elif key.startswith("observation.T_base_cam."):
            ft["names"] = ["row", "col"]
            ft["info"] = {"dynarend.description": "maps camera (OpenCV: x right, y down, z forward) coordinates "
                          "into the robot base", "moving": reader.manifest.cameras[cam].poses_key is not None,
                          "camera": cam}
        feats[key] = ft
    for key in ("episode_index", "index", "task_index"):
        feats[key] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def _arrow_table(cols: dict[str, np.ndarray]) -> Any:
    """A pyarrow table of the columns: scalars as values, vectors as fixed-size lists, 2-D as lists of lists."""
    import pyarrow as pa

    arrays, names = [], []
    for key, arr in cols.items():
        if arr.ndim == 1:
            a = pa.array(arr)
        elif arr.ndim == 2:
            a = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[1])
        else:
            inner = pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), arr.shape[2])
            a = pa.FixedSizeListArray.from_arrays(inner, arr.shape[1])
        arrays.append(a)
        names.append(key)
    return pa.Table.from_arrays(arrays, names=names)


def _write_parquet(table: Any, path: Path) -> None:
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


@locked_output("out", "dynarend export", inputs=("dataset",))
def export_lerobot(dataset: Path, out: Path, *, episode: str | None = None, version: str = "3.0",
                   fps: int | None = None, vcodec: str = DEFAULT_VIDEO["vcodec"],
                   pix_fmt: str = DEFAULT_VIDEO["pix_fmt"], crf: int | None = DEFAULT_VIDEO["crf"],
                   g: int | None = DEFAULT_VIDEO["g"], robot_type: str | None = None,
                   overwrite: bool = False) -> ExportReport:
    """Write the keyframed ``dataset`` (every episode, or ``episode``) as one LeRobot dataset folder ``out``.

    Args:
        dataset: a dataset folder (``dataset.json``) whose episodes have ``keyframes.json``.
        out: the LeRobot dataset folder to write (its root: ``meta/``, ``data/``, ``videos/``).
        episode: only this episode.
        version: ``"3.0"`` (LeRobot's current layout) or ``"2.1"``.
        fps: the frame rate written (LeRobot's is an integer; timestamps are ``frame_index / fps``); default the
            episodes' rate, rounded; the episodes must agree.
        vcodec: ``h264`` (default, :data:`DEFAULT_VIDEO`), ``libsvtav1`` (LeRobot's default, :data:`LEROBOT_VIDEO`),
            ``libx264`` or ``libx265`` / ``hevc``.
        pix_fmt: ``yuv444p`` (default; h264 only, as LeRobot allows) or ``yuv420p`` (LeRobot's default).
        crf: constant rate factor (default 13: >= 40 dB PSNR; LeRobot's default 30; lower is closer to the
            recording).
        g: group of pictures (LeRobot's default 2).
        robot_type: ``info.json``'s ``robot_type``.
        overwrite: replace an existing ``out`` that dynarend wrote.
    """
    from dynarend_data import __version__
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.formats import KeyframesManifest
    from dynarend_data.io import atomic_output

    if version not in LEROBOT_VERSIONS:
        raise ExportError(f"--lerobot-version: expected one of {', '.join(LEROBOT_VERSIONS)}, found {version!r}")
    if pix_fmt == "yuv444p" and vcodec not in ("h264", "libx264"):
        raise ExportError(f"--pix-fmt yuv444p: LeRobot allows it with h264 only, found --vcodec {vcodec} (LeRobot's "
                          f"encode_video_frames would switch to yuv420p): pass --pix-fmt yuv420p")
    out = Path(out)
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists: pass --overwrite or choose another --out")
    try:
        import pyarrow  # noqa: F401
    except ImportError as err:
        raise ExportError("export --to lerobot needs pyarrow: pip install 'dynarend-data[lerobot]'") from err
    eps = episode_dirs(dataset, episode)
    readers = [EpisodeReader(e) for e in eps]
    rates = {round(r.manifest.frame_rate_hz) for r in readers}
    if fps is None:
        if len(rates) != 1:
            raise ExportError(f"{dataset}: episodes at different rates ({sorted(rates)} Hz): LeRobot has one fps "
                              f"per dataset; pass --fps")
        fps = rates.pop()
    if fps < 1:
        raise ExportError(f"--fps: expected a positive integer, found {fps}")
    cams = readers[0].cameras
    for r in readers[1:]:
        if r.cameras != cams:
            raise ExportError(f"episode {r.id!r}: cameras {r.cameras}, but episode {readers[0].id!r} has {cams}: a "
                              f"LeRobot dataset has one feature set")
    report = ExportReport(out=out)
    tasks: dict[str, int] = {}
    ep_rows: list[dict[str, Any]] = []
    ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
    features: dict[str, Any] | None = None
    index = 0
    with atomic_output(out, overwrite=overwrite, is_dir=True) as tmp:
        for e, (ep, reader) in enumerate(track(list(zip(eps, readers)), "exporting LeRobot")):
            keyframes_of(ep)  # the error naming `dynarend keyframe` when missing
            kf = KeyframesManifest.load(ep / KeyframesManifest.FILENAME)
            cols, kinds = _episode_columns(reader, kf, fps)
            T = reader.frame_count
            task = reader.manifest.instruction
            tasks.setdefault(task, len(tasks))
            cols["episode_index"] = np.full(T, e, dtype=np.int64)
            cols["index"] = np.arange(index, index + T, dtype=np.int64)
            cols["task_index"] = np.full(T, tasks[task], dtype=np.int64)
            chunk, file = e // CHUNKS_SIZE, e % CHUNKS_SIZE
            images = {f"observation.images.{c}": reader.rgb(c, slice(None)) for c in cams}
            video_info: dict[str, dict[str, Any]] = {}
            row: dict[str, Any] = {"episode_index": e, "tasks": [task], "length": T}
            for c in cams:
                key = f"observation.images.{c}"
                if version == "3.0":
                    vpath = tmp / "videos" / key / f"chunk-{chunk:03d}" / f"file-{file:03d}.mp4"
                else:
                    vpath = tmp / "videos" / f"chunk-{chunk:03d}" / key / f"episode_{e:06d}.mp4"
                video_info[c] = encode_video(vpath, images[key], fps, vcodec=vcodec, pix_fmt=pix_fmt, g=g, crf=crf)
                report.files.append(out / vpath.relative_to(tmp))
                report.images += T
                if version == "3.0":
                    row.update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                                f"videos/{key}/from_timestamp": 0.0, f"videos/{key}/to_timestamp": T / fps})
            feats = _features(reader, cols, kinds["state"], video_info, version)
            if features is None:
                features = feats
            elif {k: (v["dtype"], v["shape"]) for k, v in feats.items()} != {
                    k: (v["dtype"], v["shape"]) for k, v in features.items()}:
                raise ExportError(f"episode {reader.id!r}: its features (joints, cameras, image sizes) differ from "
                                  f"episode {readers[0].id!r}'s: a LeRobot dataset has one feature set")
            stats = episode_stats(cols, images)
            ep_stats.append(stats)
            order = ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
                     "task_index"]
            cols = {k: cols[k] for k in order + [k for k in cols if k not in order]}
            if version == "3.0":
                dpath = tmp / "data" / f"chunk-{chunk:03d}" / f"file-{file:03d}.parquet"
                row.update({"data/chunk_index": chunk, "data/file_index": file, "dataset_from_index": index,
                            "dataset_to_index": index + T, "meta/episodes/chunk_index": 0,
                            "meta/episodes/file_index": 0})
                for k, s in stats.items():
                    for name, v in s.items():
                        row[f"stats/{k}/{name}"] = np.asarray(v).reshape(-1).tolist()
            else:
                dpath = tmp / "data" / f"chunk-{chunk:03d}" / f"episode_{e:06d}.parquet"
            _write_parquet(_arrow_table(cols), dpath)
            report.files.append(out / dpath.relative_to(tmp))
            ep_rows.append(row)
            report.episodes.append(reader.id)
            index += T
        assert features is not None
        _write_meta(tmp, version, features, tasks, ep_rows, ep_stats, fps=fps, frames=index, robot_type=robot_type,
                    extra={"dynarend": {"version": __version__, "source": str(Path(dataset).resolve()),
                                        "episodes": report.episodes, "cameras": cams,
                                        "joint_names": list(readers[0].manifest.robot.joint_names),
                                        "video": {"vcodec": vcodec, "pix_fmt": pix_fmt, "crf": crf, "g": g}}})
    report.files += [out / "meta" / "info.json", out / "meta" / "stats.json"]
    return report


def _write_meta(root: Path, version: str, features: dict[str, Any], tasks: dict[str, int],
                rows: list[dict[str, Any]], stats: list[dict[str, dict[str, np.ndarray]]], *, fps: int, frames: int,
                robot_type: str | None, extra: dict[str, Any]) -> None:
    """``meta/``: info.json, stats.json, the tasks and the episodes, in ``version``'s layout."""
    import pyarrow as pa

    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    n = len(rows)
    info: dict[str, Any] = {
        "codebase_version": f"v{version}", "robot_type": robot_type, "total_episodes": n, "total_frames": frames,
        "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE, "fps": fps, "splits": {"train": f"0:{n}"},
    }
    if version == "3.0":
        info.update({"data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
                     "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                     "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"})
    else:
        n_videos = sum(1 for f in features.values() if f["dtype"] == "video")
        info.update({"total_chunks": (n - 1) // CHUNKS_SIZE + 1, "total_videos": n * n_videos,
                     "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                     "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"})
    info["features"] = features
    info.update(extra)
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(_jsonable(aggregate_stats(stats)), indent=4))
    if version == "3.0":
        names = sorted(tasks, key=lambda t: tasks[t])
        table = pa.table({"task_index": pa.array([tasks[t] for t in names], pa.int64()),
                          "__index_level_0__": pa.array(names, pa.string())})
        table = table.replace_schema_metadata({"pandas": json.dumps({
            "index_columns": ["__index_level_0__"], "column_indexes": [], "pandas_version": "2.2.0",
            "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                         "numpy_type": "int64", "metadata": None},
                        {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                         "numpy_type": "object", "metadata": None}]})})
        _write_parquet(table, meta / "tasks.parquet")
        _write_parquet(pa.Table.from_pylist(rows), meta / "episodes" / "chunk-000" / "file-000.parquet")
    else:
        with open(meta / "tasks.jsonl", "w") as f:
            for t, i in sorted(tasks.items(), key=lambda x: x[1]):
                f.write(json.dumps({"task_index": i, "task": t}) + "\n")
        with open(meta / "episodes.jsonl", "w") as f:
            for r in rows:
                f.write(json.dumps({"episode_index": r["episode_index"], "tasks": r["tasks"],
                                    "length": r["length"]}) + "\n")
        with open(meta / "episodes_stats.jsonl", "w") as f:
            for i, s in enumerate(stats):
                f.write(json.dumps({"episode_index": i, "stats": _jsonable(s)}) + "\n")
