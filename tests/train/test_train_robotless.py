"""Training on records of every robot (issue 16): an unknown gripper is masked out of the gripper loss, camera-only
samples pretrain and are left out of fine-tuning.

The episodes are written through the public episode writer from an ingested synthetic one
(:mod:`fixtures.robot_variants`) and go through the real keyframe stage, records writer and trainer.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures.robot_variants import box_in_camera, derive_dataset

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import TrainError
from dynarend_data.keyframes.heuristics import KeyframeConfig
from dynarend_data.keyframes.stage import run_keyframes
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig
from dynarend_data.train.data import BatchStream, PrepConfig
from dynarend_data.train.loop import build_model, compute_losses, open_records, train
from dynarend_data.validate.run import validate

QUIET = dict(log=lambda _m: None)


@pytest.fixture(scope="module")
def base_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One ingested 25-frame synthetic episode (two fixed 64x48 cameras, 8 Hz)."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("robotless")
    cfg = SynthConfig(seed=5, duration_s=3.0, width=64, height=48, camera_rate_hz=8.0, robot_rate_hz=40.0,
                      num_cameras=2)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0]
    run_ingest(IngestConfig(), [rec.recording], tmp / "ds")
    return tmp / "ds"


def _records(ds: Path, out: Path, **cfg: object) -> Path:
    run_keyframes(KeyframeConfig(), ds)
    build_records(RecordsConfig(resolution=32, max_points=2000, generated_views=0, **cfg), ds, out)  # type: ignore[arg-type]
    return out


def _gripper_grad(job, records: Path, known: bool | None) -> tuple[float, float, dict[str, float]]:
    """Largest |gradient| of the gripper logits' and the rotation logits' output rows after one finetune batch."""
    torch.manual_seed(0)
    ds = open_records(records)
    model, lang = build_model(job, ds, torch.device("cpu"))
    cfg = model.cfg
    prep = PrepConfig(lo=cfg.workspace_min, hi=cfg.workspace_max, phase="finetune", rays_per_view=8, augment=False,
                      aug_translation=0.0, aug_rotation_deg=0.0, rotation_bin_deg=cfg.rotation_bin_deg, seed=0)
    _, _, batch = next(iter(BatchStream(ds, np.arange(ds.total_samples), prep, batch_size=4, epoch=0)))
    if known is not None:
        batch["gripper_known"] = torch.full_like(batch["gripper_known"], known)
    batch["lang"], batch["lang_valid"] = lang(batch["instruction"])
    out = model(batch, mode="finetune", generator=torch.Generator().manual_seed(0))
    loss, terms = compute_losses(model, out, batch, job, "finetune")
    assert torch.isfinite(loss)
    loss.backward()
    last = model.action.mlp[-1]
    nb = 3 * model.action.bins
    grip = max(float(last.weight.grad[nb:].abs().max()), float(last.bias.grad[nb:].abs().max()))
    rot = float(last.weight.grad[:nb].abs().max())
    return grip, rot, terms


def test_unknown_gripper_trains_without_gripper_gradient(base_dataset, tiny_job, tmp_path):
    ds = derive_dataset(base_dataset, tmp_path / "ds", gripper=False)
    rec = _records(ds, tmp_path / "rec")
    job = tiny_job(phase="finetune", steps=3, eval_samples=2)
    rep = train(job, rec, tmp_path / "run", **QUIET)
    assert rep.steps == 3 and math.isfinite(rep.final["loss"])
    assert rep.final["gripper_ce"] == 0.0 and "gripper_acc" not in rep.final  # nothing known to score
    assert math.isfinite(rep.eval["trans_err_m"]) and "gripper_acc" not in rep.eval
    grip, rot, terms = _gripper_grad(job, rec, None)
    assert grip == 0.0 and rot > 0.0 and terms["gripper_ce"] == 0.0
    # the same batch, its gripper (wrongly) called known: the head gets a gradient, so the mask is what stops it
    grip_known, _, terms_known = _gripper_grad(job, rec, True)
    assert grip_known > 1e-6 and terms_known["gripper_ce"] > 0.1


def test_camera_only_records_pretrain_and_are_left_out_of_finetuning(base_dataset, tiny_job, tmp_path):
    T_base_front = EpisodeReader(next((base_dataset / "episodes").iterdir())).T_base_cam("front", 0)
    ds = derive_dataset(base_dataset, tmp_path / "ds", robot=False, base_camera="front")
    lo, hi = box_in_camera(T_base_front)
    rec = _records(ds, tmp_path / "rec", workspace_min=lo, workspace_max=hi, points_dtype="float32")
    assert validate(rec).ok
    job = tiny_job(steps=2, eval_samples=1)
    job = job.model_copy(update={"model": {**job.model, "workspace_min": lo, "workspace_max": hi}})
    rep = train(job, rec, tmp_path / "pre", **QUIET)
    assert rep.steps == 2 and math.isfinite(rep.final["loss"]) and rep.final["psnr_t"] > 0
    assert math.isfinite(rep.eval["psnr"])
    ft = job.model_copy(update={"train": job.train.model_copy(update={"phase": "finetune",
                                                                       "init_from": str(tmp_path / "pre")})})
    lines: list[str] = []
    with pytest.raises(TrainError, match=r"none of the \d+ training sample\(s\) has an action"):
        train(ft, rec, tmp_path / "ft", log=lines.append)
    assert any("have no action (camera-only episodes" in ln for ln in lines)
