"""Action baselines of ``dynarend eval``: nearest training sample by state, most common bins, mean position."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dynarend_data.geometry.se3 import matrix_to_euler_xyz, quat_xyzw_to_matrix
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.train.eval import action_baselines, evaluate
from dynarend_data.train.loop import split_samples


def _yaws(ds: RecordsDataset, pos: np.ndarray) -> np.ndarray:
    q = np.stack([np.asarray(s["action.quaternion"], np.float64) for s in ds.iter_positions(pos)])
    return np.degrees(matrix_to_euler_xyz(quat_xyzw_to_matrix(q)))


def test_baselines_on_the_synthetic_episode(train_records: Path) -> None:
    ds = RecordsDataset(train_records, decode="numpy", depth="metres", fields=None)
    train_pos, held_pos, _ = split_samples(ds.index, 10)
    assert list(held_pos) == [9, 19, 29, 39]
    # the truth: fingers down (roll 180, pitch 0); the target yaw is the cube's grasp yaw before the place, 0 after
    e = _yaws(ds, np.arange(ds.total_samples))
    np.testing.assert_allclose(np.abs(e[:, 0]), 180.0, atol=1e-3)
    np.testing.assert_allclose(e[:, 1], 0.0, atol=1e-3)
    yaw0 = float(e[0, 2])
    assert 10.0 < yaw0 < 20.0 and set(np.round(e[:, 2], 3)) == {round(yaw0, 3), 0.0}
    m = action_baselines(ds, train_pos, held_pos, 5.0)
    # most common bins: roll 180, pitch 0, yaw 0 (29 of 45 training samples); held-out yaws (yaw0, 0, 0, 0)
    assert m["mode_rot_err_deg"] == pytest.approx(abs(yaw0) / 4, abs=1e-3)
    # nearest by state: the neighbouring frame, same target; its bins are 5-degree bin centres (yaw0 -> 15)
    assert m["nn_rot_err_deg"] == pytest.approx(abs(yaw0 - 5 * round(yaw0 / 5)) / 4, abs=1e-3)
    assert m["nn_trans_err_m"] < 1e-6 and m["nn_gripper_acc"] == 1.0
    assert m["mode_gripper_acc"] == 0.5  # held-out targets: open, closed, closed, open
    assert 0.09 < m["mean_trans_err_m"] < 0.12  # 0.104 m in BENCHMARKS.md


def test_evaluate_reports_the_baselines_beside_the_model(train_records: Path, tiny_job) -> None:
    from dynarend_data.train.loop import _prep, build_model, open_records

    torch.manual_seed(0)
    job = tiny_job(phase="finetune")
    ds = open_records(train_records)
    model, lang = build_model(job, ds, torch.device("cpu"))
    train_pos, held_pos, _ = split_samples(ds.index, 10)
    res = evaluate(model, ds, held_pos[:2], _prep(job, model.cfg, False), lang, torch.device("cpu"), render=False,
                   baseline_positions=train_pos)
    base = action_baselines(ds, train_pos, held_pos[:2], 5.0)
    assert {"rot_err_deg", "rot_err_argmax_deg", "trans_err_m", "gripper_acc"} <= set(res.metrics)
    for k, v in base.items():
        assert res.metrics[k] == pytest.approx(v)
    assert res.metrics["nn_rot_err_deg"] < 1.0 and res.metrics["mode_rot_err_deg"] == pytest.approx(
        base["mode_rot_err_deg"])
    without = evaluate(model, ds, held_pos[:2], _prep(job, model.cfg, False), lang, torch.device("cpu"), render=False)
    assert not {"nn_rot_err_deg", "mode_rot_err_deg"} & set(without.metrics)
