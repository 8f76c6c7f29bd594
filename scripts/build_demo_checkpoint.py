"""Build the demo's shipped checkpoint: ``tiny`` pretraining on synthetic episodes of the demo's kind.

    .venv/bin/python scripts/build_demo_checkpoint.py            # the shipped one (dynarend_data/assets/demo_tiny)
    .venv/bin/python scripts/build_demo_checkpoint.py --quick --asset /tmp/ck --work /tmp/w   # a seconds-long build

Episodes: the demo's generator settings (``dynarend_data.demo.DEMO_SYNTH``: pick-and-place, 2 fixed + 1 wrist
camera, 320x240, 10 s) with seeds 1..N (the demo's episode is seed 0: it stays held out), through the demo's
ingest -> keyframe -> augment -> records settings. Training: ``configs/train_tiny.yaml`` (16 + 8 + 8 samples per ray
and 64 rays per view, set here too) on every sample (``holdout_every 0``) in stages (``--steps``, each from the
last's weights), CPU, one thread, deterministic algorithms, fixed seeds: the same code gives the same bytes.
The asset is the final ``model.safetensors`` and a ``state.json`` without paths, times or optimiser state; the
script prints the sha256 of both.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_ASSET = ROOT / "dynarend_data" / "assets" / "demo_tiny"
#: Model fields and rays per view of the build (``configs/train_tiny.yaml``'s since 2026-12-20; kept explicit so that
#: the shipped bytes do not depend on that file).
MODEL = {"coarse_samples": 16, "fine_depth_samples": 8, "fine_uniform_samples": 8}
RAYS_PER_VIEW = 64
#: Augment fields over the demo's: the renderer the shipped asset was built with (the stage's default until
#: 2026-12-20), so that the build still gives its bytes.
AUGMENT = {"splat_method": "footprint"}


def sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def build(asset: Path, work: Path, *, seeds: list[int], stages: list[int], synth: dict[str, Any] | None,
          records: Path | None = None, first_run: Path | None = None, done: int = 1,
          log: Any = print) -> dict[str, str]:
    """Build the records (unless ``records``), train, write the asset into ``asset``; return its files' sha256.

    ``stages``: the steps of each training stage, each a cosine schedule from the previous one's weights (a fresh
    optimiser; data seed = stage index). ``first_run``: the run folder of stage ``done - 1``, made earlier with the
    same settings (then stages ``0 .. done - 1`` are not trained again).
    """
    import torch

    from dynarend_data.demo import build_demo_records
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.checkpoint import find_checkpoint, read_state
    from dynarend_data.train.loop import train

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    if work.exists():
        shutil.rmtree(work)
    t0 = time.perf_counter()
    if records is None:
        records = build_demo_records(work, seeds, synth=synth, augment=AUGMENT, log=log)[-1][1]
    t_data = time.perf_counter() - t0
    base = TrainJob.load(ROOT / "configs" / "train_tiny.yaml")
    prev: Path | None = first_run
    seconds = 0.0
    for i, n in enumerate(stages):
        if first_run is not None and i < done:
            continue
        tc = base.train.model_copy(update={
            "steps": n, "warmup_steps": min(base.train.warmup_steps, n),
            "log_every": max(1, min(base.train.log_every, n)),
            "holdout_every": 0, "eval_every": 0, "eval_samples": 0, "checkpoint_every": n, "keep_checkpoints": 1,
            "device": "cpu", "num_workers": 0, "seed": i, "rays_per_view": RAYS_PER_VIEW,
            "init_from": None if prev is None else str(prev)})
        # the demo's samples per ray (16 + 8 + 8) and half the rays: a build that fits tens of minutes on a shared CPU
        job = base.model_copy(update={"train": tc, "model": {**base.model, **MODEL}})
        run = work / f"run{i}"
        seconds += train(job, records, run, overwrite=True, log=log).seconds
        prev = run
    assert prev is not None
    ck = find_checkpoint(prev)
    state = read_state(ck)
    keep = {k: state[k] for k in ("format", "format_version", "step", "phase", "job", "model_config", "language_dim")}
    if len(stages) > 1:  # no path of this machine in the asset
        keep["job"]["train"]["init_from"] = f"stage {len(stages) - 1} of this build"
    keep["built_by"] = {"script": "scripts/build_demo_checkpoint.py", "seeds": seeds, "stages": list(stages),
                        "synth": synth or "dynarend_data.demo.DEMO_SYNTH",
                        "held_out": "the demo's episode (seed 0) is not among the seeds"}
    asset.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(ck / "model.safetensors", asset / "model.safetensors")
    (asset / "state.json").write_text(json.dumps(keep, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    sums = {name: sha256(asset / name) for name in ("model.safetensors", "state.json")}
    log(f"data {t_data:.0f} s, training {seconds:.0f} s ({' + '.join(map(str, stages))} steps)")
    for name, digest in sums.items():
        log(f"sha256 {digest}  {asset / name}")
    return sums


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--asset", type=Path, default=DEFAULT_ASSET, help="where the checkpoint goes")
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "demo_checkpoint", help="scratch folder (replaced)")
    p.add_argument("--episodes", type=int, default=6, help="episodes, seeds 1..N (default 6)")
    p.add_argument("--steps", type=int, nargs="+", default=[300, 450, 450, 900],
                   help="training steps per stage, each stage starting from the last (default 300 450 450 900)")
    p.add_argument("--first-run", type=Path, help="the run folder of stage DONE-1 of an earlier build with these "
                   "settings: stages 0..DONE-1 are not trained again")
    p.add_argument("--done", type=int, default=1, help="stages that --first-run stands for (default 1)")
    p.add_argument("--records", type=Path, help="train on these records (built by an earlier run of this script "
                   "with the same settings, e.g. WORK/records of a copy) instead of building them")
    p.add_argument("--quick", action="store_true",
                   help="a seconds-long build for the determinism test: 1 episode of 2 s at 64x48, 2 + 1 steps")
    a = p.parse_args(argv)
    seeds = list(range(1, a.episodes + 1))
    synth = None
    if a.quick:
        seeds, a.steps = [1], [2, 1]
        synth = {"duration_s": 2.0, "width": 64, "height": 48}
    build(a.asset, a.work, seeds=seeds, stages=a.steps, synth=synth, records=a.records, first_run=a.first_run,
          done=a.done)
    return 0


if __name__ == "__main__":
    sys.exit(main())
