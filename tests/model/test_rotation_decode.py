"""Decoding of the rotation logits: argmax (PerAct) and the circular mean of each axis's softmax."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynarend_data.model.action import bins_to_quat_xyzw, decode_rotation_bins, rotation_error_deg

N = 72


def _logits(p: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.log(np.clip(p, 1e-12, None))).float()


def test_one_hot_and_symmetric_spreads_decode_to_their_bin() -> None:
    p = np.zeros((1, 3, N))
    p[0, 0, 0], p[0, 1, 36], p[0, 2, 40] = 1.0, 1.0, 1.0
    for how in ("argmax", "mean"):
        np.testing.assert_allclose(decode_rotation_bins(_logits(p), how), [[0, 36, 40]], atol=1e-6)
    q = np.full((1, 3, N), 1e-9)
    q[0, 0, [71, 1]] = 0.5  # either side of the roll wrap (+-180 deg): the mean is bin 0, not the opposite bin 36
    q[0, 1, 30:43] = 1.0 / 13  # bins 30..42: centred on 36
    q[0, 2, [3, 4]] = 0.5  # halfway: the fractional bin 3.5
    np.testing.assert_allclose(decode_rotation_bins(_logits(q), "mean") % N, [[0.0, 36.0, 3.5]], atol=1e-4)
    with pytest.raises(ValueError, match="argmax' or 'mean"):
        decode_rotation_bins(_logits(q), "median")


def test_mean_decoding_of_a_broad_yaw_distribution_is_near_its_centre() -> None:
    # what a model that cannot see the augmentation's yaw turn learns: a flat yaw distribution over +-45 deg (+-9
    # bins) of the true yaw, with noise; roll and pitch sure. The argmax lands anywhere in it, the mean at its centre.
    rng = np.random.default_rng(0)
    true_bins = np.array([0, 36, 39])  # roll 180, pitch 0, yaw 15 deg
    q_true = bins_to_quat_xyzw(true_bins, 5.0)
    err = {"argmax": [], "mean": []}
    for _ in range(200):
        p = np.full((1, 3, N), 1e-6)
        p[0, 0, 0] = p[0, 1, 36] = 1.0
        p[0, 2, 30:49] = 1.0 + 0.3 * rng.random(19)
        p /= p.sum(axis=-1, keepdims=True)
        for how in err:
            err[how].append(float(rotation_error_deg(decode_rotation_bins(_logits(p), how)[0], q_true, 5.0)))
    assert 15.0 < np.mean(err["argmax"]) < 30.0  # ~E|U(-45, 45)| = 22.5 deg
    assert np.mean(err["mean"]) < 3.0
