"""One writer per dataset, records folder and export: a second one fails at once naming the first.

Writers are real CLI subprocesses. ``DYNAREND_LOCK_HOLD_S`` makes the first wait while it holds its lock, so the
second surely starts inside that window; the first then completes and its output validates.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dynarend_data.io import lock_path, writer_lock

DYNAREND = [sys.executable, "-m", "dynarend_cli"]
HOLD_S = "6"


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "CI": "1", **extra}


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DYNAREND, *args], capture_output=True, text=True, timeout=300, env=_env())


def _start_holding(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*DYNAREND, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(DYNAREND_LOCK_HOLD_S=HOLD_S))


def _wait_for_lock(target: Path, proc: subprocess.Popen[str], timeout: float = 120.0) -> Path:
    """Wait until ``proc`` holds the lock of ``target`` (its pid is in the lock file)."""
    path = lock_path(target)
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.communicate()
        try:
            if json.loads(path.read_text())["pid"] == proc.pid:
                return path
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"{proc.args} did not take the lock of {target} in {timeout} s")


def _assert_refused(r: subprocess.CompletedProcess[str], target: Path, holder: subprocess.Popen[str],
                    command: str, lock: Path) -> None:
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr
    assert f"{target}: another dynarend command is writing it" in lines[0]
    assert f"pid {holder.pid} " in lines[0] and f"`{command}`" in lines[0] and str(lock) in lines[0]
    assert holder.poll() is None  # refused while the first one still writes: at once, not after waiting


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two tiny ROS1 bags (10 frames of 64x48, one camera; different seeds)."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    base = SynthConfig(duration_s=2.0, width=64, height=48, camera_rate_hz=5.0, robot_rate_hz=20.0, num_cameras=1)
    first, second = synthesize([base.model_copy(update={"seed": s}) for s in (1, 2)],
                               tmp_path_factory.mktemp("lock_recs") / "recs", "ros1").episodes
    return first.recording, second.recording


@pytest.fixture(scope="module")
def keyframed(tmp_path_factory: pytest.TempPathFactory, recordings: tuple[Path, Path]) -> Path:
    """A keyframed dataset of the first recording (read-only: tests copy it)."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes

    ds = tmp_path_factory.mktemp("lock_ds") / "ds"
    run_ingest(IngestConfig(), [recordings[0]], ds)
    run_keyframes(KeyframeConfig(), ds)
    return ds


def _ids(ds: Path) -> list[str]:
    return [e["id"] for e in json.loads((ds / "dataset.json").read_text())["episodes"]]


def _sources(ds: Path) -> list[str]:
    return [e["source"] for e in json.loads((ds / "dataset.json").read_text())["episodes"]]


def test_two_ingests_into_one_dataset_the_second_fails_fast(tmp_path: Path, recordings: tuple[Path, Path]) -> None:
    first, second = recordings
    ds = tmp_path / "ds"
    a = _start_holding("ingest", str(first), "--out", str(ds))
    lock = _wait_for_lock(ds, a)
    b = _run("ingest", str(second), "--out", str(ds), "--overwrite")
    _assert_refused(b, ds, a, "dynarend ingest", lock)
    _, err = a.communicate(timeout=300)
    assert a.returncode == 0, err
    assert _sources(ds) == [str(first)]  # the first writer's dataset, whole; the second wrote nothing
    assert _run("validate", str(ds)).returncode == 0
    assert not lock.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_two_records_builds_with_different_configs_into_one_folder(tmp_path: Path, keyframed: Path) -> None:
    out = tmp_path / "records"
    a = _start_holding("records", str(keyframed), "--out", str(out), "--resolution", "32", "--frames", "keyframes")
    lock = _wait_for_lock(out, a)
    b = _run("records", str(keyframed), "--out", str(out), "--resolution", "24", "--frames", "all")
    _assert_refused(b, out, a, "dynarend records", lock)
    _, err = a.communicate(timeout=300)
    assert a.returncode == 0, err
    index = json.loads((out / "index.json").read_text())
    assert index["config"]["resolution"] == 32 and index["config"]["frames"] == "keyframes"
    keyframes = json.loads((keyframed / "episodes" / _ids(keyframed)[0] / "keyframes.json").read_text())["keyframes"]
    assert index["total_samples"] == len(keyframes)
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []  # no temporaries of either build
    v = _run("validate", str(out))
    assert v.returncode == 0, v.stdout + v.stderr
    assert not lock.exists()


