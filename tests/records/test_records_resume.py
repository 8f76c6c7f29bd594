"""Interrupted builds: SIGKILL at random points, a failure after some shards, tampered shards; then a rerun."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from dynarend_data.formats.records import RecordsIndex
from dynarend_data.records import build as build_mod
from dynarend_data.records.build import PROGRESS_FILENAME, build_records
from dynarend_data.records.config import RecordsConfig

# many small shards, so that kills land between and inside shard writes
KILL_CONFIG = dict(resolution=40, max_points=2000, generated_views=3, shard_size=150_000)

CHILD = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.build import build_records
    cfg = RecordsConfig.model_validate_json(sys.argv[1])
    print("ready", flush=True)
    build_records(cfg, Path(sys.argv[2]), Path(sys.argv[3]))
    print("done", flush=True)
    """
)


def _same(a: Path, b: Path) -> None:
    ia, ib = RecordsIndex.load(a / "index.json"), RecordsIndex.load(b / "index.json")
    assert ia == ib
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    for s in ia.shards:
        assert (a / s.name).read_bytes() == (b / s.name).read_bytes()


def _child(cfg: RecordsConfig, dataset: Path, out: Path) -> subprocess.Popen:
    env = {**os.environ, "DYNAREND_NO_PROGRESS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, cfg.model_dump_json(), str(dataset), str(out)],
                            stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    return proc


@pytest.fixture(scope="module")
def reference(records_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """An uninterrupted build in a child process, and how long it took after the child was ready."""
    out = tmp_path_factory.mktemp("ref") / "rec"
    proc = _child(RecordsConfig(**KILL_CONFIG), records_dataset, out)
    t0 = time.perf_counter()
    assert proc.stdout is not None and proc.stdout.readline().strip() == "done"
    seconds = time.perf_counter() - t0
    proc.wait(timeout=30)
    proc.stdout.close()
    return out, seconds


def test_sigkill_at_random_points_then_rerun_equals_an_uninterrupted_build(records_dataset, reference, tmp_path):
    ref, seconds = reference
    cfg = RecordsConfig(**KILL_CONFIG)
    interrupted = 0
    for seed in (1, 2, 3):
        out = tmp_path / f"rec{seed}"
        delay = random.Random(seed).uniform(0.05, 0.95) * seconds
        for _ in range(2 if seed == 3 else 1):  # seed 3: a second kill interrupts the resumed build
            proc = _child(cfg, records_dataset, out)
            time.sleep(delay)
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            assert proc.stdout is not None
            proc.stdout.close()
            if (out / "index.json").exists():
                break  # it finished before the kill
            interrupted += 1
            # what the progress file names is complete; anything else is a .tmp file or gets rebuilt
            prog_path = out / PROGRESS_FILENAME
            if prog_path.exists():
                for row in json.loads(prog_path.read_text())["shards"]:
                    assert (out / row["shard"]["name"]).stat().st_size == row["shard"]["bytes"]
            delay /= 2
        if not (out / "index.json").exists():
            assert build_records(cfg, records_dataset, out).samples == 25
        _same(out, ref)
    assert interrupted >= 2  # the kills did land mid-build


def test_a_failed_build_resumes_from_its_complete_shards(records_dataset, reference, tmp_path, monkeypatch):
    ref, _ = reference
    cfg = RecordsConfig(**KILL_CONFIG)
    out = tmp_path / "rec"
    real = build_mod._write_progress
    calls = []

    def failing(*args, **kw):
        real(*args, **kw)
        calls.append(1)
        if len(calls) == 4:  # the empty progress, then 3 shards
            raise OSError("disk on fire")

    monkeypatch.setattr(build_mod, "_write_progress", failing)
    with pytest.raises(Exception, match="disk on fire"):
        build_records(cfg, records_dataset, out)
    # a folder this build created is removed when it fails: nothing half-written is left
    assert not out.exists()
    calls.clear()
    out.mkdir()  # a folder that was there before (an interrupted build's): its complete shards are kept to resume
    with pytest.raises(Exception, match="disk on fire"):
        build_records(cfg, records_dataset, out)
    monkeypatch.setattr(build_mod, "_write_progress", real)
    assert not (out / "index.json").exists() and len(list(out.glob("shard-*.tar"))) == 3
    report = build_records(cfg, records_dataset, out)
    assert report.resumed_shards == 3
    _same(out, ref)


def test_a_tampered_or_foreign_progress_is_not_trusted(records_dataset, reference, tmp_path, monkeypatch):
    ref, _ = reference
    cfg = RecordsConfig(**KILL_CONFIG)
    out = tmp_path / "rec"
    real = build_mod._write_progress
    calls = []

    def failing(*args, **kw):
        real(*args, **kw)
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt

    monkeypatch.setattr(build_mod, "_write_progress", failing)
    with pytest.raises(KeyboardInterrupt):
        build_records(cfg, records_dataset, out)
    monkeypatch.setattr(build_mod, "_write_progress", real)
    raw = bytearray((out / "shard-000002.tar").read_bytes())
    raw[100] ^= 1
    (out / "shard-000002.tar").write_bytes(bytes(raw))
    report = build_records(cfg, records_dataset, out)
    assert report.resumed_shards == 2  # shard 2 no longer matches its sha256: rebuilt from there
    _same(out, ref)

    # progress of another config: everything is rebuilt
    other = RecordsConfig(**{**KILL_CONFIG, "seed": 1})
    (out / "index.json").unlink()
    monkeypatch.setattr(build_mod, "_write_progress", failing)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        build_records(other, records_dataset, out)
    monkeypatch.setattr(build_mod, "_write_progress", real)
    report = build_records(cfg, records_dataset, out)
    assert report.resumed_shards == 0
    _same(out, ref)
