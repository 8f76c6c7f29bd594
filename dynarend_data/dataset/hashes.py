"""The input hash each stage records in ``dataset.json`` (``stages.<stage>.input_hash``) and the pipeline compares.

One definition per stage, used by the stage when it records its run and by :mod:`dynarend_data.pipeline` when it
decides whether a rerun is needed, so the two cannot drift apart.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

from dynarend_data.dataset.layout import EPISODE_FILE, KEYFRAMES_FILE

__all__ = ["augment_input_hash", "keyframes_input_hash", "sha256_of"]


def keyframes_input_hash(episode_dirs: Iterable[Path]) -> str:
    """The keyframe stage's input: sha256 over each episode's folder name and the sha256 of its ``episode.json``."""
    h = hashlib.sha256()
    for d in episode_dirs:
        h.update(Path(d).name.encode() + b"\0")
        h.update(hashlib.sha256((Path(d) / EPISODE_FILE).read_bytes()).digest())
    return h.hexdigest()


def augment_input_hash(episode_dirs: Iterable[Path]) -> str:
    """The augment stage's input: sha256 over the episodes' ``keyframes.json`` texts, concatenated in order."""
    return hashlib.sha256("".join((Path(d) / KEYFRAMES_FILE).read_text() for d in episode_dirs).encode()).hexdigest()


def sha256_of(path: Path) -> str:
    """sha256 of a file, or of a folder's files (relative names and contents, in sorted order).

    What ingest records as an episode's ``source.sha256`` and the pipeline compares to skip unchanged recordings.
    """
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()
