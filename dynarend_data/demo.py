"""``dynarend demo``: run every stage that exists on a small synthetic recording and report what it made.

Stages join the demo as they land; it must stay under 5 minutes on a 2-core CPU machine after set-up.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dynarend_data.errors import DynarendError


@dataclass
class DemoReport:
    """What the demo wrote: (description, path) pairs in the order made."""

    out: Path
    seconds: float = 0.0
    outputs: list[tuple[str, Path]] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)  # the training run's held-out metrics


def run_demo(out: Path, *, overwrite: bool = False, log: Callable[[str], None] = print) -> DemoReport:
    """Synthesize a 10 s, 2 fixed + 1 wrist camera episode as a ROS2 (mcap) bag and preview its keyframes."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode
    from dynarend_data.synthetic.run import synthesize
    from dynarend_data.viz import colorize_depth, grid, label, save_png

    out = Path(out)
    if out.exists():
        if not overwrite:
            raise DynarendError(f"{out} exists: pass --overwrite or choose another --out")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    report = DemoReport(out=out)
    cfg = SynthConfig(seed=0, duration_s=10.0, width=320, height=240, num_cameras=2, wrist_camera=True)

    steps = 9
    log(f"[1/{steps}] synth: a 10 s pick-and-place, 2 fixed cameras + 1 wrist camera, 320x240 @ 30 Hz, "
        f"as a ROS2 mcap bag")
    synth = synthesize([cfg], out / "recordings", "ros2-mcap")
    item = synth.episodes[0]
    report.outputs += [("ROS2 bag (mcap storage)", item.recording), ("ground truth", item.ground_truth)]

    log(f"[2/{steps}] ingest: sync, decode, calibrate from camera_info + /tf_static -> Zarr episode")
    from dynarend_data.ingest.run import IngestConfig, run_ingest

    ingest = run_ingest(IngestConfig(), [item.recording], out / "dataset", log=log)
    for ep in ingest.episodes:
        log(f"      {ep.id}: {ep.frame_count} frames, topic map proposed from the recording")
    report.outputs.append(("dataset (episodes, Zarr)", out / "dataset"))

    log(f"[3/{steps}] keyframe: dwell-aware PerAct rule, next-keyframe targets, timeline PNG")
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes

    kf = run_keyframes(KeyframeConfig(), out / "dataset", plots=out / "timelines")
    for line in kf.summary_lines():
        log(f"      {line}")
    report.outputs.append(("keyframe timelines (PNG)", out / "timelines"))

    log(f"[4/{steps}] augment: fused cloud per keyframe, perturbed-pose trajectories (<= 30 deg), warped views "
        f"+ masks at 256x256, holes filled by opencv-inpaint, depth completed by 'rendered'")
    from dynarend_data.augment.stage import AugmentConfig, run_augment

    aug = run_augment(AugmentConfig(trajectories=1, frames=6, generator="opencv-inpaint", depth="rendered"),
                      out / "dataset")
    log(f"      {aug.summary()}")
    report.outputs.append(("augment (clouds, warps, masks, generated views, depth)", out / "dataset" / "augment"))

    log(f"[5/{steps}] records: WebDataset shards, one sample per 5th frame (points, target views at t and at the "
        f"next keyframe incl. 2 warped views, action)")
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.writer import build_records

    rec = build_records(RecordsConfig(frames="every:5", resolution=128, generated_views=2),
                        out / "dataset", out / "records")
    idx = rec.index
    log(f"      {idx.total_samples} samples in {len(idx.shards)} shard(s), {idx.bytes_per_sample / 1e6:.2f} MB/sample")
    report.outputs.append(("records (WebDataset shards)", out / "records"))

    log(f"[6/{steps}] validate: the dataset and the records")
    from dynarend_data.validate.run import validate

    for path in (out / "dataset", out / "records"):
        v = validate(path)
        log(f"      {path.name}: {'sound' if v.ok else 'NOT sound'}: {len(v.errors)} error(s), "
            f"{len(v.warnings)} warning(s)")
        if not v.ok:
            raise DynarendError(f"demo: validation of {path} failed:\n{v.to_text(infos=False)}")

    log(f"[7/{steps}] preview: every camera at each true keyframe (RGB and depth)")
    episode = generate_episode(cfg)
    rows = []
    for ev in episode.meta.keyframe_events:
        frames = episode.frames_at(ev.t_ns)
        row = []
        for name, fr in frames.items():
            row.append(label(fr.rgb, f"{name} t={ev.t_ns / 1e9:.2f}s {ev.kind}"))
            row.append(colorize_depth(fr.depth_m))
        rows.append(row)
    png = out / "preview" / "keyframes.png"
    save_png(png, grid(rows))
    report.outputs.append(("keyframe preview (PNG)", png))

    log(f"[8/{steps}] train: a short run of the tiny DynaRend preset (masked triplane reconstruction + future "
        f"prediction) on the records, then held-out rendering metrics")
    from dynarend_data.train.run import demo_train

    metrics = demo_train(out / "records", out / "train", log=lambda m: log(f"      {m}"))
    report.metrics = {k: float(v) for k, v in metrics.items() if k.startswith("eval_")}
    report.outputs.append(("training run (checkpoints, metrics.jsonl)", out / "train"))

    log(f"[9/{steps}] inspect: summaries, frame grids, timelines and contact sheets on one static page")
    from dynarend_data.inspection.dataset import inspect_dataset

    page = inspect_dataset(out / "dataset", out / "inspect")
    log(f"      {len(page.images)} images; open {page.index_html}")
    report.outputs.append(("inspect page (open in a browser)", page.index_html))
    report.seconds = time.perf_counter() - t0
    return report
