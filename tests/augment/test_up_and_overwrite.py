"""Augment's default up axis for a camera base frame, and --overwrite that checks everything before it deletes.

Issue 16: a camera-only recording's base frame is the reference camera's optical frame (+z along the view, +y down
the image), so the base frame's +z would make every orbit turn about the view axis; the default up is then the
image's up (-y), said once. Issue 17: ``augment --overwrite`` removed ``augment/`` before it read any input or
checked the plugins' arguments, so a typo cost every trajectory.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from fixtures.robot_variants import derive_dataset

from dynarend_data.augment.stage import AugmentConfig, resolve_up, run_augment, trajectory_dir
from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import AugmentError
from dynarend_data.formats import AugmentTrajectory
from dynarend_data.geometry.pointcloud import Workspace
from dynarend_data.keyframes.heuristics import KeyframeConfig
from dynarend_data.keyframes.stage import run_keyframes

CFG = dict(trajectories=1, frames=3, resolution=32)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_camera_base_frame_orbits_about_the_image_up(augmented_dataset: Path, tmp_path: Path) -> None:
    ds = derive_dataset(augmented_dataset, tmp_path / "ds", robot=False, base_camera="front")
    run_keyframes(KeyframeConfig(), ds)
    reader = EpisodeReader(next((ds / "episodes").iterdir()))
    up, why = resolve_up(None, [reader])
    assert up == (0.0, -1.0, 0.0) and "camera front's optical frame" in why
    assert resolve_up((0.0, 0.0, 1.0), [reader]) == ((0.0, 0.0, 1.0), "")  # given: as it is
    lines: list[str] = []
    cfg = AugmentConfig(**CFG)
    report = run_augment(cfg, ds, log=lines.append)
    assert report.written > 0 and not report.failures
    assert sum("optical frame" in line for line in lines) == 1
    k = int(sorted((ds / "augment" / reader.id).iterdir())[0].name)
    meta = AugmentTrajectory.load(trajectory_dir(ds, reader.id, k, 0) / "poses.json")
    ws = Workspace.from_bounds(*_box(ds))
    resolved = cfg.model_copy(update={"workspace": ws, "up": (0.0, -1.0, 0.0)})
    assert meta.config_hash == resolved.warp_hash() != cfg.model_copy(update={"workspace": ws}).warp_hash()
    # the stage's orbit is the one about -y: its azimuth offset turns the base position about the image's up axis
    poses = np.asarray(meta.poses)
    c = np.asarray(meta.orbit_center)
    d0, d1 = poses[0, :3, 3] - c, poses[-1, :3, 3] - c
    flat0, flat1 = d0 - d0[1] * np.array([0, 1, 0]), d1 - d1[1] * np.array([0, 1, 0])
    turn = np.degrees(np.arctan2(np.cross(flat0, flat1) @ np.array([0.0, -1.0, 0.0]), flat0 @ flat1))
    assert abs(turn - meta.offset_azimuth_deg) < 1e-6 and abs(meta.offset_azimuth_deg) > 0.1


def _box(ds: Path) -> tuple[tuple[float, ...], tuple[float, ...]]:
    from dynarend_data.formats import DatasetManifest

    ws = DatasetManifest.load(ds / DatasetManifest.FILENAME).workspace
    assert ws is not None
    return tuple(ws.lower), tuple(ws.upper)


def test_a_robot_base_keeps_z_up(augmented_dataset: Path) -> None:
    reader = EpisodeReader(next((augmented_dataset / "episodes").iterdir()))
    assert resolve_up(None, [reader]) == ((0.0, 0.0, 1.0), "")


@pytest.mark.parametrize("bad", ["plugin_argument", "missing_keyframes"])
def test_overwrite_checks_before_it_deletes(augmented_dataset: Path, tmp_path: Path, bad: str) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(augmented_dataset, ds)
    before = _tree(ds / "augment")
    assert before
    cfg = AugmentConfig(trajectories=1, frames=3, resolution=32)
    if bad == "plugin_argument":
        cfg = cfg.model_copy(update={"generator": "opencv-inpaint", "generator_args": {"radiuss": 3}})
        match = r"generator plugin 'opencv-inpaint': unknown argument radiuss"
    else:
        next((ds / "episodes").iterdir()).joinpath("keyframes.json").unlink()
        match = r"keyframes.json: missing"
    with pytest.raises(AugmentError, match=match):
        run_augment(cfg, ds, overwrite=True)
    assert _tree(ds / "augment") == before
