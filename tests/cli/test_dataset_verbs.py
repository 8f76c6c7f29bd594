"""``dynarend dataset stats|filter|split|merge`` and the episode-level split through records, train and eval."""

from __future__ import annotations

import json
import os
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from dynarend_cli.main import main

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
EPISODES = [f"synth_{i:04d}" for i in range(4)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """4 synthetic 2 s episodes (2 cameras, 64x48, 8 Hz: 17 frames each), ingested and keyframed. Read-only."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("verbs")
    cfgs = [SynthConfig(seed=s, duration_s=2.0, width=64, height=48, camera_rate_hz=8.0, robot_rate_hz=40.0,
                        num_cameras=2) for s in range(4)]
    rep = synthesize(cfgs, tmp / "rec", "mcap")
    run_ingest(IngestConfig(), [e.recording for e in rep.episodes], tmp / "ds")
    run_keyframes(KeyframeConfig(), tmp / "ds")
    return tmp / "ds"


def _copy(dataset: Path, out: Path) -> Path:
    assert main(["dataset", "filter", str(dataset), "--out", str(out)]) == 0
    return out


def _dataset_json(path: Path) -> dict:
    return json.loads((path / "dataset.json").read_text())


def _target_keyframe(kf: dict, t: int) -> int:
    """The records' next keyframe: a keyframe's own frame targets the following keyframe."""
    k = kf["next_keyframe"][t]
    if k != t:
        return k
    later = [x for x in kf["keyframes"] if x > t]
    return later[0] if later else t


def _raw_rows(dataset: Path) -> dict[str, list[np.ndarray]]:
    """Per episode, the known rows of each field, read straight from the stores."""
    import zarr

    out: dict[str, list[np.ndarray]] = {k: [] for k in ("joint_pos", "joint_vel", "ee_pose", "gripper_open",
                                                        "action")}
    for ep in EPISODES:
        root = zarr.open_group(str(dataset / "episodes" / ep / "episode.zarr"), mode="r")
        st = {k: np.asarray(root[f"state/{k}"][:]) for k in ("joint_pos", "joint_vel", "ee_pose", "gripper_open")}
        kf = json.loads((dataset / "episodes" / ep / "keyframes.json").read_text())
        for k in ("joint_pos", "joint_vel", "ee_pose"):
            v = st[k].astype(np.float64)
            out[k].append(v[~np.isnan(v).any(axis=1)])
        g = st["gripper_open"]
        out["gripper_open"].append(g[g != 255].astype(np.float64)[:, None])
        ks = [_target_keyframe(kf, t) for t in range(len(g))]
        act = np.array([[*st["ee_pose"][k], g[k]] for k in ks if g[k] != 255 and not np.isnan(st["ee_pose"][k]).any()])
        out["action"].append(act)
    return out


def test_stats_equal_a_numpy_recomputation(dataset, tmp_path, capsys):
    ds = _copy(dataset, tmp_path / "ds")
    assert main(["dataset", "stats", str(ds)]) == 0
    printed = capsys.readouterr().out
    assert "ee_pose.x" in printed and "action.gripper_open" in printed and "stats.json" in printed
    doc = json.loads((ds / "stats.json").read_text())
    assert doc["format"] == "dynarend.dataset_stats" and doc["episodes"] == EPISODES
    jsonschema.validate(doc, json.loads((SCHEMAS / "dataset_stats.schema.json").read_text()))
    raw = _raw_rows(ds)
    assert set(doc["features"]) == set(raw)
    for key, per_ep in raw.items():
        f = doc["features"][key]
        rows = np.concatenate(per_ep)
        assert f["count"] == len(rows) == 68  # 4 x 17 frames, every value known in the synthetic episodes
        np.testing.assert_allclose(f["mean"], rows.mean(axis=0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(f["std"], rows.std(axis=0), rtol=1e-6, atol=1e-9)
        np.testing.assert_array_equal(f["min"], rows.min(axis=0))
        np.testing.assert_array_equal(f["max"], rows.max(axis=0))
        # quantiles as LeRobot aggregates them: per episode (5000-bin histogram, within one bin of the inverted
        # CDF), then weighted by frame count
        counts = np.array([len(r) for r in per_ep])
        width = max(((r.max(axis=0) - r.min(axis=0)) / 5000).max() for r in per_ep) + 1e-9
        for q in (0.01, 0.10, 0.50, 0.90, 0.99):
            per_q = np.stack([np.quantile(r, q, axis=0, method="inverted_cdf") for r in per_ep])
            want = (per_q * counts[:, None]).sum(axis=0) / counts.sum()
            np.testing.assert_allclose(f[f"q{int(q * 100):02d}"], want, atol=width)
    # the gripper is open or closed, so its extremes are exactly 0 and 1
    assert doc["features"]["gripper_open"]["min"] == [0.0] and doc["features"]["gripper_open"]["max"] == [1.0]


def test_filter_and_merge_round_trip(dataset, tmp_path, capsys):
    from dynarend_data.validate.run import validate

    a, b, m = tmp_path / "a", tmp_path / "b", tmp_path / "m"
    assert main(["dataset", "filter", str(dataset), "--out", str(a), "--episodes", "synth_0000,synth_0002"]) == 0
    assert [e["id"] for e in _dataset_json(a)["episodes"]] == ["synth_0000", "synth_0002"]
    assert sorted(os.listdir(a / "episodes")) == ["synth_0000", "synth_0002"]
    src = dataset / "episodes/synth_0000/episode.json"
    assert os.stat(a / "episodes/synth_0000/episode.json").st_ino == os.stat(src).st_ino  # a hard link
    assert main(["dataset", "filter", str(dataset), "--out", str(b), "--episodes", "synth_0001,synth_0003",
                 "--min-frames", "17", "--max-frames", "17", "--valid-only"]) == 0
    assert main(["dataset", "merge", str(a), str(b), "--out", str(m)]) == 0
    merged = _dataset_json(m)
    assert [e["id"] for e in merged["episodes"]] == EPISODES
    assert merged["episodes"] == _dataset_json(dataset)["episodes"] and merged["cameras"] == ["front", "left_shoulder"]
    assert set(merged["stages"]) == {"ingest", "keyframe"}
    zarr_files = [p for p in (m / "episodes/synth_0003").rglob("*") if p.is_file()]
    assert zarr_files and all(os.stat(p).st_nlink >= 3 for p in zarr_files)  # source, b and m share the bytes
    assert validate(m).ok
    # instruction filter: the synthetic instructions name the objects
    instr = {e: json.loads((dataset / "episodes" / e / "episode.json").read_text())["instruction"] for e in EPISODES}
    word = instr["synth_0003"].split()[2]  # "put the <colour> cube ..."
    assert main(["dataset", "filter", str(dataset), "--out", str(tmp_path / "i"), "--instruction",
                 f"^put the {word} "]) == 0
    assert [e["id"] for e in _dataset_json(tmp_path / "i")["episodes"]] == \
        [e for e in EPISODES if instr[e].startswith(f"put the {word} ")]
    capsys.readouterr()
    # one-line errors: a clash names the episodes, nothing matching names the criteria, unknown ids are listed
    assert main(["dataset", "merge", str(a), str(dataset), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "synth_0000" in err and "synth_0002" in err and "clash" in err
    assert not (tmp_path / "x").exists()
    assert main(["dataset", "filter", str(dataset), "--out", str(tmp_path / "y"), "--min-frames", "18"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ">= 18 frames" in err and not (tmp_path / "y").exists()
    assert main(["dataset", "filter", str(dataset), "--out", str(tmp_path / "z"), "--episodes", "nope"]) == 1
    assert "--episodes: nope not in" in capsys.readouterr().err
    assert main(["dataset", "filter", str(dataset), "--out", str(a)]) == 1
    assert "pass --overwrite" in capsys.readouterr().err


def test_split_is_reproducible_per_seed(dataset, tmp_path, capsys):
    ds = _copy(dataset, tmp_path / "ds")
    splits = []
    for seed in range(6):
        assert main(["dataset", "split", str(ds), "--held-out", "0.5", "--seed", str(seed)]) == 0
        s = _dataset_json(ds)["split"]
        assert main(["dataset", "split", str(ds), "--held-out", "0.5", "--seed", str(seed)]) == 0
        assert _dataset_json(ds)["split"] == s  # the same seed, the same split
        assert len(s["held_out"]) == 2 and not set(s["train"]) & set(s["held_out"])
        assert sorted(s["train"] + s["held_out"]) == EPISODES and s["seed"] == seed
        splits.append(tuple(s["held_out"]))
    jsonschema.validate(_dataset_json(ds), json.loads((SCHEMAS / "dataset.schema.json").read_text()))
    assert len(set(splits)) > 1  # seeds draw different splits
    assert main(["dataset", "split", str(ds), "--held-out-episodes", "synth_0002"]) == 0
    s = _dataset_json(ds)["split"]
    assert s["held_out"] == ["synth_0002"] and s["train"] == ["synth_0000", "synth_0001", "synth_0003"]
    assert s["seed"] is None
    capsys.readouterr()
    assert main(["dataset", "split", str(ds), "--held-out-episodes", "synth_0000,synth_0001,synth_0002,synth_0003"]) \
        == 1
    assert "some but not all" in capsys.readouterr().err
    # a filtered dataset keeps the split of the episodes it keeps
    assert main(["dataset", "filter", str(ds), "--out", str(tmp_path / "f"), "--episodes", "synth_0001,synth_0002"]) \
        == 0
    assert _dataset_json(tmp_path / "f")["split"]["held_out"] == ["synth_0002"]
    assert _dataset_json(tmp_path / "f")["split"]["train"] == ["synth_0001"]


def test_records_and_trainer_hold_out_the_split_episodes(dataset, tmp_path):
    import torch

    from dynarend_data.dataset_tools import compute_stats
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.train.config import TrainConfig
    from dynarend_data.train.loop import open_records, train
    from dynarend_data.train.run import _positions

    torch.set_num_threads(1)
    ds = _copy(dataset, tmp_path / "ds")
    assert main(["dataset", "split", str(ds), "--held-out-episodes", "synth_0001"]) == 0
    build_records(RecordsConfig(resolution=32, max_points=2048, generated_views=0), ds, tmp_path / "rec")
    index = json.loads((tmp_path / "rec/index.json").read_text())
    assert index["split"]["held_out"] == ["synth_0001"]
    assert [run for s in index["shards"] for run in s["episode_samples"]] == [[e, 17] for e in EPISODES]
    assert index["stats"] == json.loads(compute_stats(ds)[0].model_dump_json())  # the stats of its episodes
    assert index["stats"]["episodes"] == EPISODES and index["stats"]["features"]["action"]["count"] == 68

    job = TrainJob(preset="tiny", model=dict(coarse_samples=16, fine_depth_samples=8, fine_uniform_samples=8),
                   train=TrainConfig(steps=2, batch_size=2, lr=1e-3, warmup_steps=1, log_every=1, eval_samples=2,
                                     checkpoint_every=2, rays_per_view=16, device="cpu"))
    lines: list[str] = []
    train(job, tmp_path / "rec", tmp_path / "run", log=lines.append)
    assert any("held out: the 1 held-out episode(s) of the dataset's split (17 samples)" in x for x in lines)
    assert any("51 training / 17 held-out samples" in x for x in lines)
    rec = open_records(tmp_path / "rec")
    held = _positions(tmp_path / "run", tmp_path / "rec", rec, job.train.holdout_every, None)  # what eval uses
    assert len(held) == 17
    assert {s["meta"]["episode"] for s in rec.iter_positions(held)} == {"synth_0001"}


def test_records_without_a_split_fall_back_with_a_warning(dataset, tmp_path):
    from dynarend_data.formats.records import RecordsIndex
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.train.loop import split_samples

    ds = _copy(dataset, tmp_path / "ds")
    build_records(RecordsConfig(resolution=32, max_points=256, generated_views=0, frames="keyframes"), ds,
                  tmp_path / "rec")
    index = RecordsIndex.load(tmp_path / "rec/index.json")
    assert index.split is None
    train_pos, held_pos, how = split_samples(index, 10)
    assert how.startswith("warning: no episode-level split") and list(held_pos) == list(range(9, len(train_pos) +
                                                                                            len(held_pos), 10))
