"""Writers that serialise a synthetic episode into every input format the ingest stage reads.

Formats (``fmt`` of :func:`write_episode`) and what ``out`` is for each:

- ``ros1``: a ROS1 bag file (``*.bag``), see :func:`dynarend_data.synthetic.writers.ros.write_ros1`.
- ``ros2-sqlite``: a ROS2 bag directory with sqlite3 storage, see
  :func:`dynarend_data.synthetic.writers.ros.write_ros2`.
- ``ros2-mcap``: a ROS2 bag directory with mcap storage.
- ``mcap``: a bare MCAP file (``*.mcap``), see :func:`dynarend_data.synthetic.writers.ros.write_mcap`.
- ``rlbench``: an RLBench dataset root; the episode goes to ``<root>/<task>/variation<V>/episodes/episode<E>/``,
  see :func:`dynarend_data.synthetic.writers.rlbench.write_rlbench`.

Every writer is atomic: it builds its output under a fresh temporary directory beside the target and renames it
into place at the end, so a failed or interrupted write leaves nothing half-written under the target's name. An
existing output is refused unless ``overwrite=True``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from dynarend_data.errors import SynthError

if TYPE_CHECKING:
    from dynarend_data.synthetic.types import SyntheticEpisodeLike

FORMATS = ("ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench")
DEPTH_ENCODINGS = ("16UC1", "32FC1")

__all__ = ["DEPTH_ENCODINGS", "FORMATS", "atomic_output", "write_episode"]


def write_episode(
    episode: SyntheticEpisodeLike,
    out: Path,
    fmt: str,
    *,
    overwrite: bool = False,
    depth_encoding: str = "16UC1",
) -> Path:
    """Write one synthetic episode in the given format.

    Args:
        episode: the episode to serialise.
        out: a ``.bag`` file (ros1), a bag directory (ros2-sqlite, ros2-mcap), a ``.mcap`` file (mcap) or an
            RLBench dataset root folder (rlbench).
        fmt: one of :data:`FORMATS`.
        overwrite: replace an existing output instead of refusing.
        depth_encoding: ``16UC1`` (millimetres) or ``32FC1`` (metres) for the ROS depth topics; ignored by rlbench.

    Returns:
        The path written: ``out`` itself, or for rlbench the episode folder under ``out``.

    Raises:
        SynthError: unknown format or depth encoding, existing output without ``overwrite``, or a failed write.
    """
    out = Path(out)
    if fmt not in FORMATS:
        raise SynthError(f"Unknown output format {fmt!r}; expected one of: {', '.join(FORMATS)}")
    if fmt == "rlbench":
        from dynarend_data.synthetic.writers.rlbench import write_rlbench

        return write_rlbench(episode, out, overwrite=overwrite)

    from dynarend_data.synthetic.writers import ros

    if fmt == "ros1":
        return ros.write_ros1(episode, out, overwrite=overwrite, depth_encoding=depth_encoding)
    if fmt == "mcap":
        return ros.write_mcap(episode, out, overwrite=overwrite, depth_encoding=depth_encoding)
    storage = "sqlite3" if fmt == "ros2-sqlite" else "mcap"
    return ros.write_ros2(episode, out, storage=storage, overwrite=overwrite, depth_encoding=depth_encoding)


@contextmanager
def atomic_output(out: Path, *, overwrite: bool) -> Iterator[Path]:
    """Give a fresh staging path for ``out`` and move it into place when the block succeeds.

    The staging path ``<parent>/.<name>.<random>.tmp/<name>`` does not exist yet (rosbags writers refuse existing
    paths) and keeps the final name, so files named after it (a ROS2 bag's ``<name>.db3``) come out right. On
    success an existing ``out`` (file or directory, only with ``overwrite``) is replaced; on failure the staging
    directory is removed and ``out`` is left untouched.

    Args:
        out: the final output path (file or directory).
        overwrite: allow replacing an existing ``out``.

    Yields:
        The staging path to write to.

    Raises:
        SynthError: ``out`` exists and ``overwrite`` is False, or the block did not create the staging path.
    """
    out = Path(out)
    if (out.exists() or out.is_symlink()) and not overwrite:
        raise SynthError(f"Output {out} exists already; pass overwrite=True to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    staged = tmpdir / out.name
    try:
        yield staged
        if not (staged.exists() or staged.is_symlink()):
            raise SynthError(f"Writing {out}: the writer produced nothing at {staged}")
        old = tmpdir / f"{out.name}.old"
        replaced = False
        if out.exists() or out.is_symlink():
            os.replace(out, old)
            replaced = True
        try:
            os.replace(staged, out)
        except OSError:
            if replaced:
                os.replace(old, out)
            raise
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
