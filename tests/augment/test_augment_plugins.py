"""The augment stage with plugins: every trajectory completed, quality against the truth, content cache, CLI with
a real third-party plugin distribution, missing optional dependencies, records reading the outputs."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from dynarend_data.augment.generators.base import read_image
from dynarend_data.augment.stage import AugmentConfig, run_augment
from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.formats import AugmentTrajectory
from dynarend_data.geometry.cameras import CameraIntrinsics

DYNAREND = Path(sys.executable).with_name("dynarend")
R = 64  # rendered views are 64x64: fast, still measurable


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode
    from dynarend_data.synthetic.run import synthesize

    root = tmp_path_factory.mktemp("augp")
    cfg = SynthConfig(seed=3, duration_s=3.0, width=160, height=120, camera_rate_hz=10.0, robot_rate_hz=50.0)
    rec = synthesize([cfg], root / "rec", "mcap").episodes[0].recording
    run_ingest(IngestConfig(), [rec], root / "ds")
    run_keyframes(KeyframeConfig(), root / "ds")
    run_augment(AugmentConfig(trajectories=1, frames=3, resolution=R, seed=1), root / "ds")  # the warps, once
    return root / "ds", generate_episode(cfg)


def _copy(dataset, tmp_path):
    work = tmp_path / "ds"
    shutil.copytree(dataset, work)
    return work


def _trajectories(work):
    return sorted((work / "augment").glob("*/*/*/poses.json"))


def _psnr(a, b, sel):
    return 10 * np.log10(255**2 / np.mean((a[sel].astype(float) - b[sel].astype(float)) ** 2))


def test_opencv_inpaint_and_rendered_fill_every_trajectory(dataset, tmp_path):
    ds, ep = dataset
    work = _copy(ds, tmp_path)
    cfg = AugmentConfig(trajectories=1, frames=3, resolution=R, seed=1, generator="opencv-inpaint", depth="rendered")
    assert cfg.warp_hash() == AugmentConfig(trajectories=1, frames=3, resolution=R, seed=1).warp_hash()
    report = run_augment(cfg, work)
    trajs = _trajectories(work)
    assert report.written == 0 and report.skipped_done == len(trajs) > 0  # the warps were already there
    assert report.generated == report.depth_estimated == len(trajs)
    reader = EpisodeReader(next((work / "episodes").iterdir()))
    gains, rel_filled = [], []
    for p in trajs:
        d, meta = p.parent, AugmentTrajectory.load(p)
        assert [o.folder for o in meta.outputs] == ["depth/rendered", "generated/opencv-inpaint"]
        assert all(o.generated for o in meta.outputs)
        K = CameraIntrinsics.from_K(np.array(meta.calibration.K), R, R)
        t_ns = int(reader.state()["t_ns"][meta.keyframe])
        for n in range(3):
            truth = ep.render(K, np.array(meta.poses[n]), t_ns)
            mask = read_image(d / "warp" / "mask" / f"{n:02d}.png", "gray") > 127
            gen = read_image(d / "generated" / "opencv-inpaint" / "rgb" / f"{n:02d}.png", "rgb")
            warp = read_image(d / "warp" / "rgb" / f"{n:02d}.png", "rgb")
            depth = read_image(d / "depth" / "rendered" / f"{n:02d}.png", "depth") / 1000.0
            conf = read_image(d / "depth" / "rendered" / "confidence" / f"{n:02d}.png", "gray")
            assert np.array_equal(gen[mask], warp[mask]) and (depth > 0).all() and (conf[mask] == 255).all()
            holes = ~mask & (truth.depth_m > 0)
            if holes.sum() > 20:
                gains.append(_psnr(gen, truth.rgb, holes) - _psnr(warp, truth.rgb, holes))
                rel = np.abs(depth[holes] - truth.depth_m[holes]) / truth.depth_m[holes]
                rel_filled.append(rel.mean())
    assert gains and np.median(gains) > 3.0, gains  # filled holes are much closer to the truth than black ones
    assert np.median(rel_filled) < 0.5, rel_filled  # (warped depth there is 0: AbsRel 1)
    # a rerun finds everything in the cache; other generator arguments redo the generator and the depth
    again = run_augment(cfg, work)
    assert (again.generated, again.generated_cached, again.depth_estimated, again.depth_cached) == \
        (0, len(trajs), 0, len(trajs))
    ns = run_augment(cfg.model_copy(update={"generator_args": {"method": "ns"}}), work)
    assert ns.generated == ns.depth_estimated == len(trajs) and ns.written == 0
    cfgjson = (trajs[0].parent / "generated" / "opencv-inpaint" / "config.json").read_text()
    assert '"method": "ns"' in cfgjson
    # a half-deleted output is redone, not trusted
    (trajs[0].parent / "generated" / "opencv-inpaint" / "rgb" / "01.png").unlink()
    fix = run_augment(cfg.model_copy(update={"generator_args": {"method": "ns"}}), work)
    assert fix.generated == 1 and fix.generated_cached == len(trajs) - 1
    # the records writer picks them up
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    rec = build_records(RecordsConfig(resolution=32, max_points=500, generated_views=1), work, tmp_path / "rec")
    assert rec.samples > 0
    import json
    import tarfile

    with tarfile.open(next((tmp_path / "rec").glob("shard-*.tar"))) as tar:
        meta_json = next(m for m in tar.getmembers() if m.name.endswith(".meta.json"))
        meta = json.loads(tar.extractfile(meta_json).read())
    gen_views = [v for v in meta["k_views"] if v["generated"]]
    assert gen_views and gen_views[0]["origin"] == "generated:opencv-inpaint"
    assert gen_views[0]["depth_origin"] == "estimated:rendered"


def test_teacher_features(dataset, tmp_path, monkeypatch):
    import torch
    from transformers import Dinov2Config, Dinov2Model

    ds, _ = dataset
    work = _copy(ds, tmp_path)
    torch.manual_seed(0)
    Dinov2Model(Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                             patch_size=14, image_size=28)).save_pretrained(tmp_path / "dino")
    cfg = AugmentConfig(trajectories=1, frames=3, resolution=R, seed=1, teacher="dinov2",
                        teacher_args={"model": str(tmp_path / "dino"), "resolution": 28})
    report = run_augment(cfg, work)
    kfs = sorted((work / "augment").glob("*/*/features"))
    assert report.features_written == len(kfs) > 0
    reader = EpisodeReader(next((work / "episodes").iterdir()))
    for folder in kfs:
        files = sorted(p.name for p in folder.glob("*.npy"))
        assert files == sorted(f"dinov2_{c}.npy".lower() for c in reader.cameras)
        arr = np.load(folder / files[0])
        assert arr.shape == (2, 2, 16) and arr.dtype == np.float16
        assert (folder / "dinov2.json").exists()
    again = run_augment(cfg, work)
    assert again.features_written == 0 and again.features_cached == len(kfs)


PLUGIN = '''
import numpy as np


class Paint:
    name = "paint"
    device = "cpu"
    batch_size = 8

    def __init__(self, value=7, device="cpu"):
        self.value = int(value)
        self.device = device

    def config(self):
        return {"value": self.value}

    def generate(self, reference, warped):
        out = warped.rgb.copy()
        out[~warped.mask] = self.value
        return out
'''


def _site(root, files, entry_points=""):
    site = root / "site"
    for rel, text in files.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_text(textwrap.dedent(text))
    if entry_points:
        info = site / "paint_plugin-1.2.dist-info"
        info.mkdir(parents=True)
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: paint-plugin\nVersion: 1.2\n")
        (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))
        (info / "RECORD").write_text("")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(site), env.get("PYTHONPATH", "")) if p)
    return env


def test_cli_with_a_third_party_plugin_distribution(dataset, tmp_path):
    ds, _ = dataset
    work = _copy(ds, tmp_path)
    env = _site(tmp_path, {"paint_plugin/__init__.py": PLUGIN},
                "[dynarend_data.generators]\npaint = paint_plugin:Paint\n")
    listing = subprocess.run([str(DYNAREND), "plugins", "--kind", "generator"], capture_output=True, text=True,
                             env=env, check=True).stdout
    assert "paint" in listing and "paint-plugin 1.2" in listing
    cmd = [str(DYNAREND), "augment", str(work), "--trajectories", "1", "--frames", "3", "--resolution", str(R),
           "--seed", "1", "--generator", "paint", "--generator-arg", "value=9", "--depth", "rendered"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert run.returncode == 0, run.stderr
    assert "generated: " in run.stdout
    for p in _trajectories(work):
        d = p.parent
        mask = read_image(d / "warp" / "mask" / "01.png", "gray") > 127
        img = read_image(d / "generated" / "paint" / "rgb" / "01.png", "rgb")
        assert (img[~mask] == 9).all() and (d / "depth" / "rendered" / "01.png").exists()
        assert AugmentTrajectory.load(p).outputs[1].plugin == "paint"
    bad = subprocess.run([*cmd[:-4], "--generator", "paint", "--generator-arg", "colour=3"], capture_output=True,
                         text=True, env=env)
    assert bad.returncode == 1 and "unknown argument colour; accepted: value, device" in bad.stderr
    unknown = subprocess.run([*cmd[:-6], "--generator", "paint2"], capture_output=True, text=True, env=env)
    assert unknown.returncode == 1 and "unknown generator 'paint2'; available: none, opencv-inpaint" in unknown.stderr
    assert "paint" in unknown.stderr.split("available:")[1]


def test_cli_missing_optional_dependency(dataset, tmp_path):
    ds, _ = dataset
    work = _copy(ds, tmp_path)
    # a site dir whose `transformers` / `diffusers` fail to import, as when the extras are not installed
    broken = "raise ImportError(\"No module named '{0}'\", name='{0}')\n"
    env = _site(tmp_path, {"transformers/__init__.py": broken.format("transformers"),
                           "diffusers/__init__.py": broken.format("diffusers")})
    base = [str(DYNAREND), "augment", str(work), "--trajectories", "1", "--frames", "3", "--resolution", str(R),
            "--seed", "1"]
    for extra, args in (("transformers", ["--depth", "depth-anything-v2", "--depth-arg", "model=x"]),
                        ("diffusers", ["--generator", "diffusers-inpaint", "--generator-arg", "model=x"])):
        run = subprocess.run([*base, *args], capture_output=True, text=True, env=env)
        assert run.returncode == 1, run.stderr
        assert f"pip install 'dynarend-data[{extra}]'" in run.stderr and "Traceback" not in run.stderr
