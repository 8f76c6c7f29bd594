"""Replacing an output never destroys the old one first, and dynarend removes only what it wrote.

Kills are real: ``DYNAREND_FAILPOINT`` SIGKILLs the CLI process inside the swap window of ``ingest --overwrite``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from dynarend_data.errors import OwnershipError
from dynarend_data.io import FAILPOINTS, OWNER_MARKER, atomic_output, is_owned, recover, remove_owned

DYNAREND = [sys.executable, "-m", "dynarend_cli"]


def _run(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DYNAREND, *args], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "CI": "1", **(env or {})})


def _siblings(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


@pytest.fixture(scope="module")
def two_recordings(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two tiny ROS1 bags (different seeds), so that old and new datasets differ."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("recs")
    recs = []
    for seed in (1, 2):
        cfg = SynthConfig(seed=seed, duration_s=2.0, width=32, height=24, camera_rate_hz=5.0, robot_rate_hz=20.0,
                          num_cameras=1)
        recs.append(synthesize([cfg], tmp / f"s{seed}", "ros1").episodes[0].recording)
    return recs[0], recs[1]


def _episode_ids(ds: Path) -> list[str]:
    doc = json.loads((ds / "dataset.json").read_text())
    return [e["id"] for e in doc["episodes"]]


@pytest.mark.parametrize("point", FAILPOINTS)
def test_a_kill_anywhere_in_the_overwrite_swap_leaves_one_complete_dataset(
    tmp_path: Path, two_recordings: tuple[Path, Path], point: str
) -> None:
    old_rec, new_rec = two_recordings
    ds = tmp_path / "ds"
    assert _run("ingest", str(old_rec), "--out", str(ds)).returncode == 0
    old_ids = _episode_ids(ds)
    assert _run("ingest", str(new_rec), "--out", str(tmp_path / "ref")).returncode == 0
    new_ids = _episode_ids(tmp_path / "ref")
    assert new_ids != old_ids
    killed = _run("ingest", str(new_rec), "--out", str(ds), "--overwrite", env={"DYNAREND_FAILPOINT": point})
    assert killed.returncode == -signal.SIGKILL
    # whatever the point, DATASET is one complete dataset: the old one or the new one, never a mix or nothing
    assert (ds / "dataset.json").is_file(), f"{point}: {sorted(p.name for p in tmp_path.iterdir())}"
    ids = _episode_ids(ds)
    assert ids in (old_ids, new_ids)
    assert _run("validate", str(ds)).returncode == 0
    # the next run finishes or undoes the swap and collects the killed writer's temporaries
    again = _run("ingest", str(new_rec), "--out", str(ds), "--overwrite")
    assert again.returncode == 0, again.stderr
    assert _episode_ids(ds) == new_ids
    assert _siblings(ds) == []


def test_failed_replacement_keeps_the_old_folder_byte_for_byte(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with atomic_output(out, is_dir=True) as tmp:
        (tmp / "a.txt").write_text("old")
    with pytest.raises(RuntimeError), atomic_output(out, overwrite=True, is_dir=True) as tmp:
        (tmp / "a.txt").write_text("new, half written")
        raise RuntimeError("killed")
    assert (out / "a.txt").read_text() == "old"
    assert _siblings(out) == []
    assert is_owned(out) and (out / OWNER_MARKER).is_file()


def test_temporaries_of_a_dead_writer_are_collected_and_a_live_writers_are_kept(tmp_path: Path) -> None:
    from dynarend_data import io

    out = tmp_path / "ds"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".ds.{io._HOST}.{dead_pid}.abcd1234.partial"
    stale.mkdir()
    (stale / "big.bin").write_bytes(b"x" * 1000)
    live = tmp_path / f".ds.{io._HOST}.{os.getppid()}.abcd1234.partial"
    live.mkdir()
    foreign = tmp_path / ".ds.another-host.1.abcd1234.partial"  # another machine on a shared disk: not ours to judge
    foreign.mkdir()
    removed = recover(out)
    assert removed == [stale]
    assert live.is_dir() and foreign.is_dir() and not stale.exists()


def test_an_interrupted_swap_is_undone_when_the_new_output_never_arrived(tmp_path: Path) -> None:
    from dynarend_data import io

    out = tmp_path / "ds"
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    old = tmp_path / f".ds.{io._HOST}.{dead}.0badcafe.old"
    old.mkdir()
    (old / "dataset.json").write_text("{}")
    recover(out)
    assert (out / "dataset.json").read_text() == "{}" and not old.exists()


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_outputs_get_the_users_umask(tmp_path: Path, two_recordings: tuple[Path, Path], mask: int) -> None:
    code = ("import os, sys; os.umask(int(sys.argv[1], 8)); from dynarend_cli.main import main; "
            "sys.exit(main(sys.argv[2:]))")
    ds = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-c", code, oct(mask), "ingest", str(two_recordings[0]), "--out", str(ds)],
                       capture_output=True, text=True, env={**os.environ, "CI": "1"}, timeout=300)
    assert r.returncode == 0, r.stderr
    for p in [ds, *ds.rglob("*")]:
        mode = p.stat().st_mode & 0o777
        want = (0o777 if p.is_dir() else 0o666) & ~mask
        if (p.is_file() and mode & 0o111 == 0) or p.is_dir():
            assert mode == want, f"{p}: {oct(mode)} != {oct(want)}"


def test_files_written_through_mkstemp_or_safetensors_get_the_users_umask(
        tmp_path: Path, two_recordings: tuple[Path, Path]) -> None:
    """PLY, .rrd and checkpoint .safetensors files came out 0600 under umask 022 (mkstemp's and safetensors' mode)."""
    import torch
    from dynarend_cli.main import main

    from dynarend_data.train.checkpoint import save_checkpoint

    old = os.umask(0o022)
    try:
        ds = tmp_path / "ds"
        assert main(["ingest", str(two_recordings[0]), "--out", str(ds)]) == 0
        assert main(["keyframe", str(ds)]) == 0
        assert main(["export", str(ds), "--to", "ply", "--out", str(tmp_path / "ply")]) == 0
        assert main(["export", str(ds), "--to", "rerun", "--out", str(tmp_path / "x.rrd")]) == 0
        model = torch.nn.Linear(2, 2)
        ck = save_checkpoint(tmp_path / "run", 1, model, torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9),
                             {})
        files = [*(tmp_path / "ply").rglob("*.ply"), tmp_path / "x.rrd", *ck.glob("*.safetensors")]
        assert len(files) >= 4
        assert {f.name: oct(f.stat().st_mode & 0o777) for f in files} == {f.name: "0o644" for f in files}
    finally:
        os.umask(old)


def test_overwrite_refuses_a_folder_dynarend_did_not_write(tmp_path: Path, two_recordings: tuple[Path, Path]) -> None:
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "NOTES.txt").write_text("three years of work")
    r = _run("ingest", str(two_recordings[0]), "--out", str(mine), "--overwrite")
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(mine) in lines[0] and "NOTES.txt" in lines[0]
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in mine.iterdir()) == ["NOTES.txt"]
    assert (mine / "NOTES.txt").read_text() == "three years of work"
    with pytest.raises(OwnershipError):
        remove_owned(mine)
    assert (mine / "NOTES.txt").is_file()


def _job(folder: Path, sources: list[str], output: str) -> Path:
    doc = {"name": "t", "sources": sources, "stages": {"ingest": {}}, "output": output,
           "executor": {"kind": "local", "workers": 1}}
    path = folder / "job.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_run_refuses_an_output_that_holds_its_sources(tmp_path: Path, two_recordings: tuple[Path, Path]) -> None:
    import shutil

    out = tmp_path / "out"
    (out / "dataset" / "raw").mkdir(parents=True)
    bag = out / "dataset" / "raw" / "rec.bag"
    shutil.copy(two_recordings[0], bag)
    (out / "NOTES.txt").write_text("mine")
    before = bag.read_bytes()
    r = _run("run", str(_job(tmp_path, ["out/dataset/raw/*.bag"], "out")))
    assert r.returncode == 1 and "lies inside the output folder" in r.stderr and "sources.0" in r.stderr
    assert bag.read_bytes() == before and (out / "NOTES.txt").read_text() == "mine"
    # and the other way round: an output inside the source folder
    r = _run("run", str(_job(tmp_path, ["out"], "out/results")))
    assert r.returncode == 1 and "lies inside the source folder" in r.stderr
    assert not (out / "results").exists()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_an_output_that_is_holds_or_lies_in_its_input_is_refused(
        tmp_path: Path, two_recordings: tuple[Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    """Before, only ``dataset filter/merge`` (equality) and ``run`` checked: ``ingest r1 --out r1 --overwrite``
    replaced the recordings with the dataset, ``export --to ply --out DS/episodes --overwrite`` deleted the episodes,
    ``export --to rerun --out DS/dataset.json --overwrite`` (or any user file) became an .rrd."""
    import shutil

    from dynarend_cli.main import main

    recs = tmp_path / "recs"
    recs.mkdir()
    shutil.copy(two_recordings[0], recs / "a.bag")
    ds = tmp_path / "ds"
    assert main(["ingest", str(recs), "--out", str(ds)]) == 0 and main(["keyframe", str(ds)]) == 0
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    before = {"recs": _snapshot(recs), "ds": _snapshot(ds)}
    cases = [
        (["ingest", str(recs), "--out", str(recs)], "the output is the input"),
        (["ingest", str(recs / "a.bag"), "--out", str(recs)], "the output holds the input"),
        (["inspect", str(ds), "--out", str(ds)], "the output is the input"),
        (["export", str(ds), "--to", "ply", "--out", str(ds / "episodes")], "the output is inside the input"),
        (["export", str(ds), "--to", "colmap", "--out", str(ds / "episodes")], "the output is inside the input"),
        (["export", str(ds), "--to", "lerobot", "--out", str(ds)], "the output is the input"),
        (["export", str(ds), "--to", "rerun", "--out", str(ds / "dataset.json")], "the output is inside the input"),
        (["export", str(ds), "--to", "rerun", "--out", str(notes)], "not a rerun recording"),
        (["dataset", "filter", str(ds), "--out", str(ds)], "the output is the input"),
        (["records", str(ds), "--out", str(ds / "episodes")], "the output is inside the input"),
    ]
    for args, said in cases:
        capsys.readouterr()
        assert main([*args, "--overwrite"]) == 1, args
        err = capsys.readouterr().err
        assert err.startswith("error: ") and said in err and "Traceback" not in err, (args, err)
    assert {"recs": _snapshot(recs), "ds": _snapshot(ds)} == before and notes.read_text() == "mine"
    # a folder of recordings may hold the dataset made from them, and a dataset its records (validate looks there)
    assert main(["ingest", str(recs), "--out", str(recs / "dataset")]) == 0
    assert _snapshot(recs / "dataset")
    for _ in range(2):  # and rebuilt there with --overwrite
        assert main(["records", str(ds), "--out", str(ds / "records"), "--resolution", "16", "--overwrite"]) == 0
    assert {k: v for k, v in _snapshot(ds).items() if not k.startswith("records/")} == before["ds"]


def test_run_with_no_recording_done_removes_only_its_own_folders(tmp_path: Path) -> None:
    (tmp_path / "recs").mkdir()
    (tmp_path / "recs" / "broken.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\0" * 64)
    out = tmp_path / "out"
    (out / "dataset").mkdir(parents=True)
    (out / "dataset" / "mine.txt").write_text("not dynarend's")
    (out / "NOTES.txt").write_text("mine")
    r = _run("run", str(_job(tmp_path, ["recs/*.bag"], "out")))
    assert r.returncode == 1
    assert (out / "dataset" / "mine.txt").read_text() == "not dynarend's"
    assert (out / "NOTES.txt").read_text() == "mine"
    assert "not written by dynarend" in r.stderr or "not written by dynarend" in (out / "report.json").read_text()


def test_without_the_atomic_exchange_a_kill_between_the_renames_is_undone_by_the_next_run(
    tmp_path: Path, two_recordings: tuple[Path, Path]
) -> None:
    old_rec, new_rec = two_recordings
    ds = tmp_path / "ds"
    assert _run("ingest", str(old_rec), "--out", str(ds)).returncode == 0
    old = (ds / "dataset.json").read_bytes()
    env = {"DYNAREND_FAILPOINT": "io.after-aside", "DYNAREND_NO_RENAME_EXCHANGE": "1"}
    assert _run("ingest", str(new_rec), "--out", str(ds), "--overwrite", env=env).returncode == -signal.SIGKILL
    aside = [p for p in tmp_path.iterdir() if p.name.endswith(".old")]
    assert not ds.exists() and len(aside) == 1 and (aside[0] / "dataset.json").read_bytes() == old  # old: whole
    recover(ds)
    assert (ds / "dataset.json").read_bytes() == old and _siblings(ds) == []
    assert _run("validate", str(ds)).returncode == 0
