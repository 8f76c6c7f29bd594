"""Training throughput per preset: forward + backward + AdamW step time of the DynaRend model.

No peer exists for this model; the figure is our own step time (CPU here, the GPU when there is one), on random
inputs of the records' shapes: ``--batch`` samples of ``--points`` points (8192: the tests' records), two
target views x ``--rays`` rays.
Usage: ``python benchmarks/bench_train.py [--preset tiny|paper] [--batch B] [--rays R] [--steps N] [--points N]``.
"""

from __future__ import annotations

import argparse
import time

import torch

from dynarend_data.model.config import model_config
from dynarend_data.model.dynarend import DynaRend, parameter_counts


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--rays", type=int, default=32)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--points", type=int, default=8192)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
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
