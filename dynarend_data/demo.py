"""``dynarend demo``: run every stage that exists on a small synthetic recording and report what it made.

Stages join the demo as they land; it must stay under 5 minutes on a 2-core CPU machine after set-up.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynarend_data.errors import DynarendError


@dataclass
class DemoReport:
    """What the demo wrote: (description, path) pairs in the order made."""

    out: Path
    seconds: float = 0.0
    outputs: list[tuple[str, Path]] = field(default_factory=list)
    metrics: dict[str, float] = field(default_factory=dict)  # heldout_*: the checkpoint's; eval_*: the short run's

    def headline(self) -> str:
        """One line: the shipped checkpoint's PSNR on the demo's unseen episode, its baseline and what they mean."""
        m = self.metrics
        if "heldout_psnr" not in m:
            return ""
        p, c = m["heldout_psnr"], m["heldout_psnr_constant"]
        verdict = ("the model renders unseen views better than their average colour" if p > c else
                   "the model does NOT beat a flat colour on unseen views here")
        return (f"held-out PSNR {p:.2f} dB on an episode the model never saw (the shipped checkpoint, on "
                f"{int(m.get('heldout_samples', 0))} samples), vs {c:.2f} dB for the best constant colour per view: "
                f"{verdict}")


#: The demo's episode seed (the shipped checkpoint is built from other seeds: this episode is held out of it).
DEMO_SEED = 0
#: The demo's synthetic episode: a 10 s pick-and-place, 2 fixed cameras + 1 wrist camera, 320x240 @ 30 Hz.
DEMO_SYNTH: dict[str, Any] = {"duration_s": 10.0, "width": 320, "height": 240, "num_cameras": 2, "wrist_camera": True}
#: The demo's augment settings (one perturbed trajectory of 6 views per keyframe).
DEMO_AUGMENT: dict[str, Any] = {"trajectories": 1, "frames": 6, "generator": "opencv-inpaint", "depth": "rendered"}
#: The demo's records settings: one sample per 5th frame, 128x128 target views, 2 warped views per keyframe.
DEMO_RECORDS: dict[str, Any] = {"frames": "every:5", "resolution": 128, "generated_views": 2}


def build_demo_records(out: Path, seeds: Sequence[int], *, synth: dict[str, Any] | None = None,
                       augment: dict[str, Any] | None = None, log: Callable[[str], None] = print,
                       steps: int = 5) -> list[tuple[str, Path]]:
    """Synth -> ingest -> keyframe -> augment -> records of the demo's kind, one episode per seed, under ``out``.

    ``synth`` overrides :data:`DEMO_SYNTH` fields (a shortened build), ``augment`` :data:`DEMO_AUGMENT`'s (the
    shipped checkpoint's build pins its renderer); ``steps`` is the stage count the
    ``[i/steps]`` lines show. Returns what was made, as (description, path) pairs; the records (``out/records``)
    last.
    """
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    kw = {**DEMO_SYNTH, **(synth or {})}
    cfgs = [SynthConfig(seed=s, **kw) for s in seeds]
    cams = "2 fixed cameras + 1 wrist camera" if kw["wrist_camera"] else f"{kw['num_cameras']} fixed camera(s)"
    log(f"[1/{steps}] synth: {len(cfgs)} x {kw['duration_s']:g} s pick-and-place (seed(s) "
        f"{', '.join(map(str, seeds))}), {cams}, {kw['width']}x{kw['height']} @ 30 Hz, as ROS2 mcap bags")
    items = synthesize(cfgs, out / "recordings", "ros2-mcap").episodes

    log(f"[2/{steps}] ingest: sync, decode, calibrate from camera_info + /tf_static -> Zarr episode")
    ingest = run_ingest(IngestConfig(), [it.recording for it in items], out / "dataset", log=log)
    for ep in ingest.episodes:
        log(f"      {ep.id}: {ep.frame_count} frames, topic map proposed from the recording")

    log(f"[3/{steps}] keyframe: dwell-aware PerAct rule, next-keyframe targets, timeline PNG")
    kf = run_keyframes(KeyframeConfig(), out / "dataset", plots=out / "timelines")
    for line in kf.summary_lines():
        log(f"      {line}")

    log(f"[4/{steps}] augment: fused cloud per keyframe, perturbed-pose trajectories (<= 30 deg), warped views "
        f"+ masks at 256x256, holes filled by opencv-inpaint, depth completed by 'rendered'")
    aug = run_augment(AugmentConfig(**{**DEMO_AUGMENT, **(augment or {})}), out / "dataset")
    log(f"      {aug.summary()}")

    log(f"[5/{steps}] records: WebDataset shards, one sample per 5th frame (points, target views at t and at the "
        f"next keyframe incl. 2 warped views, action)")
    rec = build_records(RecordsConfig(**DEMO_RECORDS), out / "dataset", out / "records")
    idx = rec.index
    log(f"      {idx.total_samples} samples in {len(idx.shards)} shard(s), {idx.bytes_per_sample / 1e6:.2f} MB/sample")
    return [("ROS2 bag (mcap storage)", items[0].recording), ("ground truth", items[0].ground_truth),
            ("dataset (episodes, Zarr)", out / "dataset"), ("keyframe timelines (PNG)", out / "timelines"),
            ("augment (clouds, warps, masks, generated views, depth)", out / "dataset" / "augment"),
            ("records (WebDataset shards)", out / "records")]


def run_demo(out: Path, *, overwrite: bool = False, log: Callable[[str], None] = print) -> DemoReport:
    """Synthesize a 10 s, 2 fixed + 1 wrist camera episode as a ROS2 (mcap) bag and preview its keyframes."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode
    from dynarend_data.viz import colorize_depth, grid, label, save_png

    out = Path(out)
    if out.exists():
        if not overwrite:
            raise DynarendError(f"{out} exists: pass --overwrite or choose another --out")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    report = DemoReport(out=out)
    cfg = SynthConfig(seed=DEMO_SEED, **DEMO_SYNTH)

    steps = 9
    report.outputs += build_demo_records(out, [DEMO_SEED], log=log, steps=steps)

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

    log(f"[8/{steps}] train: the shipped tiny DynaRend checkpoint (masked triplane reconstruction + future "
        f"prediction, pretrained on other synthetic episodes) rendered on this episode, then a short run from it")
    from dynarend_data.train.run import demo_train

    metrics = demo_train(out / "records", out / "train", log=lambda m: log(f"      {m}"))
    report.metrics = {k: float(v) for k, v in metrics.items() if k.startswith(("eval_", "heldout_"))}
    report.outputs.append(("training run (checkpoints, metrics.jsonl)", out / "train"))

    log(f"[9/{steps}] inspect: summaries, frame grids, timelines and contact sheets on one static page")
    from dynarend_data.inspection.dataset import inspect_dataset

    page = inspect_dataset(out / "dataset", out / "inspect")
    log(f"      {len(page.images)} images; open {page.index_html}")
    report.outputs.append(("inspect page (open in a browser)", page.index_html))
    report.seconds = time.perf_counter() - t0
    return report
