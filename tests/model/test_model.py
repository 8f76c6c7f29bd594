import math

import numpy as np
import pytest
import torch

from dynarend_data.errors import ConfigError
from dynarend_data.model.action import (
    ActionDecoder,
    bins_to_quat_xyzw,
    heatmap_targets,
    quat_to_bins,
    rotation_error_deg,
)
from dynarend_data.model.config import model_config
from dynarend_data.model.dynarend import DynaRend, parameter_counts
from dynarend_data.model.losses import masked_mse, silog, termination
from dynarend_data.model.render import composite, ray_box, render_rays
from dynarend_data.model.transformer import Rope3, rope_sections, triplane_positions
from dynarend_data.model.triplane import TriplaneMasker, points_to_triplane, voxel_max_pool

torch.set_num_threads(1)
LO = torch.tensor([-0.3, -0.5, 0.6])
HI = torch.tensor([0.7, 0.5, 1.6])


def _batch(cfg, B=2, N=300, R=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = LO + torch.rand(B, N, 3, generator=g) * (HI - LO) * torch.tensor([1.0, 1.0, 0.5])
    origin = torch.tensor([1.2, 0.0, 1.5])
    target = LO + torch.rand(B, R, 3, generator=g) * (HI - LO) * torch.tensor([1.0, 1.0, 0.3])
    dirs = target - origin
    dirs = dirs / (-dirs[..., :1])  # any scale: unit camera z is not needed by the renderer
    return dict(points=pts, colors=torch.rand(B, N, 3, generator=g), point_valid=torch.ones(B, N, dtype=torch.bool),
                lang=torch.randn(B, 5, cfg.language_dim, generator=g),
                lang_valid=torch.tensor([[True] * 5, [True] * 3 + [False] * 2])[:B],
                t_origins=origin.expand(B, R, 3), t_dirs=dirs, k_origins=origin.expand(B, R, 3), k_dirs=dirs,
                action_pos=LO + torch.rand(B, 3, generator=g) * (HI - LO), proprio=torch.tensor([[1.0], [-1.0]])[:B])


def assert_one_step_close_with_either_kernel(env: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """One pretraining forward + backward of the tiny model with ``env`` = torch and = c: the same gradients within
    float32 rounding (tests/model/test_attention_c.py, test_triplane_c.py)."""
    cfg = model_config("tiny", coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4)
    batch = _batch(cfg, N=500)
    grads = {}
    for kernel in ("torch", "c"):
        monkeypatch.setenv(env, kernel)
        torch.manual_seed(0)
        model = DynaRend(cfg)
        out = model(batch, mode="pretrain", generator=torch.Generator().manual_seed(1))
        loss = torch.stack([o.rgb.square().sum() + o.depth.sum() for br in ("t", "k") for o in out[br]
                            if o is not None]).sum()
        loss.backward()
        grads[kernel] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    assert grads["c"].keys() == grads["torch"].keys() and "point_encoder.mlp.0.weight" in grads["c"]
    for name, gt in grads["torch"].items():
        torch.testing.assert_close(grads["c"][name], gt, rtol=1e-3, atol=1e-6 * float(gt.abs().max()) + 1e-9,
                                   msg=name)


def test_gradient_reaches_every_parameter_in_both_phases():
    cfg = model_config("tiny", semantic_dim=4, coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4)
    model = DynaRend(cfg)
    b = _batch(cfg)
    out = model(b, mode="pretrain", generator=torch.Generator().manual_seed(1))
    assert out["mask"].sum(dim=1).tolist() == [round(cfg.mask_ratio * cfg.tokens)] * 2
    loss = sum(o.rgb.sum() + o.depth.sum() + o.semantic.sum() for br in ("t", "k") for o in out[br])
    loss.backward()
    for n, p in model.phase_parameters("pretrain").items():
        assert p.grad is not None and p.grad.abs().sum() > 0, n
    model.zero_grad(set_to_none=True)
    out = model(b, mode="finetune")
    (out["heatmaps"].logsumexp(dim=(2, 3)).sum() + out["rot"].sum() + out["grip"].sum()).backward()
    for n, p in model.phase_parameters("finetune").items():
        assert p.grad is not None and p.grad.abs().sum() > 0, n
    assert model.masker.mask_token.grad is None and model.render_head.density.weight.grad is None


def test_masked_out_samples_and_missing_rays_get_zero_weight():
    cfg = model_config("tiny", coarse_samples=16, fine_depth_samples=4, fine_uniform_samples=4)
    model = DynaRend(cfg).eval()
    b = _batch(cfg, B=1, R=3)
    planes = model.encode(b, mask_ratio=1.0)[0]  # even a fully masked triplane renders only inside the box
    o = torch.tensor([[[5.0, 5.0, 5.0]] * 3])
    d = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])  # pointing away from the box
    c, f = model.render(planes, o, d, deterministic=True)
    for out in (c, f):
        assert torch.count_nonzero(out.weights) == 0 and torch.all(out.acc == 0)
        assert torch.allclose(out.rgb, torch.full_like(out.rgb, cfg.background))
    assert not ray_box(o, d, LO, HI)[2].any()


