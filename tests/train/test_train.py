import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dynarend_data.errors import DynarendError, FormatError, TrainError
from dynarend_data.formats.train import TrainJob
from dynarend_data.train.config import TrainConfig
from dynarend_data.train.data import BatchStream, PrepConfig, prepare_sample, se3_augmentation
from dynarend_data.train.loop import lr_at, open_records, split_positions, train
from dynarend_data.train.run import evaluate_run, inspect_run

ROOT = Path(__file__).resolve().parents[2]


def _losses(run: Path) -> list[tuple[int, float]]:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"]) for r in rows if r["split"] == "train"]


def test_resume_repeats_the_uninterrupted_run_exactly(train_records, tiny_job, tmp_path):
    job = tiny_job(steps=4, checkpoint_every=2, holdout_every=10, eval_samples=1)
    train(job, train_records, tmp_path / "a", log=lambda _m: None)
    train(job, train_records, tmp_path / "b", stop_after=2, log=lambda _m: None)
    with pytest.raises(TrainError, match="--resume"):
        train(job, train_records, tmp_path / "b", log=lambda _m: None)
    train(job, train_records, tmp_path / "b", resume=True, log=lambda _m: None)
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [s for s, _ in b] == [1, 2, 3, 4] and a == b
    state = json.loads((tmp_path / "b/checkpoints/step_00000004/state.json").read_text())
    assert state["step"] == 4 and state["data"]["samples"] == 8 and state["format"] == "dynarend.checkpoint"
    assert (tmp_path / "b/checkpoints/step_00000004/model.safetensors").is_file()


def test_a_run_saved_before_the_proprio_field_resumes_and_loads_as_it_was(train_records, tiny_job, tmp_path):
    legacy = tiny_job(steps=4, checkpoint_every=2, eval_samples=1)
    no_prop = legacy.model_copy(update={"model": {**legacy.model, "proprio": "none"}})
    train(no_prop, train_records, tmp_path / "r", stop_after=2, log=lambda _m: None)
    st_file = tmp_path / "r/checkpoints/step_00000002/state.json"
    st = json.loads(st_file.read_text())
    del st["model_config"]["proprio"]
    st["job"]["model"].pop("proprio")
    st_file.write_text(json.dumps(st))  # what a run written before the field existed holds
    rep = train(legacy, train_records, tmp_path / "r", resume=True, log=lambda _m: None)
    assert rep.steps == 4 and "proprio" not in rep.parameters
    rep = train(legacy, train_records, tmp_path / "r", steps=6, resume=True, log=lambda _m: None)  # and again
    assert rep.steps == 6 and "proprio" not in rep.parameters
    # its encoder never saw the gripper state: a finetune may add the input (it starts at zero) ...
    ft = tiny_job(phase="finetune", init_from=str(tmp_path / "r"), steps=1, eval_samples=1)
    train(ft, train_records, tmp_path / "ft", log=lambda _m: None)
    # ... but a run trained with it cannot start a model without it
    ft_none = ft.model_copy(update={"model": {**ft.model, "proprio": "none"},
                                    "train": ft.train.model_copy(update={"init_from": str(tmp_path / "ft")})})
    with pytest.raises(TrainError, match=r"model\.proprio"):
        train(ft_none, train_records, tmp_path / "ft2", log=lambda _m: None)
    from dynarend_data.train.run import load_run_model

    assert load_run_model(tmp_path / "r")[0].cfg.proprio == "none"


def test_batch_order_does_not_depend_on_workers(train_records):
    ds = open_records(train_records)
    pos = split_positions(ds.total_samples, 10)[0]
    prep = PrepConfig(lo=(-0.3, -0.5, 0.6), hi=(0.7, 0.5, 1.6), phase="finetune", rays_per_view=4, augment=True,
                      aug_translation=0.125, aug_rotation_deg=45, rotation_bin_deg=5.0, seed=1)
    s = BatchStream(ds, pos, prep, batch_size=3, epoch=1, start_batch=2)
    one = [(b, x["index"].tolist(), x["points"].sum().item()) for _, b, x in s]
    two = [(b, x["index"].tolist(), x["points"].sum().item()) for _, b, x in
           torch.utils.data.DataLoader(s, batch_size=None, num_workers=2)]
    assert one == two and [b for b, _, _ in one] == list(range(2, s.batches_per_epoch()))
    held = set(split_positions(ds.total_samples, 10)[1].tolist())
    assert not held & {g for _, idx, _ in one for g in idx}


