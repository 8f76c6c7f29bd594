"""The evaluation's diagnostics: per-voxel colour oracle, its composite with the model's weights, head colour, band."""

import math

import numpy as np
import pytest
import torch

from dynarend_data.model.triplane import voxel_indices
from dynarend_data.train.data import _valid_pixels, view_rays
from dynarend_data.train.eval import composite_voxel_colours, evaluate, voxel_mean_colours
from dynarend_data.train.loop import _prep, build_model, open_records, split_positions

LO, HI = np.zeros(3), np.ones(3)


def test_voxel_mean_colours_are_per_voxel_means_with_the_cloud_mean_elsewhere():
    n = 4
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.05, 0.2], [0.9, 0.9, 0.9], [1.5, 0.5, 0.5], [0.3, 0.6, 0.99]])
    cols = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.2, 0.4, 0.6], [9.0, 9.0, 9.0], [0.5, 0.5, 0.5]])
    vox = voxel_mean_colours(pts, cols, LO, HI, n)
    assert vox.shape == (64, 3)
    np.testing.assert_allclose(vox[0], [0.5, 0.5, 0.0])  # voxel (0, 0, 0): the first two points
    np.testing.assert_allclose(vox[63], [0.2, 0.4, 0.6])  # (3, 3, 3)
    np.testing.assert_allclose(vox[(1 * n + 2) * n + 3], [0.5, 0.5, 0.5])  # (1, 2, 3)
    inside_mean = cols[[0, 1, 2, 4]].mean(axis=0)  # the point outside the box (x = 1.5) is left out
    np.testing.assert_allclose(vox[(2 * n + 2) * n + 2], inside_mean)  # an empty voxel
    np.testing.assert_allclose(voxel_mean_colours(np.zeros((0, 3)), np.zeros((0, 3)), LO, HI, n), 0.5)