def test_composite_weights_sum_to_at_most_one():
    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(64, 50, generator=g) * torch.logspace(-2, 4, 64).unsqueeze(1)
    t = torch.sort(torch.rand(64, 50, generator=g) * 2 + 0.5, dim=-1).values
    w, acc = composite(sigma, t, torch.full((64,), 2.6), torch.rand(64) + 0.5)
    assert torch.all(w >= 0) and torch.all(acc <= 1 + 1e-6) and acc.max() > 0.999


class _PlaneHead(torch.nn.Module):
    """An analytic density: opaque below z = z0 (the triplane's single channel carries the point's z)."""

    def __init__(self, z0):
        super().__init__()
        self.z0 = z0

    def forward(self, feats, viewdir):
        z = feats[..., 0]
        sigma = 1e4 * (z < self.z0).float()
        return sigma, torch.ones(*z.shape, 3) * 0.5, None


@pytest.mark.parametrize("mode", ["importance", "stratified"])
def test_rendered_depth_of_an_analytic_plane(mode):
    n = 16
    zc = LO[2] + (torch.arange(n) + 0.5) / n * (HI[2] - LO[2])  # cell centres along z
    f_xy = torch.zeros(1, 1, n, n)
    f_xz = zc.view(1, 1, 1, n).expand(1, 1, n, n).contiguous()  # cols = z: bilinear reproduces z exactly inside
    f_yz = torch.zeros(1, 1, n, n)
    z0 = 0.95
    origin = torch.tensor([0.2, 0.0, 1.5])
    tgt = torch.tensor([[0.0, -0.2, z0], [0.4, 0.3, z0], [0.1, 0.1, z0]])
    R_cam = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # camera looking down -z
    d_base = tgt - origin
    d_cam = d_base @ R_cam  # R^T d
    d_base = (d_cam / d_cam[:, 2:]) @ R_cam.T  # unit camera z
    true_t = (origin[2] - z0) / 1.0  # the z-depth in the camera = height above the plane
    head = _PlaneHead(z0)
    coarse, fine = render_rays(head, (f_xy, f_xz, f_yz), origin.expand(1, 3, 3), d_base.unsqueeze(0), LO, HI,
                               coarse=64, fine_uniform=32, fine_depth=32, fine_mode=mode, depth_std=0.01,
                               background=0.0, deterministic=True)
    t_near, t_far, hit = ray_box(origin.expand(1, 3, 3), d_base.unsqueeze(0), LO, HI)
    spacing = (t_far - t_near) / 64
    assert hit.all()
    assert torch.all((coarse.depth - true_t).abs() <= spacing + 1e-4)
    assert torch.all((fine.depth - true_t).abs() <= spacing + 1e-4)
    assert torch.all(coarse.acc > 0.999) and torch.all(coarse.weights.sum(-1) <= 1 + 1e-6)


def test_voxel_pooling_equals_direct_plane_scatter_and_drops_outside_points():
    g = torch.Generator().manual_seed(0)
    pts = LO - 0.2 + torch.rand(2, 500, 3, generator=g) * (HI - LO + 0.4)
    feats = torch.randn(2, 500, 5, generator=g)
    valid = torch.rand(2, 500, generator=g) > 0.1
    a = points_to_triplane(feats, pts, valid, LO, HI, 8)
    _, *b = voxel_max_pool(feats, pts, valid, LO, HI, 8)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    # a single point lands in the right cells of all three planes
    p = torch.tensor([[[0.05, 0.3, 1.0]]])
    f = torch.tensor([[[7.0]]])
    xy, xz, yz = points_to_triplane(f, p, torch.ones(1, 1, dtype=torch.bool), LO, HI, 4)
    i, j, k = 1, 3, 1
    assert xy[0, 0, i, j] == 7 and xz[0, 0, i, k] == 7 and yz[0, 0, j, k] == 7 and xy.sum() == 7


