"""Helpers of the pipeline tests (importable by name, also from spawned worker processes)."""

from __future__ import annotations

from pathlib import Path

import yaml

FORMATS = ("ros1", "ros2-sqlite", "mcap", "rlbench")
SCENE = dict(duration_s=2.0, width=64, height=48, camera_rate_hz=10.0, robot_rate_hz=50.0, num_cameras=2,
             num_distractors=1)
STAGES = {
    "ingest": {},
    "keyframe": {},
    "augment": {"trajectories": 1, "frames": 3, "resolution": 32},
    "records": {"resolution": 32, "generated_views": 1, "max_points": 512},
}


def write_job(folder: Path, **changes: object) -> Path:
    """A job file over ``recordings/`` beside it (a folder source and a glob source), 2 local workers."""
    doc: dict[str, object] = {
        "name": "test",
        "sources": ["recordings/ok", "recordings/*.bag"],
        "stages": STAGES,
        "output": "out",
        "executor": {"kind": "local", "workers": 2},
    }
    doc.update(changes)
    path = folder / "job.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def tree_bytes(folder: Path) -> dict[str, bytes]:
    """Relative path -> content of every file under ``folder``."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def tree_stat(folder: Path) -> dict[str, tuple[int, int]]:
    """Relative path -> (inode, mtime_ns) of every file under ``folder``."""
    return {str(p.relative_to(folder)): (p.stat().st_ino, p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}
