"""Helpers of the keyframe tests: synthetic datasets, their true events, matching within one frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.run import synthesize

# tiny images and one camera: the keyframe stage reads only the robot state
TINY = dict(duration_s=10.0, width=32, height=24, num_cameras=1, num_distractors=0)
SEEDS = (1, 2, 3)
NOISY = RealismConfig(jitter_ms=2.0, drop_rate=0.05, joint_noise_std=0.01)


def make_dataset(root: Path, fmt: str, configs: list[SynthConfig]) -> Path:
    """Synthesize ``configs`` in ``fmt``, ingest them into ``root/ds`` and return the dataset folder."""
    synthesize(configs, root / "rec", fmt)
    run_ingest(IngestConfig(), [root / "rec"], root / "ds")
    return root / "ds"


def true_event_frames(cfg: SynthConfig, t_ns: np.ndarray) -> list[int]:
    """The generator's true keyframe events (stop, gripper, end) mapped to frames.

    An event maps to the first frame at or after it (the last frame when none is): the first frame that can show
    it. A gripper command shows in the recorded state only once the fingers have moved the ingest's 2 mm
    hysteresis (~16 ms, plus up to one 100 Hz robot sample held): with stamp jitter the *nearest* frame can lie
    before the command, and the recorded change two frames after it.
    """
    events = generate_episode(cfg).meta.keyframe_events
    return [min(int(np.searchsorted(t_ns, e.t_ns)), len(t_ns) - 1) for e in events]


def precision_recall(found: list[int], truth: list[int], tol: int = 1) -> tuple[float, float]:
    """Precision and recall of ``found`` keyframes against ``truth`` frames, matching within ``tol`` frames."""
    f, t = np.asarray(found), np.asarray(truth)
    precision = float(np.mean([np.abs(t - k).min() <= tol for k in f])) if len(f) else 0.0
    recall = float(np.mean([np.abs(f - k).min() <= tol for k in t])) if len(f) else 0.0
    return precision, recall


def episode_readers(ds: Path) -> list[EpisodeReader]:
    """Readers of the dataset's episodes in dataset order."""
    from dynarend_data.dataset.episodes import list_episodes

    return [EpisodeReader(p) for p in list_episodes(ds)]