def test_masker_counts_and_token():
    m = TriplaneMasker(4)
    x = torch.randn(3, 10, 4)
    out, mask = m(x, 0.3, torch.Generator().manual_seed(0))
    assert mask.sum(dim=1).tolist() == [3, 3, 3]
    assert torch.allclose(out[mask], m.mask_token.expand(9, 4)) and torch.equal(out[~mask], x[~mask])


def test_rope_three_sections_are_relative_per_axis():
    assert rope_sections(64) == (11, 11, 10) and rope_sections(12) == (2, 2, 2)
    rope = Rope3(12, 100.0)
    g = torch.Generator().manual_seed(0)
    q, k = torch.randn(1, 12, generator=g), torch.randn(1, 12, generator=g)
    def dot(pq, pk):
        cq, sq = rope.angles(torch.tensor([pq], dtype=torch.float32))
        ck, sk = rope.angles(torch.tensor([pk], dtype=torch.float32))
        return float((Rope3.rotate(q, cq, sq) * Rope3.rotate(k, ck, sk)).sum())
    assert dot([1, 2, 3], [4, 0, 7]) == pytest.approx(dot([5, 5, 5], [8, 3, 9]), abs=1e-5)
    assert dot([1, 2, 3], [4, 0, 7]) != pytest.approx(dot([1, 2, 3], [4, 0, 8]), abs=1e-3)
    pos = triplane_positions(4)
    assert pos.shape == (48, 3) and torch.all(pos[:16, 2] == 1.5) and torch.all(pos[16:32, 1] == 1.5)


def _expected_paper_params(cfg):
    C, hd, L, H = cfg.width, cfg.head_dim, cfg.language_dim, cfg.mlp_hidden
    lin = lambda i, o: i * o + o  # noqa: E731
    pe, d = 0, 6
    for h in cfg.point_hidden:
        pe += lin(d, h) + 2 * h
        d = h
    pe += lin(d, C)
    block = 2 * C + lin(C, 3 * C) + lin(C, C) + 2 * hd + 2 * C + 2 * lin(C, H) + lin(H, C)
    enc = lambda n: lin(L, C) + n * block + 2 * C  # noqa: E731
    rw = cfg.render_width
    head = cfg.render_layers * (2 * lin(rw, rw) + 2 * rw) + lin(rw, 1) + lin(rw + 3, 3)
    h, s = cfg.action_hidden, cfg.heatmap_res // cfg.grid
    act = (C * h * 9 + h) + lin(h, h * s * s) + (h * 9 + 1) + lin(C, h) + lin(h, h) + lin(h, 3 * cfg.rotation_bins + 2)
    return {"point_encoder": pe, "recon": enc(cfg.recon_layers), "pred": enc(cfg.pred_layers), "render_head": head,
            "action": act, "mask_token": C, "plane_embed": 3 * C,
            "proprio": lin(1, C) if cfg.proprio == "gripper" else 0}


def test_paper_preset_parameter_count_and_one_cpu_step():
    cfg = model_config("paper")
    assert (cfg.width, cfg.heads, cfg.recon_layers, cfg.pred_layers, cfg.render_width, cfg.grid) == \
        (768, 12, 4, 4, 768, 16)
    assert (cfg.coarse_samples, cfg.fine_depth_samples, cfg.fine_uniform_samples) == (128, 64, 64)
    model = DynaRend(cfg)
    counts = parameter_counts(model)
    exp = _expected_paper_params(cfg)
    for k, v in exp.items():
        assert counts.get(k, 0) == v, k
    assert counts["total"] == sum(exp.values())
    b = _batch(cfg, B=1, N=200, R=4)
    out = model(b, mode="pretrain", generator=torch.Generator().manual_seed(0))
    (out["t"][1].rgb.mean() + out["k"][1].depth.mean()).backward()
    assert model.recon.blocks[0].attn.qkv.weight.grad is not None


