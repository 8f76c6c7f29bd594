"""The SE(3) augmentation moves the point cloud and the action label (position and rotation) with one transform."""

from __future__ import annotations

import numpy as np

from dynarend_data.geometry.se3 import euler_xyz_to_matrix, matrix_to_quat_xyzw, quat_xyzw_to_matrix, rotation_distance
from dynarend_data.model.action import quat_to_bins, rotation_error_deg
from dynarend_data.train.data import PrepConfig, prepare_sample

LO, HI = (-0.3, -0.5, 0.6), (0.7, 0.5, 1.6)


def _sample(g: int, pos: np.ndarray, R: np.ndarray) -> dict[str, object]:
    """A records-like sample whose cloud is the action's frame drawn as points: origin and 5 cm along each axis."""
    pts = np.stack([pos, pos + 0.05 * R[:, 0], pos + 0.05 * R[:, 1], pos + 0.05 * R[:, 2]])
    return {"points": pts.astype(np.float32), "colors": np.full((4, 3), 128, np.uint8), "meta": {"instruction": "x"},
            "__index__": g, "__key__": f"e/{g:06d}", "action.position": pos.astype(np.float32),
            "action.quaternion": matrix_to_quat_xyzw(R).astype(np.float32),
            "action.gripper_open": np.ones(1, np.float32), "state.gripper_open": np.ones(1, np.float32)}


def test_augmented_label_moves_with_the_points() -> None:
    cfg = PrepConfig(lo=LO, hi=HI, phase="finetune", rays_per_view=4, augment=True, aug_translation=0.125,
                     aug_rotation_deg=45.0, rotation_bin_deg=5.0, seed=0)
    R0 = euler_xyz_to_matrix(np.radians([180.0, 0.0, 15.9]))  # the synthetic robot: fingers down, yaw 15.9 deg
    pos = np.array([0.25, 0.05, 0.9])
    yaws = []
    for g in range(40):
        out = prepare_sample(_sample(g, pos, R0), cfg, epoch=0)
        p = out["points"].astype(np.float64)
        R = quat_xyzw_to_matrix(out["action_quat"].astype(np.float64))
        # the transformed cloud is the transformed action frame: same origin, same axes (float32 rounding)
        np.testing.assert_allclose(p[0], out["action_pos"], atol=1e-6)
        np.testing.assert_allclose((p[1:] - p[0]).T / 0.05, R, atol=5e-5)
        # the transform is a rotation about z: roll and pitch stay, the yaw turns by at most 45 deg
        R_aug = R @ R0.T
        assert abs(R_aug[2, 2] - 1.0) < 1e-6
        yaw = float(np.degrees(np.arctan2(R_aug[1, 0], R_aug[0, 0])))
        assert -45.0 - 1e-6 <= yaw <= 45.0 + 1e-6
        yaws.append(yaw)
        # the bins of the label are those of the transformed rotation, within the bins' geodesic bound
        assert np.array_equal(out["rot_bins"], quat_to_bins(out["action_quat"].astype(np.float64), 5.0))
        assert float(rotation_error_deg(out["rot_bins"], matrix_to_quat_xyzw(R), 5.0)) <= 7.5
    # the yaw turns are drawn uniformly in [-45, 45]: their mean absolute value is ~22.5 deg, the rotation error of
    # a model that predicts the un-augmented yaw for every augmented sample (docs/trainer.md, Rotation and gripper)
    assert 15.0 < float(np.mean(np.abs(yaws))) < 30.0
    assert max(yaws) - min(yaws) > 45.0


def test_no_augmentation_keeps_the_label() -> None:
    cfg = PrepConfig(lo=LO, hi=HI, phase="finetune", rays_per_view=4, augment=False, aug_translation=0.125,
                     aug_rotation_deg=45.0, rotation_bin_deg=5.0, seed=0)
    R0 = euler_xyz_to_matrix(np.radians([180.0, 0.0, -30.0]))
    out = prepare_sample(_sample(3, np.array([0.1, -0.2, 0.8]), R0), cfg, epoch=0)
    assert float(rotation_distance(quat_xyzw_to_matrix(out["action_quat"].astype(np.float64)), R0)) < 1e-6
    np.testing.assert_array_equal(out["rot_bins"], [0, 36, 30])  # roll 180 -> 0, pitch 0 -> 36, yaw -30 -> 30
