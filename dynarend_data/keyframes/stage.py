"""The keyframe stage: ``DATASET/episodes/<id>/keyframes.json`` for every episode, then ``dataset.json``'s record.

``run_keyframes(cfg, dataset)`` reads each episode's robot state, finds its keyframes with
:func:`~dynarend_data.keyframes.heuristics.detect_keyframes` and, once every episode succeeded, writes each
``keyframes.json`` atomically and then rewrites ``dataset.json`` (atomically, last: the stage's "done" marker) with
``stages["keyframe"]`` = the config hash, the input hash (sha256 over the episodes' ``episode.json`` files) and the
time. It refuses to replace existing keyframes without ``overwrite=True``. The report carries a per-dataset summary
(keyframes per episode: min, median, max) and a warning for every episode with fewer than 2 or more than 30
keyframes, with a hint at the cause. A one-frame episode has one keyframe, itself (one warning says so); an episode
without robot state gets time-based keyframes (see :mod:`dynarend_data.keyframes.heuristics`).
"""

from __future__ import annotations

import datetime as _dt
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from dynarend_data import __version__
from dynarend_data.dataset.hashes import keyframes_input_hash
from dynarend_data.dataset.layout import episode_dir
from dynarend_data.errors import DynarendError, KeyframeError
from dynarend_data.formats.base import config_hash
from dynarend_data.formats.common import StageRecord
from dynarend_data.formats.dataset import DatasetManifest
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.io import locked_output
from dynarend_data.keyframes.heuristics import KeyframeConfig, KeyframeResult, detect_keyframes
from dynarend_data.progress import track

__all__ = ["MAX_EXPECTED", "MIN_EXPECTED", "STAGE", "EpisodeKeyframes", "KeyframeReport", "run_keyframes"]

STAGE = "keyframe"
MIN_EXPECTED = 2
MAX_EXPECTED = 30


@dataclass(frozen=True)
class EpisodeKeyframes:
    """What the stage found in one episode."""

    id: str
    frame_count: int
    keyframes: list[int]
    reasons: list[str]
    criterion: str
    warnings: list[str] = field(default_factory=list)
    plot: Path | None = None

    @property
    def count(self) -> int:
        """Number of keyframes."""
        return len(self.keyframes)


@dataclass
class KeyframeReport:
    """What ``run_keyframes`` wrote: per-episode results, a summary and warnings."""

    dataset: Path
    config_hash: str
    input_hash: str
    episodes: list[EpisodeKeyframes] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def summary(self) -> dict[str, float]:
        """Keyframes per episode: ``episodes``, ``min``, ``median``, ``max`` (zeros for an empty dataset)."""
        counts = [e.count for e in self.episodes]
        if not counts:
            return {"episodes": 0, "min": 0, "median": 0, "max": 0}
        return {"episodes": len(counts), "min": min(counts), "median": statistics.median(counts),
                "max": max(counts)}

    def summary_lines(self) -> list[str]:
        """Human-readable lines: one per episode, then the per-dataset summary."""
        lines = []
        for e in self.episodes:
            by_reason: dict[str, int] = {}
            for r in e.reasons:
                for part in r.split("+"):
                    by_reason[part] = by_reason.get(part, 0) + 1
            detail = ", ".join(f"{n} {r}" for r, n in by_reason.items())
            plot = f"; timeline {e.plot}" if e.plot else ""
            lines.append(f"{e.id}: {e.count} keyframes of {e.frame_count} frames ({detail}){plot}")
        s = self.summary
        median = f"{s['median']:g}"
        lines.append(f"keyframes per episode over {s['episodes']} episode(s): min {s['min']}, median {median}, "
                     f"max {s['max']}")
        return lines


def _hint(res: KeyframeResult, cfg: KeyframeConfig) -> str:
    """Why an episode has too few or too many keyframes, and which option changes it."""
    unit = "rad/s" if res.criterion == "joint" else "m/s"
    n = len(res.keyframes)
    if res.criterion == "time" and cfg.mode != "markers":
        return (f"no robot state: keyframes are every {cfg.time_interval_s:g} s; change time_interval_s or add "
                f"markers")
    if n < MIN_EXPECTED and cfg.mode == "markers":
        return f"{len(res.markers)} keyframe marker(s) in the episode; use mode 'merge' to add the heuristic's"
    if n < MIN_EXPECTED:
        import numpy as np

        finite = res.speed[np.isfinite(res.speed)]
        low = f"{float(finite.min()):.3g} {unit}" if len(finite) else "unknown"
        return (f"the speed never stays within {res.threshold:g} {unit} (its minimum is {low}) outside the initial "
                f"rest; raise the threshold or add markers")
    stops = res.count("stop")
    if cfg.rule == "peract" and stops > len(res.intervals):
        return (f"{stops} stops in {len(res.intervals)} stationary intervals: the peract rule re-triggers every "
                f"{cfg.stop_buffer + 1} frames while the robot rests; try rule 'dwell'")
    return (f"{stops} stops in {len(res.intervals)} stationary intervals: the speed crosses {res.threshold:g} "
            f"{unit} often; try filter_window, min_dwell_s or a lower threshold, and check the timeline plot")