def test_action_targets_decode_and_rotation_bins():
    pos = torch.tensor([[0.123, -0.2, 1.31], [-0.25, 0.45, 0.65]])
    tgt = heatmap_targets(pos, LO, HI, 64, 1.5)
    assert torch.allclose(tgt.sum(dim=(2, 3)), torch.ones(2, 3))
    dec = ActionDecoder.decode_position(torch.log(tgt + 1e-12), LO, HI)
    assert torch.all((dec - pos).abs() <= (HI - LO) / 64 + 1e-6)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    bins = quat_to_bins(q, 5.0)
    assert bins.min() >= 0 and bins.max() < 72
    err = rotation_error_deg(bins, q, 5.0)
    assert np.all(err < 2.5 * math.sqrt(3) + 1e-6)
    assert np.array_equal(quat_to_bins(bins_to_quat_xyzw(bins, 5.0), 5.0), bins)


def test_losses():
    p = torch.tensor([1.0, 2.0, 4.0])
    assert float(silog(p, 2 * p, torch.ones(3, dtype=torch.bool), variance_focus=1.0)) == pytest.approx(0.0, abs=0.02)
    assert float(silog(p, 2 * p, torch.ones(3, dtype=torch.bool), variance_focus=0.0)) == \
        pytest.approx(10 * math.log(2), rel=1e-3)
    assert float(masked_mse(torch.zeros(2, 3), torch.ones(2, 3), torch.tensor([True, False]))) == 1.0


def test_termination_loss_prefers_weight_at_the_measured_depth():
    t = torch.linspace(0.5, 1.5, 64).expand(2, 64)
    at = torch.exp(-0.5 * ((t - 1.0) / 0.02) ** 2)
    at = at / at.sum(-1, keepdim=True)  # the weight where the Gaussian target puts it
    off = torch.zeros(2, 64)
    off[:, 10] = 1.0  # t = 0.659
    spread = torch.full((2, 64), 1 / 64)
    d = torch.tensor([1.0, 1.0])
    m = torch.ones(2, dtype=torch.bool)
    l_at, l_off, l_spread = (float(termination(w, t, d, m)) for w in (at, off, spread))
    # the entropy of the target (~1.3), -log(1/64) = 4.2, -log(1e-5) = 11.5 (no weight near the surface)
    assert l_at < 2.0 < 4.0 < l_spread < 4.3 < 11.0 < l_off
    # rays without a measured depth or outside the mask do not count
    assert float(termination(off, t, torch.tensor([1.0, 0.0]), torch.tensor([False, True]))) == 0.0
    assert float(termination(at, t, d, torch.tensor([True, False]))) == pytest.approx(l_at)


def test_bad_model_config_is_a_config_error_naming_the_field():
    with pytest.raises(ConfigError, match="width"):
        model_config("tiny", width=50)
    with pytest.raises(ConfigError, match="preset"):
        model_config("huge")
    with pytest.raises(ConfigError, match="heatmap_res"):
        model_config("tiny", heatmap_res=60)


def test_proprio_input_starts_as_no_input_and_then_changes_the_output():
    """``proprio = gripper`` (RVT / PerAct practice) adds a zero-initialised projection of the gripper state to every
    token: at initialisation (and after loading a checkpoint trained without it) the model ignores it; once its
    weights move, the open and closed states give different triplanes; a batch without it is an error."""
    cfg = model_config("tiny", coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4)
    model = DynaRend(cfg).eval()
    b = _batch(cfg)
    flipped = {**b, "proprio": -b["proprio"]}
    with torch.no_grad():
        a = model(b, mode="finetune")["heatmaps"]
        assert torch.equal(a, model(flipped, mode="finetune")["heatmaps"])
        old = DynaRend(cfg.model_copy(update={"proprio": "none"})).eval()
        missing, unexpected = model.load_state_dict(old.state_dict(), strict=False)
        assert sorted(missing) == ["proprio.bias", "proprio.weight"] and not unexpected
        b_old = {k: v for k, v in b.items() if k != "proprio"}
        assert torch.allclose(old(b_old, mode="finetune")["heatmaps"], model(b, mode="finetune")["heatmaps"])
        model.proprio.weight.fill_(0.5)
        assert not torch.allclose(model(b, mode="finetune")["heatmaps"], model(flipped, mode="finetune")["heatmaps"])
    with pytest.raises(ValueError, match="proprio"):
        model(b_old, mode="finetune")
