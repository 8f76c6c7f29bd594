"""Training throughput per preset: forward + backward + AdamW step time of the DynaRend model.

No peer exists for this model; the figure is our own step time (CPU here, the GPU when there is one), on random
inputs of the records' shapes: ``--batch`` samples of ``--points`` points (8192: the tests' records), two
target views x ``--rays`` rays.
Usage: ``python benchmarks/bench_train.py [--preset tiny|paper] [--batch B] [--rays R] [--steps N] [--points N]``.

``--e2e RECORDS`` times ``train()`` end to end instead (``--config``, default ``configs/train_tiny.yaml``: 600 steps
with its evaluations and checkpoints; ``--steps`` overrides) and, beside it, the floor: a bare loop of the same
model's forward, losses, backward and AdamW step on batches made beforehand from the same records (no reading,
logging, evaluation or checkpoints), with the ratio. Wall and process CPU time per step, and the load average,
are printed (the CPU time is what a shared machine's load inflates least).

``--kernels torch auto`` runs the e2e once per choice of the model's CPU kernels (``DYNAREND_ATTENTION_KERNEL`` and
``DYNAREND_TRIPLANE_KERNEL``: ``torch`` is torch's own ops, the code before the C kernels; ``auto`` the default),
``--repeat`` times in alternation (A B A B ...), and prints the median wall time of each and their ratio: the
comparison this machine's drifting speed allows, in one run.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from dynarend_data.model.config import model_config
from dynarend_data.model.dynarend import DynaRend, parameter_counts


def _e2e(records: Path, config: Path, steps: int | None, floor_steps: int) -> float:
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train import loop
    from dynarend_data.train.data import BatchStream

    job = TrainJob.load(config)
    if steps:
        job = job.model_copy(update={"train": job.train.model_copy(update={"steps": steps})})
    tc = job.train
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0 = time.perf_counter(), time.process_time()
        rep = loop.train(job, records, Path(tmp) / "run", log=lambda _m: None, verify=False)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    load1 = os.getloadavg()[0]
    print(f"train() {config.name}: {rep.steps} steps, batch {tc.batch_size}, {tc.rays_per_view} rays/view, threads "
          f"{torch.get_num_threads()}: {wall:.1f} s wall ({wall / rep.steps:.3f} s/step), {cpu:.1f} s CPU "
          f"({cpu / rep.steps:.3f} s/step); held-out PSNR {rep.eval.get('psnr', float('nan')):.2f} dB "
          f"(constant {rep.eval.get('psnr_constant', float('nan')):.2f}); load {load0:.1f} -> {load1:.1f}")
    # the floor: the same model and step on batches made beforehand
    ds = loop.open_records(records, verify=False)
    torch.manual_seed(tc.seed)
    model, lang = loop.build_model(job, ds, torch.device("cpu"))
    opt = loop._optimizer(model, tc.phase, tc)
    prep = loop._prep(job, model.cfg, model.cfg.semantic_dim > 0)
    pos = loop.split_samples(ds.index, tc.holdout_every)[0]
    batches = []
    for _e, _b, batch in BatchStream(ds, pos, prep, batch_size=tc.batch_size, epoch=0):
        batch["lang"], batch["lang_valid"] = lang(batch["instruction"])
        batches.append(batch)
    params = [p for p in model.parameters() if p.requires_grad]

    def step(i: int) -> None:
        batch = batches[i % len(batches)]
        out = model(batch, mode=tc.phase, generator=torch.Generator().manual_seed(i))
        loss, _ = loop.compute_losses(model, out, batch, job, tc.phase)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, tc.grad_clip)
        opt.step()

    step(0)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(floor_steps):
        step(i + 1)
    f_wall, f_cpu = (time.perf_counter() - t0) / floor_steps, (time.process_time() - c0) / floor_steps
    print(f"floor (bare forward + losses + backward + AdamW on {len(batches)} pre-made batches, {floor_steps} "
          f"steps): {f_wall:.3f} s/step wall, {f_cpu:.3f} s/step CPU; load {os.getloadavg()[0]:.1f}")
    print(f"ratio train() / floor: {wall / rep.steps / f_wall:.2f} wall, {cpu / rep.steps / f_cpu:.2f} CPU")
    return wall


def _compare(records: Path, config: Path, steps: int | None, floor_steps: int, kernels: list[str],
             repeat: int) -> None:
    """``_e2e`` per kernel choice, ``repeat`` rounds in alternation; the median wall of each and the ratios."""
    import statistics

    walls: dict[str, list[float]] = {k: [] for k in kernels}
    for r in range(repeat):
        for k in kernels:
            for env in ("DYNAREND_ATTENTION_KERNEL", "DYNAREND_TRIPLANE_KERNEL"):
                os.environ[env] = k
            print(f"--- kernels {k}, round {r + 1}/{repeat}")
            walls[k].append(_e2e(records, config, steps, floor_steps))
    med = {k: statistics.median(v) for k, v in walls.items()}
    base = kernels[0]
    for k in kernels:
        runs = ", ".join(f"{w:.1f}" for w in walls[k])
        print(f"kernels {k}: train() median {med[k]:.1f} s over {len(walls[k])} ({runs})"
              + ("" if k == base else f"; {med[k] / med[base]:.2f}x of {base}"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--rays", type=int, default=32)
    ap.add_argument("--steps", type=int, default=None, help="micro mode: timed steps (5); --e2e: the run's steps")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--points", type=int, default=8192)
    ap.add_argument("--e2e", type=Path, default=None, metavar="RECORDS", help="time train() on these records")
    ap.add_argument("--config", type=Path, default=Path(__file__).resolve().parents[1] / "configs/train_tiny.yaml")
    ap.add_argument("--floor-steps", type=int, default=30)
    ap.add_argument("--kernels", nargs="+", choices=("torch", "c", "auto"), default=None,
                    help="--e2e once per choice of the model's CPU kernels, the first the baseline")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of --kernels, in alternation")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.e2e is not None:
        if a.kernels:
            _compare(a.e2e, a.config, a.steps, a.floor_steps, a.kernels, a.repeat)
        else:
            _e2e(a.e2e, a.config, a.steps, a.floor_steps)
        return
    a.steps = a.steps or 5
    dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    cfg = model_config(a.preset)
    model = DynaRend(cfg).to(dev)
    opt = torch.optim.AdamW(model.phase_parameters("pretrain").values(), lr=1e-4)
    B, N, R = a.batch, a.points, a.rays
    lo, hi = model.lo, model.hi
    g = torch.Generator(device=dev).manual_seed(0)
    pts = lo + torch.rand(B, N, 3, device=dev, generator=g) * (hi - lo) * torch.tensor([1, 1, 0.4], device=dev)
    o = torch.tensor([1.2, 0.0, 1.5], device=dev).expand(B, R, 3)
    d = (lo + torch.rand(B, R, 3, device=dev, generator=g) * (hi - lo) * 0.3) - o
    batch = dict(points=pts, colors=torch.rand(B, N, 3, device=dev, generator=g),
                 point_valid=torch.ones(B, N, dtype=torch.bool, device=dev),
                 lang=torch.randn(B, cfg.language_max_tokens, cfg.language_dim, device=dev, generator=g),
                 lang_valid=torch.ones(B, cfg.language_max_tokens, dtype=torch.bool, device=dev),
                 t_origins=o, t_dirs=d, k_origins=o, k_dirs=d, proprio=torch.ones(B, 1, device=dev))
    amp = dev.type == "cuda"
    times = []
    for i in range(a.steps + 1):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=amp):
            out = model(batch, mode="pretrain", generator=g)
        loss = sum(x.rgb.mean() + x.depth.mean() for br in ("t", "k") for x in out[br] if x is not None)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    times.sort()
    med = times[len(times) // 2]
    print(f"preset {a.preset}: {parameter_counts(model)['total']:,} parameters, device {dev}"
          f"{' (' + torch.cuda.get_device_name() + ')' if dev.type == 'cuda' else ''}, batch {B}, rays {R}/view, "
          f"samples/ray {cfg.coarse_samples}+{cfg.fine_uniform_samples}+{cfg.fine_depth_samples}")
    print(f"  step (fwd+bwd+AdamW) median {med * 1000:.0f} ms over {a.steps}: {B / med:.1f} samples/s")


if __name__ == "__main__":
    main()