def test_two_augments_of_one_dataset_the_second_fails_fast(tmp_path: Path, keyframed: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(keyframed, ds)
    args = ("--frames", "3", "--resolution", "24", "--voxel-size", "0.01")
    a = _start_holding("augment", str(ds), "--trajectories", "1", *args)
    lock = _wait_for_lock(ds, a)
    b = _run("augment", str(ds), "--trajectories", "2", *args)
    _assert_refused(b, ds, a, "dynarend augment", lock)
    _, err = a.communicate(timeout=300)
    assert a.returncode == 0, err
    n_kf = len(json.loads((ds / "episodes" / _ids(ds)[0] / "keyframes.json").read_text())["keyframes"])
    trajectories = sorted((ds / "augment").glob("*/*/*/poses.json"))
    assert len(trajectories) == n_kf  # one per keyframe: the first writer's config only
    v = _run("validate", str(ds))
    assert v.returncode == 0, v.stdout + v.stderr


def test_a_killed_writer_never_blocks_the_next(tmp_path: Path, recordings: tuple[Path, Path]) -> None:
    ds = tmp_path / "ds"
    a = subprocess.Popen([*DYNAREND, "ingest", str(recordings[0]), "--out", str(ds)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, env=_env(DYNAREND_LOCK_HOLD_S="60"), text=True)
    lock = _wait_for_lock(ds, a)
    a.send_signal(signal.SIGKILL)
    assert a.wait(timeout=30) == -signal.SIGKILL
    assert lock.exists()  # left behind, but nobody holds it: the kernel released the flock
    r = _run("ingest", str(recordings[1]), "--out", str(ds))
    assert r.returncode == 0, r.stderr
    assert _sources(ds) == [str(recordings[1])] and not lock.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_terminated_writer_cleans_up_like_an_interrupted_one(tmp_path: Path, recordings: tuple[Path, Path]) -> None:
    """SIGTERM (kill, a scheduler's limit): before, no handler, so the lock and the partial output were left."""
    ds = tmp_path / "ds"
    assert _run("ingest", str(recordings[0]), "--out", str(ds)).returncode == 0
    a = subprocess.Popen([*DYNAREND, "ingest", str(recordings[1]), "--out", str(ds), "--overwrite"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=_env(DYNAREND_LOCK_HOLD_S="60"),
                         text=True)
    lock = _wait_for_lock(ds, a)
    a.send_signal(signal.SIGTERM)
    assert a.wait(timeout=60) == 143
    assert a.stderr is not None and a.stderr.read().strip() == "error: terminated (SIGTERM)"
    assert not lock.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    assert _sources(ds) == [str(recordings[0])]  # the old dataset, whole


def test_the_lock_is_reentrant_in_one_process_and_shared_through_symlinks(tmp_path: Path) -> None:
    target = tmp_path / "ds"
    target.mkdir()
    (tmp_path / "alias").symlink_to(target)
    assert lock_path(tmp_path / "alias") == lock_path(target) == tmp_path / ".ds.lock"
    code = ("import sys; from pathlib import Path; from dynarend_data.io import writer_lock\n"
            "with writer_lock(Path(sys.argv[1]), 'other'): pass")
    with writer_lock(target, "dynarend keyframe") as path:
        assert path == tmp_path / ".ds.lock"
        doc = json.loads(path.read_text())
        assert doc["pid"] == os.getpid() and doc["command"] == "dynarend keyframe"
        with writer_lock(tmp_path / "alias", "nested"):  # the same process goes on
            pass
        assert path.exists()
        other = subprocess.run([sys.executable, "-c", code, str(tmp_path / "alias")], capture_output=True, text=True,
                               timeout=60)
        assert other.returncode == 1 and "LockError" in other.stderr and f"pid {os.getpid()} " in other.stderr
    assert not (tmp_path / ".ds.lock").exists()
    free = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, text=True, timeout=60)
    assert free.returncode == 0, free.stderr  # released with the with-block
