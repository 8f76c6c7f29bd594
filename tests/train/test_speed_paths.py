"""The trainer's fast paths compute what the plain ones do (issue 21, "Trainer speed"): the fine pass reuses the
coarse samples' head outputs, the render head broadcasts the view direction, decoded samples are cached."""

from __future__ import annotations

import numpy as np
import torch

from dynarend_data.model.render import RenderHead, composite, ray_box, render_rays, sample_triplane
from dynarend_data.model.triplane import normalize_points
from dynarend_data.train.data import BatchStream, PrepConfig, SampleCache
from dynarend_data.train.loop import open_records, split_positions

LO, HI = torch.tensor([-0.3, -0.5, 0.6]), torch.tensor([0.7, 0.5, 1.6])


def _scene(seed: int = 0) -> tuple[RenderHead, tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    head = RenderHead(16, 16, 2, 0)
    planes = tuple(torch.randn(2, 16, 16, 16, generator=g).requires_grad_() for _ in range(3))
    o = torch.tensor([1.2, 0.0, 1.5]).expand(2, 24, 3)
    d = LO + torch.rand(2, 24, 3, generator=g) * (HI - LO) - o
    return head, planes, o, d


def _reference_fine(head: RenderHead, planes: tuple[torch.Tensor, ...], o: torch.Tensor, d: torch.Tensor,
                    t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The fine pass as the head evaluated afresh at every sample ``t (B, R, S)`` (the definition)."""
    B, R, S = t.shape
    _, t_far, hit = ray_box(o, d, LO, HI)
    pts = o.unsqueeze(2) + d.unsqueeze(2) * t.unsqueeze(-1)
    inside = ((pts >= LO) & (pts <= HI)).all(dim=-1) & hit.unsqueeze(-1)
    feats = sample_triplane(planes, normalize_points(pts, LO, HI).reshape(B, R * S, 3)).reshape(B, R, S, -1)
    n = d.norm(dim=-1)
    sigma, rgb, _ = head(feats, (d / n.unsqueeze(-1)).unsqueeze(2).expand(B, R, S, 3))
    w, acc = composite(sigma * inside, t, t_far, n)
    return (w.unsqueeze(-1) * rgb).sum(dim=2), (w * t).sum(dim=-1) + (1.0 - acc) * t_far


def test_fine_pass_reuses_the_coarse_samples_and_equals_evaluating_the_union():
    head, planes, o, d = _scene()
    seen: list[int] = []
    head.blocks.register_forward_hook(lambda _m, inp, _o: seen.append(inp[0].shape[:-1].numel()))
    for det in (True, False):
        seen.clear()
        gen = torch.Generator().manual_seed(3)
        _, fine = render_rays(head, planes, o, d, LO, HI, coarse=32, fine_uniform=16, fine_depth=16,
                                   fine_mode="importance", depth_std=0.01, background=0.0, deterministic=det,
                                   generator=gen)
        assert fine is not None
        # the head ran on 32 coarse + 32 new samples per ray, not 32 + 64
        assert seen == [2 * 24 * 32, 2 * 24 * 32]
        assert fine.t.shape == (2, 24, 64) and bool((fine.t[..., 1:] >= fine.t[..., :-1]).all())
        rgb, depth = _reference_fine(head, planes, o, d, fine.t.detach())
        assert float((fine.rgb - rgb).abs().max().detach()) < 1e-6
        assert float((fine.depth - depth).abs().max().detach()) < 1e-5
        # the same gradient as the definition: the coarse samples get the fine loss's share through the reuse
        g_fast = torch.autograd.grad(fine.rgb.square().sum() + fine.depth.sum(), [*planes, *head.parameters()])
        g_ref = torch.autograd.grad(rgb.square().sum() + depth.sum(), [*planes, *head.parameters()])
        for a, b in zip(g_fast, g_ref, strict=True):
            assert float((a - b).abs().max()) <= 1e-5 * max(1.0, float(b.abs().max()))


def test_forward_rays_equals_forward_on_the_expanded_direction():
    head, _, _, d = _scene(1)
    head.semantic = torch.nn.Linear(16 + 3, 5)
    feats = torch.randn(2, 24, 7, 16)
    viewdir = d / d.norm(dim=-1, keepdim=True)
    fast = head.forward_rays(feats, viewdir)
    ref = head(feats, viewdir.unsqueeze(2).expand(2, 24, 7, 3))
    for a, b in zip(fast, ref, strict=True):
        assert a is not None and b is not None and a.shape == b.shape
        assert float((a - b).abs().max().detach()) < 1e-6


def test_sample_cache_decodes_each_sample_once_and_gives_the_same_batches(train_records):
    ds = open_records(train_records, verify=False)
    pos = split_positions(ds.total_samples, 10)[0]
    prep = PrepConfig(lo=(-0.3, -0.5, 0.6), hi=(0.7, 0.5, 1.6), phase="pretrain", rays_per_view=8, augment=True,
                      aug_translation=0.125, aug_rotation_deg=45, rotation_bin_deg=5.0, seed=1)
    reads: list[int] = []
    plain = ds.iter_positions

    def counted(positions):  # the reader itself, counting the samples it decodes
        reads.append(len(positions))
        return plain(positions)

    ds.iter_positions = counted  # type: ignore[method-assign]
    cache = SampleCache()
    seen: set[int] = set()
    for epoch in (0, 1):
        ref = [x for _, _, x in BatchStream(ds, pos, prep, batch_size=4, epoch=epoch)]
        n_before = sum(reads)
        got = [x for _, _, x in BatchStream(ds, pos, prep, batch_size=4, epoch=epoch, cache=cache)]
        used = {int(g) for x in ref for g in x["index"]}
        # each sample is decoded the first time a batch uses it, never again
        assert sum(reads) - n_before == len(used - seen)
        seen |= used
        assert len(got) == len(ref) == len(pos) // 4 == 11  # 45 training samples, the remainder dropped
        for a, b in zip(got, ref, strict=True):
            assert a["index"].tolist() == b["index"].tolist()
            for k in ("points", "t_rgb", "t_origins", "k_dirs", "k_depth"):
                assert torch.equal(a[k], b[k])
    assert set(cache.samples) == seen and 44 <= len(seen) <= 45
    first = next(iter(cache.samples.values()))
    assert SampleCache.fits(first, len(pos)) and not SampleCache.fits(first, len(pos), budget=1000)
    assert np.asarray(first["points"]).shape[0] > 0