def test_se3_augmentation_moves_points_cameras_and_action_together(train_records):
    ds = open_records(train_records)
    s = next(iter(ds.iter_positions([5])))
    lo, hi = np.array([-0.3, -0.5, 0.6]), np.array([0.7, 0.5, 1.6])
    rng = np.random.default_rng(0)
    angles = []
    for _ in range(50):
        T = se3_augmentation(rng, lo, hi, 0.125, 45.0, s["action.position"].astype(np.float64))
        p = T[:3, :3] @ s["action.position"] + T[:3, 3]
        assert np.all(p >= lo) and np.all(p < hi) and np.allclose(T[2, :3], [0, 0, 1])
        angles.append(np.degrees(np.arctan2(T[1, 0], T[0, 0])))
    assert max(np.abs(angles)) <= 45.0 and max(np.abs(angles)) > 30
    prep = PrepConfig(lo=tuple(lo), hi=tuple(hi), phase="pretrain", rays_per_view=64, augment=True,
                      aug_translation=0.125, aug_rotation_deg=45, rotation_bin_deg=5.0, seed=0)
    row = prepare_sample(s, prep, 0)
    # the sampled rays hit, at their target depth, points of the (augmented) cloud
    for br in ("t", "k"):
        hit = row[f"{br}_origins"] + row[f"{br}_dirs"] * row[f"{br}_depth"][:, None]
        d = np.linalg.norm(hit[:, None, :] - row["points"][None], axis=-1).min(axis=1)
        assert np.median(d[row[f"{br}_valid"]]) < 0.02
    assert np.all(row["action_pos"] >= lo) and np.all(row["action_pos"] < hi)


def test_pretrain_then_finetune_improve_held_out_metrics(train_records, tiny_job, tmp_path):
    # Shortened acceptance run (the full figures, a few hundred steps, are in BENCHMARKS.md).
    pre = tiny_job(steps=40, batch_size=4, lr=2e-3, warmup_steps=5, log_every=10, rays_per_view=64,
                   checkpoint_every=40, eval_samples=3)
    rep = train(pre, train_records, tmp_path / "pre", log=lambda _m: None)
    ev = rep.eval
    assert ev["depth_absrel"] < 0.15, ev
    # An untrained model renders ~10-12 dB here; psnr_constant is each view's own mean colour (an oracle constant,
    # 23.0 dB on these records), which 40 steps do not reach (~21.4 dB; 300 steps give +0.3 dB, 600 +0.8 dB:
    # BENCHMARKS.md).
    assert ev["psnr"] > ev["psnr_constant"] - 3.0, ev
    ft = tiny_job(phase="finetune", init_from=str(tmp_path / "pre"), steps=40, batch_size=4, lr=2e-3,
                  warmup_steps=5, log_every=10, checkpoint_every=40, eval_samples=3)
    rep2 = train(ft, train_records, tmp_path / "ft", log=lambda _m: None)
    # chance (a random cell of the workspace): ~0.4 m; predicting the training targets' mean: ~0.10 m; 40 steps
    # give ~0.16 m (300 steps: 0.068 m mean, 0.019 m median; one held-out sample is ambiguous: docs/trainer.md)
    assert rep2.eval["trans_err_m"] < 0.2, rep2.eval
    pngs = inspect_run(tmp_path / "pre", tmp_path / "inspect", views=2)
    assert {p.name for p in pngs} == {"curves.png", "views.png"} and all(p.stat().st_size > 1000 for p in pngs)
    m = evaluate_run(tmp_path / "ft", train_records, max_samples=2)
    assert set(m) >= {"psnr", "depth_absrel", "trans_err_m", "trans_err_median_m", "rot_acc", "gripper_acc"}


def test_bad_inputs_are_typed_errors_naming_the_file_or_field(train_records, tiny_job, tmp_path):
    with pytest.raises(TrainError, match="nowhere"):
        train(tiny_job(), tmp_path / "nowhere", tmp_path / "r", log=lambda _m: None)
    bad = tmp_path / "bad.yaml"
    bad.write_text("preset: tiny\ntrain: {batch_size: 0}\n")
    with pytest.raises(FormatError, match=r"bad.yaml.*train.batch_size"):
        TrainJob.load(bad)
    bad.write_text("preset: tiny\nmodel: {widht: 3}\n")
    with pytest.raises(FormatError, match=r"model\.widht"):
        TrainJob.load(bad)
    with pytest.raises(TrainError, match="no checkpoint"):
        train(tiny_job(), train_records, tmp_path / "r2", resume=True, log=lambda _m: None)
    # a finetune from a run of another width
    src = tiny_job(steps=1, checkpoint_every=1)
    train(src, train_records, tmp_path / "src", log=lambda _m: None)
    other = TrainJob(preset="tiny", model=dict(width=64, coarse_samples=8, fine_depth_samples=0,
                                               fine_uniform_samples=0),
                     train=TrainConfig(phase="finetune", steps=1, batch_size=2, init_from=str(tmp_path / "src"),
                                       device="cpu"))
    with pytest.raises(TrainError, match=r"model\.width"):
        train(other, train_records, tmp_path / "r3", log=lambda _m: None)
    (tmp_path / "src/checkpoints/step_00000001/model.safetensors").write_bytes(b"junk")
    with pytest.raises(DynarendError, match=r"model\.safetensors"):
        evaluate_run(tmp_path / "src", train_records)


