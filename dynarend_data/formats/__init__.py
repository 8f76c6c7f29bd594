"""Typed, versioned on-disk formats: the single source of truth; ``schemas/*.schema.json`` are generated from here."""

from __future__ import annotations

from dynarend_data.formats.augment import AugmentTrajectory, GeneratedOutput
from dynarend_data.formats.base import Manifest, config_hash
from dynarend_data.formats.common import CameraCalibration, StageRecord
from dynarend_data.formats.dataset import DatasetEpisode, DatasetManifest, DatasetSplit
from dynarend_data.formats.episode import EpisodeCamera, EpisodeManifest, EpisodeRobot, EpisodeSource, StreamSync
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.formats.pipeline import ExecutorConfig, PipelineJob, PipelineStages
from dynarend_data.formats.records import RecordsIndex, ShardEntry
from dynarend_data.formats.stats import DatasetStats


def all_manifests() -> dict[str, type[Manifest]]:
    """Schema file stem -> manifest class, for every on-disk format."""
    from dynarend_data.formats.pipeline import AugmentStarted, HashCacheFile, PipelineReport
    from dynarend_data.formats.topics import TopicMap
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.synthetic.ground_truth import GroundTruth

    return {
        "dataset": DatasetManifest,
        "dataset_stats": DatasetStats,
        "episode": EpisodeManifest,
        "keyframes": KeyframesManifest,
        "augment_trajectory": AugmentTrajectory,
        "records_index": RecordsIndex,
        "pipeline": PipelineJob,
        "pipeline_report": PipelineReport,
        "pipeline_augment_started": AugmentStarted,
        "pipeline_hash_cache": HashCacheFile,
        "topic_map": TopicMap,
        "synthetic_ground_truth": GroundTruth,
        "train": TrainJob,
    }


__all__ = [
    "AugmentTrajectory",
    "CameraCalibration",
    "DatasetEpisode",
    "DatasetManifest",
    "DatasetSplit",
    "DatasetStats",
    "EpisodeCamera",
    "EpisodeManifest",
    "EpisodeRobot",
    "EpisodeSource",
    "ExecutorConfig",
    "GeneratedOutput",
    "KeyframesManifest",
    "Manifest",
    "PipelineJob",
    "PipelineStages",
    "RecordsIndex",
    "ShardEntry",
    "StageRecord",
    "StreamSync",
    "all_manifests",
    "config_hash",
]
