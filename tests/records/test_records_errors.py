"""Bad input: missing keyframes, existing or foreign output, unknown cameras, invalid configs; the CLI command."""

from __future__ import annotations

import argparse
import shutil

import pytest
from pydantic import ValidationError

from dynarend_data.errors import RecordsError
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig, parse_frames, parse_size


def test_a_dataset_without_keyframes_names_the_episode_and_the_fix(records_dataset, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(records_dataset, ds)
    ep = next((ds / "episodes").iterdir())
    (ep / "keyframes.json").unlink()
    with pytest.raises(RecordsError, match=rf"episode '{ep.name}'.*keyframes.json not found: run `dynarend keyframe"):
        build_records(RecordsConfig(), ds, tmp_path / "rec")
    assert not (tmp_path / "rec").exists()
    with pytest.raises(RecordsError, match="not a dataset"):
        build_records(RecordsConfig(), tmp_path / "nothing", tmp_path / "rec")


def test_existing_records_need_overwrite(records_dataset, tmp_path):
    cfg = RecordsConfig(resolution=16, generated_views=0, max_points=100, shard_size="100kB")
    out = tmp_path / "rec"
    first = build_records(cfg, records_dataset, out)
    with pytest.raises(RecordsError, match=r"complete records exist .*overwrite"):
        build_records(cfg, records_dataset, out)
    other = RecordsConfig(resolution=16, generated_views=0, max_points=100, shard_size="1MB")
    assert first.shards > 1
    again = build_records(other, records_dataset, out, overwrite=True)
    assert again.index.config_hash != first.index.config_hash and again.shards < first.shards
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["index.json", "records_config.json", *(s.name for s in again.index.shards)])


def test_a_folder_with_other_files_is_refused(records_dataset, tmp_path):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(RecordsError, match=r"not records.*notes\.txt"):
        build_records(RecordsConfig(), records_dataset, out, overwrite=True)
    assert (out / "notes.txt").read_text() == "mine"


def test_unknown_cameras_are_named(records_dataset, tmp_path):
    with pytest.raises(RecordsError, match=r"target camera\(s\) \['top'\] not in the episode"):
        build_records(RecordsConfig(cameras=("front", "top")), records_dataset, tmp_path / "rec")


def test_config_validation():
    assert RecordsConfig(shard_size="256MB").shard_size == 256_000_000
    assert RecordsConfig().shard_size == 256_000_000
    assert parse_size("1GiB") == 2**30 and parse_size("1.5k") == 1500 and parse_size(4096) == 4096
    cfg = RecordsConfig(frames="every:3")
    assert (cfg.frames, cfg.every, cfg.frames_spec) == ("every", 3, "every:3")
    assert parse_frames("keyframes") == ("keyframes", 1)
    for bad in ({"shard_size": "lots"}, {"frames": "some"}, {"every": 2}, {"cameras": ()},
                {"workspace_max": (3.0, 0.5, 1.6)}, {"resolution": 4}, {"nonsense": 1}):
        with pytest.raises(ValidationError):
            RecordsConfig(**bad)
    RecordsConfig(workspace_max=(3.0, 0.5, 1.6), points_dtype="float32")  # float32 points have no such limit


def test_cli_command(records_dataset, tmp_path, capsys):
    from dynarend_cli.cmd_records import add_records, run_records

    p = argparse.ArgumentParser()
    add_records(p)
    args = p.parse_args([str(records_dataset), "--out", str(tmp_path / "rec"), "--shard-size", "300kB",
                         "--frames", "every:2", "--resolution", "32", "--generated-views", "2", "--max-points", "500"])
    assert run_records(args) == 0
    out = capsys.readouterr().out
    assert "samples: 13" in out and "bytes per sample:" in out and "shards:" in out
    with pytest.raises(SystemExit):
        p.parse_args([str(records_dataset), "--out", "x", "--frames", "every:0"])
    with pytest.raises(SystemExit):
        p.parse_args([str(records_dataset), "--out", "x", "--shard-size", "big"])


def test_records_of_a_dataset_without_augment_say_so(small_dataset, tmp_path, capsys):
    """Before, records asked for 4 generated views by default, found none, and said nothing (validate did)."""
    from dynarend_cli.cmd_records import add_records, run_records

    p = argparse.ArgumentParser()
    add_records(p)
    common = ["--resolution", "32", "--max-points", "500", "--frames", "keyframes"]
    assert run_records(p.parse_args([str(small_dataset), "--out", str(tmp_path / "a"), *common])) == 0
    err = capsys.readouterr().err
    assert f"note: no generated or warped views in any sample: {small_dataset} has no augment output" in err
    assert "--generated-views 0" in err
    assert run_records(p.parse_args([str(small_dataset), "--out", str(tmp_path / "b"), *common,
                                     "--generated-views", "0"])) == 0
    assert "no generated or warped views" not in capsys.readouterr().err


def test_importing_records_does_not_import_torch():
    import subprocess
    import sys

    code = ("import sys, dynarend_data.records, dynarend_data.records.shards, dynarend_data.records.build, "
            "dynarend_data.records.merge, dynarend_data.records.layout, "
            "dynarend_cli.cmd_records; print(sorted(m for m in ('torch', 'cv2', 'zarr', 'webdataset') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