def test_composited_voxel_colours_follow_the_weights():
    n = 4
    vox = np.random.default_rng(0).uniform(size=(n**3, 3))
    o = np.array([[0.6, 0.3, 2.0], [0.1, 0.8, 2.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    t = np.tile(np.linspace(1.0, 2.0, 11), (2, 1))  # z from 1.0 down to 0.0
    surface = 1.7  # z = 0.3: voxel k = 1
    w = np.zeros_like(t)
    w[0, 7] = 1.0  # all of ray 0's weight at its surface sample
    w[1, 7] = 0.5  # half of ray 1's
    comp = composite_voxel_colours(vox, o, d, t, w, LO, HI, n, background=0.2)
    np.testing.assert_allclose(comp[0], vox[(2 * n + 1) * n + 1])  # x 0.6 -> i 2, y 0.3 -> j 1, z 0.3 -> k 1
    np.testing.assert_allclose(comp[1], 0.5 * vox[(0 * n + 3) * n + 1] + 0.5 * 0.2)
    assert t[0, 7] == pytest.approx(surface)
    w_out = np.zeros_like(t)
    w_out[0, 0] = 1.0  # a sample at z = 1.0, on the box face (outside: [lo, hi)) adds no colour
    np.testing.assert_allclose(composite_voxel_colours(vox, o, d, t, w_out, LO, HI, n, 0.2)[0], 0.0)


def _batch(s, prep, lang):
    from dynarend_data.train.data import PrepConfig, collate, prepare_sample

    noaug = PrepConfig(**{**prep.__dict__, "augment": False, "phase": "finetune"})
    b = collate([prepare_sample(s, noaug, 0)])
    b["lang"], b["lang_valid"] = lang(b["instruction"])
    return b


def test_eval_diagnostics_on_the_synthetic_records(train_records, tiny_job):
    job = tiny_job()
    ds = open_records(train_records)
    torch.manual_seed(0)
    model, lang = build_model(job, ds, torch.device("cpu"))
    prep = _prep(job, model.cfg, False)
    held = split_positions(ds.total_samples, 10)[1][:2]
    colour = torch.tensor([0.4, 0.3, 0.2])
    with torch.no_grad():  # a render head whose colour is this one everywhere (its density is untrained)
        model.render_head.rgb.weight.zero_()
        model.render_head.rgb.bias.copy_(torch.logit(colour))
    m = evaluate(model, ds, held, prep, lang, torch.device("cpu"), actions=False).metrics

    # The oracle is a function of the records only: recompute it another way (the model's voxel indices, torch).
    lo, hi, n = np.asarray(prep.lo), np.asarray(prep.hi), model.cfg.grid
    se = se_head = se_comp = band = 0.0
    npx = 0
    for s in ds.iter_positions(held):
        pts = s["points"].astype(np.float64)
        idx, inside = voxel_indices(torch.from_numpy(pts), torch.from_numpy(lo), torch.from_numpy(hi), n)
        cell = ((idx[:, 0] * n + idx[:, 1]) * n + idx[:, 2]).numpy()[inside.numpy()]
        cols = s["colors"].astype(np.float64)[inside.numpy()] / 255.0
        cnt = np.bincount(cell, minlength=n**3)
        sums = np.stack([np.bincount(cell, cols[:, c], minlength=n**3) for c in range(3)], 1)
        means = sums / np.maximum(cnt, 1)[:, None]
        for which in ("t", "k"):
            K = s[f"{which}.intrinsics"][0].astype(np.float64)
            T = s[f"{which}.t_base_cam"][0].astype(np.float64)
            depth = s[f"{which}.depth"][0].astype(np.float32)
            ok = _valid_pixels(depth, s[f"{which}.mask"][0], K, T, lo, hi)
            v, u = np.nonzero(ok)
            o, d = view_rays(K, T, np.stack([u, v], 1))
            surf = o + d * depth[ok][:, None]
            sidx, _ = voxel_indices(torch.from_numpy(surf.astype(np.float64)), torch.from_numpy(lo),
                                    torch.from_numpy(hi), n)
            scell = ((sidx[:, 0] * n + sidx[:, 1]) * n + sidx[:, 2]).numpy()
            # the current cloud covers what the views see (the next keyframe's view: what did not move)
            assert (cnt[scell] > 0).mean() > 0.9
            pred = np.where(cnt[scell, None] > 0, means[scell], cols.mean(0))
            tgt = s[f"{which}.rgb"][0][ok].astype(np.float64) / 255.0
            se += float(((pred - tgt) ** 2).mean(axis=1).sum())
            se_head += float(((colour.numpy() - tgt) ** 2).mean(axis=1).sum())
            # the model's own weights on these rays, rendered here ray by ray (checks the pixel order in evaluate)
            planes = model.encode(_batch(s, prep, lang), mask_ratio=0.0)[0 if which == "t" else 1]
            with torch.no_grad():
                _, fine = model.render(planes, torch.from_numpy(o)[None], torch.from_numpy(d)[None],
                                       deterministic=True)
            ts, ws = fine.t[0].numpy().astype(np.float64), fine.weights[0].numpy().astype(np.float64)
            vox = np.where(cnt[:, None] > 0, means, cols.mean(0))
            comp = composite_voxel_colours(vox, o, d, ts, ws, lo, hi, n, model.cfg.background)
            se_comp += float(((comp - tgt) ** 2).mean(axis=1).sum())
            band += float((ws * (np.abs(ts - depth[ok][:, None]) < 0.03)).sum())
            npx += len(tgt)
    assert m["psnr_voxel_oracle"] == pytest.approx(10 * math.log10(npx / se), abs=1e-6)
    # the data's truth: voxel colours explain these views far better than one colour (26.8 vs 23.0 dB held out)
    assert m["psnr_voxel_oracle"] > m["psnr_constant"] + 2.0, m
    assert m["psnr_head_surface"] == pytest.approx(10 * math.log10(npx / se_head), abs=1e-4)
    assert m["psnr_voxel_oracle_weights"] == pytest.approx(10 * math.log10(npx / se_comp), abs=1e-3)
    assert m["surface_weight"] == pytest.approx(band / npx, abs=1e-4)
    # an untrained density is spread along every ray
    assert 0.0 <= m["surface_weight"] < 0.3, m
    assert m["psnr_voxel_oracle_weights"] < m["psnr_voxel_oracle"] - 1.0, m
