"""What every exporter needs: the episodes to export and the fused cloud of a keyframe."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dynarend_data.dataset.layout import CLOUD_FILE, keyframe_dir
from dynarend_data.errors import ExportError
from dynarend_data.geometry.pointcloud import PointCloud, Workspace


@dataclass
class ExportReport:
    """What an exporter wrote."""

    out: Path
    files: list[Path] = field(default_factory=list)
    episodes: list[str] = field(default_factory=list)
    points: int = 0
    images: int = 0

    def summary(self) -> str:
        """One line for people."""
        return (f"{len(self.episodes)} episode(s): {self.images} image(s), {self.points} point(s), "
                f"{len(self.files)} file(s) -> {self.out}")


def episode_dirs(dataset: Path, episode: str | None) -> list[Path]:
    """The episode folders of ``dataset`` (only ``episode`` when given); an ExportError when there are none."""
    from dynarend_data.dataset.episodes import select_episodes
    from dynarend_data.errors import DatasetError

    try:
        return select_episodes(dataset, episode)
    except DatasetError as err:
        raise ExportError(str(err)) from err


def checked_readers(dataset: Path, episode: str | None, *, keyframes: bool = True) -> list[tuple[Any, list[int]]]:
    """The episodes to export, read and checked before anything is written: ``(reader, keyframes)`` per episode.

    Every input an export reads is checked here, so a bad one fails the export before its output exists:
    ``dataset.json`` (its loader), each ``episode.json`` (its loader), each Zarr store (its metadata, every chunk
    there and its crc32c: :meth:`~dynarend_data.dataset.episodes.EpisodeReader.verify_chunks`) and, with
    ``keyframes``, each ``keyframes.json`` (an empty list where it is missing and not required).

    Raises:
        ExportError: naming the episode and what is wrong with it.
    """
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.errors import DynarendError
    from dynarend_data.formats import KeyframesManifest

    out: list[tuple[Any, list[int]]] = []
    for ep in episode_dirs(dataset, episode):
        try:
            reader = EpisodeReader(ep)
            reader.verify_chunks()
        except DynarendError as err:
            raise ExportError(f"episode {ep.name!r}: {err}") from err
        required = keyframes or (ep / KeyframesManifest.FILENAME).exists()
        out.append((reader, keyframes_of(ep) if required else []))
    return out


def keyframes_of(episode_dir: Path) -> list[int]:
    """The keyframes of an episode (``keyframes.json``); an error saying which command to run when missing."""
    from dynarend_data.formats import KeyframesManifest

    path = Path(episode_dir) / KeyframesManifest.FILENAME
    if not path.exists():
        raise ExportError(f"{path}: missing: run `dynarend keyframe` on the dataset first")
    return list(KeyframesManifest.load(path).keyframes)


def keyframe_cloud(dataset: Path, reader: Any, k: int, *, workspace: Workspace | None = None,
                   voxel_size: float | None = 0.005) -> PointCloud:
    """The fused cloud of keyframe ``k``: the augment stage's ``cloud.ply`` when it exists, else fused now.

    Raises:
        ExportError: naming the episode and keyframe when the PLY file is unreadable or the fusion fails.
    """
    from dynarend_data.errors import GeometryError
    from dynarend_data.geometry.pointcloud import fuse_episode_frame

    ply = keyframe_dir(Path(dataset), reader.id, k) / CLOUD_FILE
    try:
        if ply.exists():
            return PointCloud.load_ply(ply)
        return fuse_episode_frame(reader, k, workspace=workspace or Workspace(), voxel_size=voxel_size)
    except GeometryError as err:  # geometry's errors become this stage's, once, here
        raise ExportError(f"episode {reader.id} keyframe {k}: {err}") from err