def test_overwrite_removes_only_a_run_and_only_after_the_inputs_check_out(train_records, tiny_job, tmp_path):
    """Before, ``--overwrite`` removed the run folder first (a missing --init or records then left nothing), and
    any folder was taken as a run, so a second ``--overwrite`` run deleted the user's files beside the first."""
    quiet = {"log": lambda _m: None}
    job = tiny_job(steps=1, checkpoint_every=1)
    user = tmp_path / "project"
    (user / "notes").mkdir(parents=True)
    (user / "precious.txt").write_text("mine")
    with pytest.raises(TrainError, match=r"project: this folder is not a dynarend training run .*precious.txt"):
        train(job, train_records, user, **quiet)
    with pytest.raises(TrainError, match="not a dynarend training run"):
        train(job, train_records, user, overwrite=True, **quiet)
    assert sorted(p.name for p in user.iterdir()) == ["notes", "precious.txt"]
    run = tmp_path / "run"
    train(job, train_records, run, **quiet)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    for bad in (dict(records=tmp_path / "nowhere"),
                dict(job=job.model_copy(update={"train": job.train.model_copy(
                    update={"phase": "finetune", "init_from": str(tmp_path / "no_such_run")})})),
                dict(run=train_records / "inside")):
        args = {"job": job, "records": train_records, "run": run, **bad}
        with pytest.raises(TrainError):
            train(args["job"], args["records"], args["run"], overwrite=True, **quiet)
        assert sorted(p.relative_to(run) for p in run.rglob("*")) == before  # the old run is whole
    assert not (train_records / "inside").exists()
    # an --init checkpoint inside the run it overwrites is read first
    own = job.model_copy(update={"train": job.train.model_copy(update={"init_from": str(run)})})
    train(own, train_records, run, overwrite=True, **quiet)
    assert (run / "checkpoints/step_00000001/state.json").is_file() and (run / ".dynarend-output.json").is_file()


def test_a_second_training_into_one_run_fails_fast(train_records, tiny_job, tmp_path):
    """Before, two trainings (or two --resume) into one --out both exited 0 with interleaved metrics.jsonl."""
    import time

    from dynarend_data.io import LockError, lock_path

    run = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from pathlib import Path; "
                               "from dynarend_data.io import writer_lock\n"
                               "with writer_lock(Path(sys.argv[1]), 'dynarend train'): time.sleep(60)", str(run)])
    try:
        t0 = time.monotonic()
        while not lock_path(run).exists() and time.monotonic() - t0 < 60:
            time.sleep(0.05)
        with pytest.raises(LockError, match=rf"{run}: another dynarend command is writing it.*pid {holder.pid}"):
            train(tiny_job(steps=1), train_records, run, log=lambda _m: None)
        assert not run.exists()
    finally:
        holder.kill()
        holder.wait()
    train(tiny_job(steps=1, checkpoint_every=1), train_records, run, log=lambda _m: None)  # the lock went with it
    assert not lock_path(run).exists()


def test_lr_schedule():
    kw = dict(lr=1.0, min_lr=0.1, warmup=10, total=110)
    assert lr_at(5, **kw) == 0.5 and lr_at(10, **kw) == 1.0
    assert lr_at(60, **kw) == pytest.approx(0.55) and lr_at(110, **kw) == pytest.approx(0.1)


def test_cli_train_and_eval(train_records, tmp_path, capsys):
    from dynarend_cli.main import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text("preset: tiny\nmodel: {coarse_samples: 8, fine_depth_samples: 4, fine_uniform_samples: 4}\n"
                   "train: {steps: 2, batch_size: 2, log_every: 1, eval_samples: 1, device: cpu}\n")
    assert main(["train", str(train_records), "--config", str(cfg), "--out", str(tmp_path / "run")]) == 0
    assert "run:" in capsys.readouterr().out
    assert main(["eval", str(tmp_path / "run"), "--records", str(train_records), "--max-samples", "1", "--json"]) == 0
    assert "psnr" in json.loads(capsys.readouterr().out)
    assert main(["train", str(tmp_path / "missing"), "--config", str(cfg), "--out", str(tmp_path / "r")]) == 1
    assert "missing" in capsys.readouterr().err


def test_ddp_with_gloo_and_two_processes(train_records, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("preset: tiny\nmodel: {coarse_samples: 8, fine_depth_samples: 4, fine_uniform_samples: 4}\n"
                   "train: {steps: 2, batch_size: 2, log_every: 1, eval_samples: 1, checkpoint_every: 2, "
                   "device: cpu}\n")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": f"{ROOT}:{ROOT / 'cli'}"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "dynarend_cli",
           "train", str(train_records), "--config", str(cfg), "--out", str(tmp_path / "run")]
    res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stderr[-3000:]
    state = json.loads((tmp_path / "run/checkpoints/step_00000002/state.json").read_text())
    assert state["data"]["samples"] == 2 * 2 * 2
    run = json.loads((tmp_path / "run/run.json").read_text())
    assert run["world_size"] == 2


@pytest.mark.parametrize("name", ["train_tiny.yaml", "finetune_tiny.yaml", "train_paper.yaml"])
def test_shipped_configs_load(name):
    job = TrainJob.load(Path(__file__).resolve().parents[2] / "configs" / name)
    cfg = job.model_cfg()
    assert cfg.proprio == "gripper"
    assert job.train.phase == ("finetune" if name.startswith("finetune") else "pretrain")
    assert job.train.losses.termination == (0.01 if name == "train_tiny.yaml" else 0.0)  # the paper's losses