@locked_output("dataset", "dynarend keyframe", create_parent=False)
def run_keyframes(
    cfg: KeyframeConfig,
    dataset: Path,
    *,
    overwrite: bool = False,
    plots: Path | None = None,
    log: Callable[[str], None] | None = None,
) -> KeyframeReport:
    """Find the keyframes of every episode of ``dataset`` and write them (``keyframes.json``, then ``dataset.json``).

    Args:
        cfg: the options.
        dataset: a dataset folder written by ingest (``dataset.json`` + ``episodes/<id>/``).
        overwrite: replace keyframes that exist (without it, any existing ``keyframes.json`` is an error).
        plots: a folder to draw each episode's timeline into, as ``<id>.png`` (needs matplotlib); None = no plots.
        log: called with each warning as it is found (e.g. print to stderr).

    Returns:
        The report: per-episode keyframes, the summary, warnings.

    Raises:
        KeyframeError: no dataset, a missing episode, existing keyframes without ``overwrite``, or an episode whose
            state does not allow keyframe discovery (nothing is written then).
    """
    from dynarend_data.dataset.episodes import EpisodeReader

    dataset = Path(dataset)
    manifest_path = dataset / DatasetManifest.FILENAME
    if not manifest_path.is_file():
        raise KeyframeError(f"{dataset}: not a dataset (no {DatasetManifest.FILENAME}); run dynarend ingest first")
    try:
        ds = DatasetManifest.load(manifest_path)
    except DynarendError as err:
        raise KeyframeError(f"reading the dataset: {err}") from err
    dirs = [episode_dir(dataset, e.id) for e in ds.episodes]
    missing = [d for d in dirs if not (d / "episode.json").is_file()]
    if missing:
        raise KeyframeError(f"{missing[0]}: episode listed in {manifest_path} but its episode.json is missing")
    existing = [d.name for d in dirs if (d / KeyframesManifest.FILENAME).exists()]
    if existing and not overwrite:
        raise KeyframeError(f"{dataset}: keyframes exist for {len(existing)} episode(s) (e.g. {existing[0]}); pass "
                            f"--overwrite (overwrite=True) to replace them")
    chash = config_hash(cfg)
    report = KeyframeReport(dataset=dataset, config_hash=chash, input_hash=keyframes_input_hash(dirs))

    def warn(msg: str) -> None:
        report.warnings.append(msg)
        if log is not None:
            log(f"warning: {msg}")

    manifests: list[tuple[Path, KeyframesManifest]] = []
    params = cfg.model_dump(mode="json")
    for d in track(dirs, "keyframes"):
        try:
            reader = EpisodeReader(d)
            state = reader.state()
        except DynarendError as err:
            raise KeyframeError(f"episode {d.name!r}: reading its state: {err}") from err
        try:  # every chunk of the store is there (a missing one would reach later stages as black frames)
            reader.verify_chunks()
        except DynarendError as err:
            raise KeyframeError(f"episode {d.name!r}: {err}") from err
        res = detect_keyframes(state, cfg, markers_ns=reader.manifest.keyframe_markers_ns, episode=reader.id,
                               all_signals=plots is not None)
        for w in res.warnings:
            warn(f"{reader.id}: {w}")
        n = len(res.keyframes)
        if (n < MIN_EXPECTED and res.frame_count >= MIN_EXPECTED) or n > MAX_EXPECTED:  # one frame: said above
            bound = f"fewer than {MIN_EXPECTED}" if n < MIN_EXPECTED else f"more than {MAX_EXPECTED}"
            warn(f"{reader.id}: {n} keyframe(s), {bound}: {_hint(res, cfg)}")
        plot_path = None
        if plots is not None:
            from dynarend_data.keyframes.plot import plot_timeline

            plot_path = plot_timeline(res, Path(plots) / f"{reader.id}.png")
        manifests.append((d, KeyframesManifest(
            method=cfg.method,
            parameters=params,
            frame_count=res.frame_count,
            keyframes=res.keyframes.tolist(),
            next_keyframe=res.next_keyframe.tolist(),
        )))
        report.episodes.append(EpisodeKeyframes(
            id=reader.id, frame_count=res.frame_count, keyframes=res.keyframes.tolist(), reasons=list(res.reasons),
            criterion=res.criterion, warnings=list(res.warnings), plot=plot_path,
        ))
    for d, m in manifests:
        m.save(d / KeyframesManifest.FILENAME)
    record = StageRecord(
        config_hash=chash,
        input_hash=report.input_hash,
        finished_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        version=__version__,
    )
    ds.model_copy(update={"stages": {**ds.stages, STAGE: record}}).save(manifest_path)
    return report
