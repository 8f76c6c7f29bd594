"""Quality and speed of the built-in generators and depth estimators against the synthetic ground truth.

A synthetic episode (seed 3, 320x240, 3 s) is ingested, keyframed and warped (``--trajectories`` x ``--frames`` views
of 256x256 per keyframe, the paper's 25 frames by default). Every generator / depth estimator then completes the
same warped views, and each view is compared with the exact render of the scene at its pose
(``SyntheticEpisode.render``):

* PSNR (RGB, 8-bit) on the hole pixels (``mask`` False), on the holes inside the workspace box (disocclusions and
  gaps of the fused cloud, what a generator can know from the scene; the other holes are the scene outside the
  workspace crop), and on all pixels;
* depth AbsRel ``mean(|d - d*| / d*)`` over the pixels with true depth: all, holes, holes inside the workspace;
* throughput in views/s of ``generate`` / ``estimate`` alone (inputs loaded before the clock starts).

The baseline beside every figure is ``none`` (the warped views, holes black) and, for depth, the warped depth with
holes at 0 (AbsRel 1 on the holes). ``--model-dirs`` adds learned plugins with real weights
(``diffusers-inpaint=DIR``, ``depth-anything-v2=DIR``); without them those rows are skipped with the reason.
Run: .venv/bin/python benchmarks/bench_generators.py [--trajectories 2] [--frames 25] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def build_dataset(root: Path, trajectories: int, frames: int) -> tuple[Path, Any]:
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode
    from dynarend_data.synthetic.run import synthesize

    cfg = SynthConfig(seed=3, duration_s=3.0, width=320, height=240, camera_rate_hz=10.0, robot_rate_hz=50.0)
    rec = synthesize([cfg], root / "rec", "mcap").episodes[0].recording
    run_ingest(IngestConfig(), [rec], root / "ds")
    run_keyframes(KeyframeConfig(), root / "ds")
    run_augment(AugmentConfig(trajectories=trajectories, frames=frames, seed=1), root / "ds")
    return root / "ds", generate_episode(cfg)


def load_views(ds: Path, ep: Any) -> list[dict[str, Any]]:
    """Every trajectory: warped views, reference image, ground-truth RGB / depth / in-workspace mask per view."""
    from dynarend_data.augment.generators.base import WarpedTrajectory
    from dynarend_data.augment.stage import AugmentConfig, _reference_image, _render_intrinsics
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.formats import AugmentTrajectory
    from dynarend_data.geometry.cameras import CameraIntrinsics

    ws = AugmentConfig().workspace
    reader = EpisodeReader(next((ds / "episodes").iterdir()))
    out = []
    for poses in sorted((ds / "augment" / reader.id).glob("*/*/poses.json")):
        meta = AugmentTrajectory.load(poses)
        warped = WarpedTrajectory.load(poses.parent)
        H, W = warped.size
        K = CameraIntrinsics.from_K(np.array(meta.calibration.K), W, H)
        t_ns = int(reader.state()["t_ns"][meta.keyframe])
        rays = K.pixel_rays()
        gt_rgb, gt_depth, in_ws = [], [], []
        for T in warped.poses:
            truth = ep.render(K, T, t_ns)
            pts = (rays * truth.depth_m[..., None]).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
            gt_rgb.append(truth.rgb)
            gt_depth.append(truth.depth_m)
            in_ws.append(ws.contains(pts).reshape(H, W) & (truth.depth_m > 0))
        crop = _render_intrinsics(reader, meta.base_camera, H)[1]
        out.append({"warped": warped, "reference": _reference_image(reader, meta.base_camera, meta.keyframe, crop),
                    "rgb": np.stack(gt_rgb), "depth": np.stack(gt_depth), "in_ws": np.stack(in_ws)})
    return out


def psnr(a: np.ndarray, b: np.ndarray, sel: np.ndarray) -> float:
    mse = float(np.mean((a[sel].astype(np.float64) - b[sel].astype(np.float64)) ** 2))
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def absrel(d: np.ndarray, gt: np.ndarray, sel: np.ndarray) -> float:
    s = sel & (gt > 0)
    return float(np.mean(np.abs(d[s] - gt[s]) / gt[s]))


def run_generator(name: str, args: dict[str, Any], views: list[dict[str, Any]]) -> tuple[list[np.ndarray], float]:
    from dynarend_data.plugins import get_generator

    gen = get_generator(name, **args)
    t0 = time.perf_counter()
    outs = [gen.generate(v["reference"], v["warped"]) for v in views]
    return outs, time.perf_counter() - t0


def run_depth(name: str, args: dict[str, Any], views: list[dict[str, Any]],
              images: list[np.ndarray]) -> tuple[list[np.ndarray], float]:
    from dynarend_data.augment.depth.base import as_estimate
    from dynarend_data.plugins import get_depth_estimator

    est = get_depth_estimator(name, **args)
    t0 = time.perf_counter()
    outs = [est.estimate(img, v["warped"].depth, v["warped"].mask) for img, v in zip(images, views)]
    dt = time.perf_counter() - t0
    return [as_estimate(o, v["warped"].depth.shape, name).depth for o, v in zip(outs, views)], dt


def tiny_models(root: Path) -> dict[str, str]:
    """Tiny randomly initialised checkpoints of the learned built-ins (their plumbing's speed, not the models')."""
    import sys

    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "plugins"))
    import conftest as tiny  # the test suite's tiny models

    torch.manual_seed(0)
    out = {}
    for name, fixture in (("diffusers-inpaint", tiny.tiny_sd_inpaint_dir), ("depth-anything-v2",
                          tiny.tiny_depth_anything_dir), ("dinov2", tiny.tiny_dinov2_dir)):
        factory = root / name

        class _F:
            def mktemp(self, _: str, f: Path = factory) -> Path:
                f.mkdir(parents=True)
                return f

        out[name] = str(fixture.__wrapped__(_F()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trajectories", type=int, default=2)
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--threads", type=int, default=None, help="torch / OpenCV threads")
    ap.add_argument("--model-dirs", nargs="*", default=[], metavar="PLUGIN=DIR",
                    help="real weights: diffusers-inpaint=DIR, depth-anything-v2=DIR")
    ap.add_argument("--tiny", action="store_true",
                    help="also time the learned built-ins with tiny random models (their wrappers' overhead)")
    args = ap.parse_args()
    if args.threads:
        import cv2
        import torch

        torch.set_num_threads(args.threads)
        cv2.setNumThreads(args.threads)
    models = dict(m.split("=", 1) for m in args.model_dirs)
    root = Path(tempfile.mkdtemp(prefix="bench_generators."))
    try:
        t0 = time.perf_counter()
        ds, ep = build_dataset(root, args.trajectories, args.frames)
        views = load_views(ds, ep)
        n_views = sum(v["warped"].frames for v in views)
        print(f"machine: {platform.processor() or platform.machine()}, {platform.python_version()}; "
              f"{len(views)} trajectories, {n_views} views of 256x256 (set-up {time.perf_counter() - t0:.1f} s)")
        hole = [~v["warped"].mask for v in views]
        print(f"hole pixels: {np.mean(np.concatenate([h.ravel() for h in hole])):.3f} of all, "
              f"{np.mean(np.concatenate([(h & v['in_ws']).ravel() for h, v in zip(hole, views)])):.3f} inside "
              f"the workspace")
        gens: list[tuple[str, str, dict[str, Any]]] = [
            ("none", "none", {}), ("opencv-inpaint telea r3", "opencv-inpaint", {}),
            ("opencv-inpaint ns r3", "opencv-inpaint", {"method": "ns"}),
            ("opencv-inpaint telea r3 dilate1", "opencv-inpaint", {"dilate": 1}),
        ]
        if "diffusers-inpaint" in models:
            gens.append(("diffusers-inpaint", "diffusers-inpaint", {"model": models["diffusers-inpaint"]}))
        else:
            print("skipped diffusers-inpaint: no weights (pass --model-dirs diffusers-inpaint=DIR)")
        print(f"{'generator':34s} {'PSNR holes':>10s} {'holes in ws':>11s} {'all':>6s} {'views/s':>8s}")
        images: dict[str, list[np.ndarray]] = {}
        for label, name, gargs in gens:
            outs, dt = run_generator(name, gargs, views)
            images[label] = outs
            cat = lambda xs: np.concatenate([x.reshape(-1, *x.shape[3:]) for x in xs])  # noqa: E731
            o, gt = cat(outs), cat([v["rgb"] for v in views])
            h = cat(hole)
            hw = cat([hh & v["in_ws"] for hh, v in zip(hole, views)])
            print(f"{label:34s} {psnr(o, gt, h):10.2f} {psnr(o, gt, hw):11.2f} {psnr(o, gt, np.ones_like(h)):6.2f} "
                  f"{n_views / dt:8.1f}")
        deps: list[tuple[str, str, dict[str, Any], str]] = [
            ("warped depth (holes 0)", "", {}, "none"),
            ("rendered nearest (default)", "rendered", {}, "none"),
            ("rendered background", "rendered", {"fill": "background"}, "none"),
        ]
        if "depth-anything-v2" in models:
            deps.append(("depth-anything-v2", "depth-anything-v2", {"model": models["depth-anything-v2"]},
                         "opencv-inpaint telea r3"))
        else:
            print("skipped depth-anything-v2: no weights (pass --model-dirs depth-anything-v2=DIR)")
        print(f"{'depth':34s} {'AbsRel all':>10s} {'holes':>8s} {'holes in ws':>11s} {'views/s':>8s}")
        gt_d = np.concatenate([v["depth"] for v in views])
        h = np.concatenate(hole)
        hw = np.concatenate([hh & v["in_ws"] for hh, v in zip(hole, views)])
        for label, name, dargs, img_from in deps:
            if name:
                outs, dt = run_depth(name, dargs, views, images[img_from])
                rate = f"{n_views / dt:8.1f}"
            else:
                outs, rate = [v["warped"].depth for v in views], f"{'-':>8s}"
            d = np.concatenate(outs)
            print(f"{label:34s} {absrel(d, gt_d, np.ones_like(h)):10.4f} {absrel(d, gt_d, h):8.4f} "
                  f"{absrel(d, gt_d, hw):11.4f} {rate}")
        if args.tiny:
            from dynarend_data.plugins import get_feature_teacher

            tiny = tiny_models(root / "tiny")
            print("tiny random models (hidden 32; the plugin code path and its overhead, not a real model's speed):")
            few = views[: max(1, len(views) // 4)]
            n_few = sum(v["warped"].frames for v in few)
            # the tiny VAE downsamples only 2x (attention over 128x128 latents at 256 px): run it at 64 px
            _, dt = run_generator("diffusers-inpaint", {"model": tiny["diffusers-inpaint"], "steps": 2,
                                                        "batch_size": 5, "size": 64}, few)
            print(f"  diffusers-inpaint (2 steps, size 64)  {n_few / dt:8.1f} views/s")
            _, dt = run_depth("depth-anything-v2", {"model": tiny["depth-anything-v2"]}, few,
                              [v["warped"].rgb for v in few])
            print(f"  depth-anything-v2 (+ alignment)      {n_few / dt:8.1f} views/s")
            teacher = get_feature_teacher("dinov2", model=tiny["dinov2"], resolution=224)
            imgs = np.concatenate([v["warped"].rgb for v in few])
            t0 = time.perf_counter()
            teacher.features(imgs)
            print(f"  dinov2 (224 px)                      {len(imgs) / (time.perf_counter() - t0):8.1f} views/s")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
