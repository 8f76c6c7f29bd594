"""Every path and file name under ``DATASET/``, the format names of its files, and the constants they share.

::

    DATASET/
      dataset.json                      DatasetManifest (format "dynarend.dataset")
      stats.json                        DatasetStats (format "dynarend.dataset_stats")
      episodes/<id>/episode.json        EpisodeManifest (format "dynarend.episode")
      episodes/<id>/episode.zarr/       the episode store (format "dynarend.episode_store", version 2)
      episodes/<id>/keyframes.json      KeyframesManifest (format "dynarend.keyframes")
      augment/<id>/<kf:06d>/<traj:02d>/poses.json   AugmentTrajectory (format "dynarend.augment_trajectory")

Folders whose name starts with ``.`` are writes in progress (or interrupted) and are never part of the dataset.
This module imports nothing heavy and no stage.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "AUGMENT_DEPTH_SCALE",
    "AUGMENT_DIR",
    "CLOUD_FILE",
    "DATASET_FILE",
    "EPISODES_DIR",
    "EPISODE_FILE",
    "GRIPPER_UNKNOWN",
    "KEYFRAMES_FILE",
    "STATS_FILE",
    "STORE_FORMAT",
    "STORE_NAME",
    "STORE_VERSION",
    "TRAJECTORY_FILE",
    "augment_dir",
    "episode_augment_dir",
    "episode_dir",
    "keyframe_dir",
    "trajectory_dir",
]

DATASET_FILE = "dataset.json"
STATS_FILE = "stats.json"
EPISODES_DIR = "episodes"
EPISODE_FILE = "episode.json"
KEYFRAMES_FILE = "keyframes.json"
AUGMENT_DIR = "augment"
TRAJECTORY_FILE = "poses.json"
#: The fused input cloud of one keyframe: ``DATASET/augment/<episode>/<keyframe:06d>/cloud.ply``.
CLOUD_FILE = "cloud.ply"

STORE_FORMAT = "dynarend.episode_store"
STORE_VERSION = 2
STORE_NAME = "episode.zarr"

#: ``state/gripper_open`` of a frame whose gripper state the source did not have (1 open, 0 closed).
GRIPPER_UNKNOWN = 255
#: Metres per unit of the uint16 depth PNGs augment writes (warped and estimated depth: millimetres).
AUGMENT_DEPTH_SCALE = 0.001


def episode_dir(dataset: Path, episode: str) -> Path:
    """``DATASET/episodes/<episode>``."""
    return Path(dataset) / EPISODES_DIR / episode


def augment_dir(dataset: Path) -> Path:
    """``DATASET/augment``."""
    return Path(dataset) / AUGMENT_DIR


def episode_augment_dir(dataset: Path, episode: str) -> Path:
    """``DATASET/augment/<episode>``."""
    return augment_dir(dataset) / episode


def keyframe_dir(dataset: Path, episode: str, keyframe: int) -> Path:
    """``DATASET/augment/<episode>/<keyframe:06d>``."""
    return episode_augment_dir(dataset, episode) / f"{keyframe:06d}"


def trajectory_dir(dataset: Path, episode: str, keyframe: int, trajectory: int) -> Path:
    """``DATASET/augment/<episode>/<keyframe:06d>/<trajectory:02d>``."""
    return keyframe_dir(dataset, episode, keyframe) / f"{trajectory:02d}"
