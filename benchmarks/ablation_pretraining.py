"""The pretraining ablation of issue 21 on synthetic task families, held out by episode, from one command.

``python benchmarks/ablation_pretraining.py --out /tmp/abl --seeds 0 1 2``

Stages (each through the toolkit's own API, each cached under ``OUT``; a rerun skips every stage whose marker
``OUT/stages/<stage>.json`` holds the same settings, and a training run cut off mid-way resumes from its newest
checkpoint):

1. ``synth``: ``--episodes`` episodes of every ``--families`` task family (2 fixed cameras + wrist, small images),
   written as one ROS2 mcap bag each (``dynarend synth --task``).
2. ``ingest``, ``keyframe``: one dataset of all of them.
3. ``split``: an episode-level split (``dynarend dataset split --held-out-episodes``): the last ``--held-out``
   episodes of each family are held out, never seen in pretraining or finetuning.
4. ``augment``: warped views of each keyframe completed by ``opencv-inpaint``, depth by ``rendered``.
5. ``records``: ``records_gen`` (target views of the next keyframe include ``--generated-views`` generated views)
   and ``records_real`` (real views only). Both hold every episode; the trainer leaves the held-out ones out.
6. per seed, the arms (``--arms``):

   * ``scratch``: finetune from scratch (``configs/finetune_tiny.yaml`` settings);
   * ``real``: pretrain on ``records_real`` (``configs/train_tiny.yaml`` settings), then finetune;
   * ``generated``: pretrain on ``records_gen``, then finetune;
   * ``generated_nopred``: as ``generated`` with the prediction term off (``train.losses.pred: 0``).

   Every finetuning run trains on ``records_real`` (finetuning supervises actions only, so the views do not
   enter), with the same steps and seed, so arms differ only in the initial weights.
7. ``eval``: every held-out sample with an action, one at a time: translation error, rotation error (geodesic, of
   the predicted bins), gripper right, and success (translation < ``--success-trans-m``, rotation <
   ``--success-rot-deg``, gripper right). Per arm: the mean over seeds, min/max and std.

Output: ``OUT/ablation.md`` (the table, printed too), ``OUT/ablation.json`` (settings, per-seed figures, summary).
Runs on the CPU with one thread (``--threads``); the default size takes about 30-40 minutes on a shared 2-core
machine (BENCHMARKS.md, "Ablation (issue 21)").
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FAMILIES = ("pick_and_place", "stack", "push", "open_box")
ARMS = ("scratch", "real", "generated", "generated_nopred")
ARM_LABELS = {
    "scratch": "1. finetune from scratch",
    "real": "2. pretrain on real views, finetune",
    "generated": "3. pretrain with generated views, finetune",
    "generated_nopred": "4. as 3, prediction term off",
}
REPO = Path(__file__).resolve().parent.parent


def build_parser() -> argparse.ArgumentParser:
    """The command line (defaults: the BENCHMARKS.md run)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="output folder (stages cached inside)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    ap.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    ap.add_argument("--episodes", type=int, default=5, help="episodes per family")
    ap.add_argument("--held-out", type=int, default=1, help="held-out episodes per family (its last ones)")
    ap.add_argument("--duration", type=float, default=6.0, help="episode length (s)")
    ap.add_argument("--width", type=int, default=96)
    ap.add_argument("--height", type=int, default=72)
    ap.add_argument("--camera-rate", type=float, default=8.0, help="camera frame rate (Hz)")
    ap.add_argument("--every", type=int, default=3, help="records: one sample per this many frames")
    ap.add_argument("--resolution", type=int, default=32, help="target views (records) and generated views")
    ap.add_argument("--max-points", type=int, default=4096)
    ap.add_argument("--generated-views", type=int, default=2, help="generated views per sample in records_gen")
    ap.add_argument("--trajectories", type=int, default=1, help="augment: trajectories per keyframe")
    ap.add_argument("--frames", type=int, default=3, help="augment: poses per trajectory")
    ap.add_argument("--pretrain-steps", type=int, default=60)
    ap.add_argument("--finetune-steps", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--rays", type=int, default=32, help="pretraining rays per target view")
    ap.add_argument("--samples", type=int, nargs=3, default=[16, 8, 8], metavar=("COARSE", "FINE", "DEPTH"),
                    help="samples per ray (half the tiny preset's, as the demo)")
    ap.add_argument("--success-trans-m", type=float, default=0.02)
    ap.add_argument("--success-rot-deg", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: the machine is shared)")
    ap.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu",
                    help="training device (the held-out evaluation runs on the CPU)")
    ap.add_argument("--quiet", action="store_true", help="only stage lines, no trainer lines")
    ap.add_argument("--report-only", action="store_true",
                    help="train nothing: the table of the runs already finished (a cut-off run's partial table)")
    return ap


