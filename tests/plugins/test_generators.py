"""Novel-view generators: none, opencv-inpaint, diffusers-inpaint (a tiny pipeline), see3d (a stand-in checkout)."""

from __future__ import annotations

import sys
import textwrap

import numpy as np
import pytest

from dynarend_data.augment.generators import NovelViewGenerator, WarpedTrajectory
from dynarend_data.errors import AugmentError, ConfigError, MissingDependencyError
from dynarend_data.plugins import get_generator


def _warped(F=3, H=64, W=64, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    truth = np.stack([(xx * 4) % 256, (yy * 4) % 256, np.full_like(xx, 128)], -1).astype(np.uint8)
    truth = np.broadcast_to(truth, (F, H, W, 3)).copy()
    mask = np.ones((F, H, W), bool)
    mask[:, 20:30, 10:40] = False
    mask[1, :, 50:] = False
    mask &= rng.random((F, H, W)) > 0.05
    rgb = np.where(mask[..., None], truth, 0).astype(np.uint8)
    depth = np.where(mask, 1.0, 0).astype(np.float32)
    poses = np.broadcast_to(np.eye(4), (F, 4, 4)).copy()
    K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    return WarpedTrajectory(rgb=rgb, depth=depth, mask=mask, K=K, poses=poses), truth


def _psnr(a, b, sel):
    return 10 * np.log10(255**2 / np.mean((a[sel].astype(float) - b[sel].astype(float)) ** 2))


def test_warped_trajectory_checks_shapes():
    w, _ = _warped()
    with pytest.raises(AugmentError, match="rgb: expected shape"):
        WarpedTrajectory(rgb=w.rgb[:, :10], depth=w.depth, mask=w.mask, K=w.K, poses=w.poses)


@pytest.mark.parametrize("method", ["telea", "ns"])
def test_opencv_inpaint_fills_holes(method):
    w, truth = _warped()
    gen = get_generator("opencv-inpaint", method=method)
    assert isinstance(gen, NovelViewGenerator) and gen.device == "cpu"
    out = gen.generate(truth[0], w)
    assert out.shape == w.rgb.shape and out.dtype == np.uint8
    assert np.array_equal(out[w.mask], w.rgb[w.mask])  # known pixels untouched
    holes = ~w.mask
    assert _psnr(out, truth, holes) > _psnr(w.rgb, truth, holes) + 10
    assert np.array_equal(out, gen.generate(truth[0], w))
    none = get_generator("none").generate(truth[0], w)
    assert np.array_equal(none, w.rgb)
    with pytest.raises(ConfigError, match="method must be telea or ns"):
        get_generator("opencv-inpaint", method="fast")


def test_diffusers_inpaint_tiny_pipeline(tiny_sd_inpaint_dir):
    w, truth = _warped(F=3)
    gen = get_generator("diffusers-inpaint", model=str(tiny_sd_inpaint_dir), steps=2, batch_size=2, seed=3)
    assert isinstance(gen, NovelViewGenerator) and gen.config()["dtype"] == "float32"
    out = gen.generate(truth[0], w)
    assert out.shape == w.rgb.shape and out.dtype == np.uint8
    holes = ~w.mask
    import cv2

    grown = np.stack([cv2.dilate(h.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))) > 0
                      for h in holes])
    assert np.array_equal(out[~grown], w.rgb[~grown])  # outside the dilated holes: exactly the warp
    assert out[holes].std() > 0  # something was painted
    assert np.array_equal(out, gen.generate(truth[0], w))  # same seed, same views
    other = get_generator("diffusers-inpaint", model=str(tiny_sd_inpaint_dir), steps=2, seed=4).generate(truth[0], w)
    assert not np.array_equal(other, out)
    sized = get_generator("diffusers-inpaint", model=str(tiny_sd_inpaint_dir), steps=1, size=32).generate(truth[0], w)
    assert sized.shape == w.rgb.shape
    with pytest.raises(ConfigError, match="cannot load an inpainting pipeline"):
        get_generator("diffusers-inpaint", model=str(tiny_sd_inpaint_dir / "nope"), local_files_only=True)


def test_diffusers_missing_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "diffusers", None)
    with pytest.raises(MissingDependencyError, match=r"pip install 'dynarend-data\[diffusers\]'"):
        get_generator("diffusers-inpaint", model="x")


FAKE_SEE3D = '''
import argparse, glob, os
import numpy as np
from PIL import Image
p = argparse.ArgumentParser()
p.add_argument("--single_view", action="store_true"); p.add_argument("--super_resolution", action="store_true")
for a in ("--base_model_path", "--source_imgs_dir", "--warp_root_dir", "--output_dir"):
    p.add_argument(a)
a = p.parse_args()
assert os.path.isdir(a.base_model_path + "/unet/single/ema-checkpoint") and a.single_view
ref = np.asarray(Image.open(glob.glob(a.source_imgs_dir + "*.png")[0]).convert("RGB"))
os.makedirs(a.output_dir, exist_ok=True)
for w in sorted(glob.glob(os.path.join(a.warp_root_dir, "warp_*"))):
    name = os.path.basename(w)
    img = np.asarray(Image.open(w).convert("RGB")).copy()
    m = np.asarray(Image.open(os.path.join(a.warp_root_dir, name.replace("warp", "mask"))).convert("L")) > 127
    img[~m] = ref[~m]  # "generate" the holes from the reference
    Image.fromarray(img).resize((512, 512)).save(os.path.join(a.output_dir, "predict_" + name + ".jpg"), quality=98)
'''


def test_see3d_adapter(tmp_path):
    with pytest.raises(ConfigError, match=r"needs checkout=DIR.*github.com/baaivision/See3D.*missing: checkout, "
                                          r"weights"):
        get_generator("see3d")
    co, weights = tmp_path / "See3D", tmp_path / "MVD_weights"
    co.mkdir()
    with pytest.raises(ConfigError, match=r"has no inference\.py"):
        get_generator("see3d", checkout=str(co), weights=str(weights))
    (co / "inference.py").write_text(textwrap.dedent(FAKE_SEE3D))
    with pytest.raises(ConfigError, match=r"lacks tokenizer, unet/single/ema-checkpoint, unet/SR/ema-checkpoint"):
        get_generator("see3d", checkout=str(co), weights=str(weights))
    for sub in ("tokenizer", "unet/single/ema-checkpoint", "unet/SR/ema-checkpoint"):
        (weights / sub).mkdir(parents=True)
    gen = get_generator("see3d", checkout=str(co), weights=str(weights), device="cpu")
    w, truth = _warped(F=2)
    out = gen.generate(truth[0], w)
    assert out.shape == w.rgb.shape and out.dtype == np.uint8
    assert np.array_equal(out[w.mask], w.rgb[w.mask])
    assert _psnr(out, truth, ~w.mask) > 30  # the stand-in copies the reference (= truth) into the holes
    (co / "inference.py").write_text("import sys; print('CUDA out of memory', file=sys.stderr); sys.exit(3)")
    with pytest.raises(AugmentError, match=r"exited 3:\nCUDA out of memory"):
        gen.generate(truth[0], w)