# ----------------------------------------------------------------------------------------------------- caching
def _key(settings: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


class Stages:
    """Markers ``OUT/stages/<name>.json``: a stage is done when its marker holds the same key."""

    def __init__(self, out: Path, log: Callable[[str], None]) -> None:
        self.dir = out / "stages"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.log = log

    def done(self, name: str, key: str) -> dict[str, Any] | None:
        """The marker's payload when stage ``name`` ran with ``key``, else None."""
        p = self.dir / f"{name}.json"
        if not p.is_file():
            return None
        doc = json.loads(p.read_text())
        return doc if doc.get("key") == key else None

    def done_key(self, name: str) -> str | None:
        """The key stage ``name`` last ran with (None: never)."""
        p = self.dir / f"{name}.json"
        return str(json.loads(p.read_text())["key"]) if p.is_file() else None

    def mark(self, name: str, key: str, seconds: float, **payload: Any) -> None:
        """Record stage ``name`` as done with ``key``."""
        tmp = self.dir / f".{name}.json.tmp"
        tmp.write_text(json.dumps({"key": key, "seconds": round(seconds, 1), **payload}, indent=2) + "\n")
        tmp.replace(self.dir / f"{name}.json")

    def run(self, name: str, settings: dict[str, Any], fn: Callable[[], dict[str, Any] | None]) -> tuple[str, dict]:
        """Run ``fn`` unless ``name`` is done with ``settings``; return ``(key, marker)``."""
        key = _key(settings)
        doc = self.done(name, key)
        if doc is not None:
            self.log(f"[{name}] cached ({doc.get('seconds', 0):.0f} s when it ran)")
            return key, doc
        self.log(f"[{name}] running")
        t0 = time.perf_counter()
        payload = fn() or {}
        dt = time.perf_counter() - t0
        self.mark(name, key, dt, **payload)
        self.log(f"[{name}] done in {dt:.0f} s")
        return key, {"key": key, "seconds": dt, **payload}


# ----------------------------------------------------------------------------------------------------- data
def episode_ids(a: argparse.Namespace) -> dict[str, list[str]]:
    """Episode ids per family: ``<family>_<i>`` (seed i of the generator)."""
    return {f: [f"{f}_{i:02d}" for i in range(a.episodes)] for f in a.families}


def prepare_data(a: argparse.Namespace, st: Stages) -> dict[str, Any]:
    """Synth, ingest, keyframe, split, augment and both records folders; return what they made."""
    from dynarend_data.synthetic.config import SynthConfig

    out: Path = a.out
    ids = episode_ids(a)
    if a.held_out < 1 or a.held_out >= a.episodes:
        raise SystemExit(f"--held-out: expected 1 .. {a.episodes - 1} (of --episodes {a.episodes}), found "
                         f"{a.held_out}")
    configs = [SynthConfig(seed=i, duration_s=a.duration, width=a.width, height=a.height, num_cameras=2,
                           wrist_camera=True, camera_rate_hz=a.camera_rate, robot_rate_hz=5 * a.camera_rate,
                           layout=f, episode_id=eid)
               for f in a.families for i, eid in enumerate(ids[f])]

    def synth() -> dict[str, Any]:
        from dynarend_data.synthetic.run import synthesize

        synthesize(configs, out / "recordings", "ros2-mcap", overwrite=True)
        return {}

    k = st.run("synth", {"configs": [c.model_dump(mode="json") for c in configs]}, synth)[0]

    def ingest() -> dict[str, Any]:
        from dynarend_data.ingest.run import IngestConfig, run_ingest
        from dynarend_data.keyframes.heuristics import KeyframeConfig
        from dynarend_data.keyframes.stage import run_keyframes

        rep = run_ingest(IngestConfig(overwrite=True), [out / "recordings"], out / "dataset", log=lambda m: None)
        run_keyframes(KeyframeConfig(), out / "dataset", overwrite=True)
        return {"episodes": [e.id for e in rep.episodes]}

    k, ing = st.run("ingest_keyframe", {"up": k}, ingest)
    found = set(ing["episodes"])
    held = [e for f in a.families for e in ids[f][-a.held_out:]]
    missing = [e for e in held if e not in found]
    if missing:
        raise SystemExit(f"{out / 'dataset'}: expected episodes {missing} after ingest, found {sorted(found)}")

    def split() -> dict[str, Any]:
        from dynarend_data.dataset_tools import split_dataset

        s = split_dataset(out / "dataset", held_out_episodes=held)
        return {"train": s.train, "held_out": s.held_out}

    k, sp = st.run("split", {"up": k, "held": held}, split)
    # the renderer of BENCHMARKS.md's table (the stage's default until 2026-12-20), so that the table reproduces
    aug_cfg = {"trajectories": a.trajectories, "frames": a.frames, "resolution": a.resolution,
               "generator": "opencv-inpaint", "depth": "rendered", "splat_method": "footprint"}

    def augment() -> dict[str, Any]:
        from dynarend_data.augment.stage import AugmentConfig, run_augment

        rep = run_augment(AugmentConfig(**aug_cfg), out / "dataset", overwrite=True)
        return {"summary": rep.summary()}

    k = st.run("augment", {"up": k, **aug_cfg}, augment)[0]
    recs: dict[str, Path] = {}
    for name, views in (("records_gen", a.generated_views), ("records_real", 0)):
        rc = {"frames": f"every:{a.every}", "resolution": a.resolution, "max_points": a.max_points,
              "generated_views": views}

        def records(rc: dict[str, Any] = rc, name: str = name) -> dict[str, Any]:
            from dynarend_data.records.build import build_records
            from dynarend_data.records.config import RecordsConfig

            rep = build_records(RecordsConfig(**rc), out / "dataset", out / name, overwrite=True)
            return {"samples": rep.index.total_samples}

        st.run(name, {"up": k, **rc}, records)
        recs[name] = out / name
    return {"split": {"train": sp["train"], "held_out": sp["held_out"]}, "records": recs}


# ----------------------------------------------------------------------------------------------------- training
def jobs(a: argparse.Namespace, seed: int) -> tuple[Any, Any, Any]:
    """``(pretrain, pretrain without prediction, finetune)`` jobs: the repo's tiny configs, sized by the flags."""
    from dynarend_data.formats.train import TrainJob

    model = {"coarse_samples": a.samples[0], "fine_uniform_samples": a.samples[1], "fine_depth_samples": a.samples[2]}
    common = {"batch_size": a.batch_size, "seed": seed, "device": a.device, "eval_every": 0, "keep_checkpoints": 1}
    pre = TrainJob.load(REPO / "configs" / "train_tiny.yaml")
    pre = pre.model_copy(update={"model": {**pre.model, **model}, "train": pre.train.model_copy(update={
        **common, "steps": a.pretrain_steps, "rays_per_view": a.rays, "eval_samples": 2,
        "warmup_steps": min(pre.train.warmup_steps, max(1, a.pretrain_steps // 10)),
        "log_every": max(1, a.pretrain_steps // 4), "checkpoint_every": max(1, a.pretrain_steps // 3)})})
    nopred = pre.model_copy(update={"train": pre.train.model_copy(update={
        "losses": pre.train.losses.model_copy(update={"pred": 0.0})})})
    ft = TrainJob.load(REPO / "configs" / "finetune_tiny.yaml")
    ft = ft.model_copy(update={"model": {**ft.model, **model}, "train": ft.train.model_copy(update={
        **common, "steps": a.finetune_steps, "eval_samples": 2,
        "warmup_steps": min(ft.train.warmup_steps, max(1, a.finetune_steps // 10)),
        "log_every": max(1, a.finetune_steps // 4), "checkpoint_every": max(1, a.finetune_steps // 3)})})
    return pre, nopred, ft


def train_cached(job: Any, records: Path, run: Path, log: Callable[[str], None], *,
                 report_only: bool = False) -> dict[str, Any] | None:
    """Train ``job`` into ``run`` unless ``run/ablation_done.json`` says it finished with this job; resume a cut one.

    With ``report_only`` nothing is trained: None when the run has not finished.
    """
    from dynarend_data.errors import TrainError
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.loop import train

    done = run / "ablation_done.json"
    want = job.model_dump(mode="json")
    if done.is_file():
        doc = json.loads(done.read_text())
        if doc.get("job") == want and doc.get("records") == str(records.resolve()):
            log(f"  {run.relative_to(run.parents[2])}: cached ({doc['seconds']:.0f} s when it ran)")
            return dict(doc)
    if report_only:
        return None
    resume = False
    if (run / "checkpoints" / "latest").is_file() and (run / TrainJob.FILENAME).is_file():
        saved = TrainJob.from_dict(json.loads((run / TrainJob.FILENAME).read_text()), source=str(run))
        resume = saved == job
    t0 = time.perf_counter()
    try:
        rep = train(job, records, run, resume=resume, overwrite=not resume, log=log)
    except TrainError as err:
        if not resume:
            raise
        log(f"  resume failed ({err}): training afresh")
        rep = train(job, records, run, overwrite=True, log=log)
    doc = {"job": want, "records": str(records.resolve()), "steps": rep.steps,
           "seconds": time.perf_counter() - t0, "final": rep.final, "eval": rep.eval}
    tmp = run / ".ablation_done.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(done)
    log(f"  {run.relative_to(run.parents[2])}: {rep.steps} steps in {doc['seconds']:.0f} s")
    return doc


def evaluate_held_out(run: Path, records: Path, trans_m: float, rot_deg: float) -> dict[str, Any]:
    """Per-sample action figures of ``run`` on its held-out episodes' samples with an action, and their means."""
    import torch

    from dynarend_data.train.eval import evaluate
    from dynarend_data.train.loop import _prep, action_positions, open_records, split_samples
    from dynarend_data.train.run import load_run_model

    model, lang, job, _state, _ck = load_run_model(run, "cpu")
    ds = open_records(records, verify=False)
    _train, held, how = split_samples(ds.index, job.train.holdout_every)
    if how.startswith("warning"):
        raise SystemExit(f"{records}: {how}")
    held = action_positions(ds, held, "held-out", lambda m: None)
    prep = _prep(job, model.cfg, False)
    rows = []
    for p in held:
        m = evaluate(model, ds, np.array([p]), prep, lang, torch.device("cpu"), render=False).metrics
        t, r, g = m["trans_err_m"], m["rot_err_deg"], m.get("gripper_acc", float("nan"))
        rows.append({"position": int(p), "trans_err_m": t, "rot_err_deg": r, "gripper_ok": g,
                     "success": float(t < trans_m and r < rot_deg and g == 1.0)})
    if not rows:
        raise SystemExit(f"{records}: no held-out sample with an action")
    grip = [r["gripper_ok"] for r in rows if not math.isnan(r["gripper_ok"])]
    return {"samples": len(rows),
            "trans_err_m": float(np.mean([r["trans_err_m"] for r in rows])),
            "trans_err_median_m": float(np.median([r["trans_err_m"] for r in rows])),
            "rot_err_deg": float(np.mean([r["rot_err_deg"] for r in rows])),
            "gripper_acc": float(np.mean(grip)) if grip else float("nan"),
            "success": float(np.mean([r["success"] for r in rows])),
            "per_sample": rows}


def baselines(records: Path) -> dict[str, float]:
    """The no-model action baselines of ``dynarend eval`` on the held-out samples (the training samples as memory).

    ``nn_*``: the action of the training sample nearest by end-effector state and gripper; ``mode_*``: the most
    common training bins / gripper target; ``mean_trans_err_m``: the mean training target (means only: no success).
    """
    from dynarend_data.model.config import model_config
    from dynarend_data.train.eval import action_baselines
    from dynarend_data.train.loop import action_positions, open_records, split_samples

    def quiet(_msg: str) -> None:
        pass

    ds = open_records(records, verify=False)
    train_pos, held, _how = split_samples(ds.index, 10)  # the episode-level split: holdout_every is not used
    return action_baselines(ds, action_positions(ds, train_pos, "training", quiet),
                            action_positions(ds, held, "held-out", quiet), model_config("tiny").rotation_bin_deg)


# ----------------------------------------------------------------------------------------------------- report
METRICS = (("trans_err_m", "translation error (m)", 3), ("rot_err_deg", "rotation error (deg)", 1),
           ("gripper_acc", "gripper accuracy", 2), ("success", "success rate", 2))


def summarise(per_seed: dict[str, dict[int, dict[str, Any]]]) -> dict[str, dict[str, dict[str, float]]]:
    """Per arm and metric: mean, std (population), min, max over seeds."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for arm, seeds in per_seed.items():
        out[arm] = {}
        for m, _, _ in METRICS:
            v = np.array([seeds[s][m] for s in sorted(seeds)], dtype=np.float64)
            out[arm][m] = {"mean": float(v.mean()), "std": float(v.std()), "min": float(v.min()),
                           "max": float(v.max()), "n": len(v)}
    return out


def table(summary: dict[str, dict[str, dict[str, float]]], n_samples: int, base: dict[str, float] | None = None) -> str:
    """The markdown table: mean (min-max) per metric and arm, then the no-model baselines (:func:`baselines`)."""
    head = "| arm | seeds | " + " | ".join(label for _, label, _ in METRICS) + " |"
    lines = [f"Held-out episodes, {n_samples} samples with an action; mean over the seeds (min-max).", "",
             head, "|---|---|" + "---|" * len(METRICS)]
    for arm, ms in summary.items():
        cells = [f"{ms[m]['mean']:.{d}f} ({ms[m]['min']:.{d}f}-{ms[m]['max']:.{d}f})" for m, _, d in METRICS]
        lines.append(f"| {ARM_LABELS[arm]} | {ms['success']['n']} | " + " | ".join(cells) + " |")
    if base:
        lines.append(f"| no model: nearest training sample by state | - | {base['nn_trans_err_m']:.3f} | "
                     f"{base['nn_rot_err_deg']:.1f} | {base.get('nn_gripper_acc', float('nan')):.2f} | - |")
        lines.append(f"| no model: mean target, most common bins and gripper | - | {base['mean_trans_err_m']:.3f} | "
                     f"{base['mode_rot_err_deg']:.1f} | {base.get('mode_gripper_acc', float('nan')):.2f} | - |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Run the ablation (see the module docstring); return what ``OUT/ablation.json`` holds."""
    a = build_parser().parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(msg, flush=True)

    quiet = (lambda m: None) if a.quiet else (lambda m: log(f"    {m}"))
    st = Stages(out, log)
    data = prepare_data(a, st)
    recs = data["records"]
    per_seed: dict[str, dict[int, dict[str, Any]]] = {arm: {} for arm in a.arms}
    timings: dict[str, float] = {}
    for seed in a.seeds:
        pre, nopred, ft = jobs(a, seed)
        runs = out / "runs" / f"seed{seed}"
        for arm in a.arms:
            log(f"[seed {seed}] {ARM_LABELS[arm]}")
            init = None
            doc: dict[str, Any] | None = None
            if arm != "scratch":
                pjob, prec = {"real": (pre, recs["records_real"]), "generated": (pre, recs["records_gen"]),
                              "generated_nopred": (nopred, recs["records_gen"])}[arm]
                doc = train_cached(pjob, prec, runs / arm / "pretrain", quiet, report_only=a.report_only)
                if doc is not None:
                    timings[f"seed{seed}/{arm}/pretrain"] = doc["seconds"]
                init = str(runs / arm / "pretrain")
            fjob = ft.model_copy(update={"train": ft.train.model_copy(update={"init_from": init})})
            if doc is not None or arm == "scratch":
                doc = train_cached(fjob, recs["records_real"], runs / arm / "finetune", quiet,
                                   report_only=a.report_only)
            if doc is None:
                log("  not finished: left out of the table (--report-only)")
                continue
            timings[f"seed{seed}/{arm}/finetune"] = doc["seconds"]
            ev_path = runs / arm / "heldout_eval.json"
            ev = json.loads(ev_path.read_text()) if ev_path.is_file() else None
            if ev is None or ev.get("finetune_seconds") != doc["seconds"]:
                ev = evaluate_held_out(runs / arm / "finetune", recs["records_real"], a.success_trans_m,
                                       a.success_rot_deg)
                ev["finetune_seconds"] = doc["seconds"]
                ev_path.write_text(json.dumps(ev, indent=2) + "\n")
            per_seed[arm][seed] = ev
            log(f"  held out: translation {ev['trans_err_m']:.3f} m, rotation {ev['rot_err_deg']:.1f} deg, "
                f"gripper {ev['gripper_acc']:.2f}, success {ev['success']:.2f} ({ev['samples']} samples)")
    per_seed = {arm: seeds for arm, seeds in per_seed.items() if seeds}
    if not per_seed:
        raise SystemExit(f"{out}: no finished run to report (--report-only)")
    summary = summarise(per_seed)
    n_samples = next(iter(next(iter(per_seed.values())).values()))["samples"]
    base_path = out / "baselines.json"
    base = json.loads(base_path.read_text()) if base_path.is_file() else None
    if base is None or base.get("records_key") != st.done_key("records_real"):
        base = {**baselines(recs["records_real"]), "records_key": st.done_key("records_real")}
        base_path.write_text(json.dumps(base, indent=2) + "\n")
    md = table(summary, n_samples, base if "nn_trans_err_m" in base else None)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}
    doc = {"settings": settings, "split": data["split"], "summary": summary, "baselines": base,
           "per_seed": {arm: {str(s): {k: v for k, v in ev.items() if k != "per_sample"} for s, ev in seeds.items()}
                        for arm, seeds in per_seed.items()},
           "per_sample": {arm: {str(s): ev["per_sample"] for s, ev in seeds.items()}
                          for arm, seeds in per_seed.items()},
           "train_seconds": timings, "seconds_this_call": time.perf_counter() - t_start,
           "command": "python benchmarks/ablation_pretraining.py " + " ".join(sys.argv[1:] if argv is None else argv)}
    (out / "ablation.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "ablation.md").write_text(md)
    log("")
    log(md)
    log(f"wrote {out / 'ablation.md'} and {out / 'ablation.json'} ({doc['seconds_this_call']:.0f} s this call)")
    return doc


if __name__ == "__main__":
    main()
