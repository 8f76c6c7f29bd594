"""The command's side: exit codes, --json, --plots, and folders that are neither a dataset nor records."""

from __future__ import annotations

import json

from validate_helpers import cli, edit_json, episode_dir


def test_json_output_parses_and_lists_findings(dataset, capsys):
    assert cli(str(dataset), "--json") == 0
    sound = json.loads(capsys.readouterr().out)
    assert sound["sound"] is True and sound["kind"] == "dataset" and sound["counts"]["error"] == 0
    assert {f["check"] for f in sound["findings"]} >= {"cross_camera", "end_effector"}
    edit_json(dataset / "dataset.json", lambda d: d["episodes"][0].update(frame_count=3))
    assert cli(str(dataset), "--json") == 1
    broken = json.loads(capsys.readouterr().out)
    assert broken["sound"] is False and broken["counts"]["error"] == 1
    (err,) = [f for f in broken["findings"] if f["severity"] == "error"]
    assert err["check"] == "frame_counts" and err["path"] == f"episodes/{episode_dir(dataset).name}/episode.json"
    assert "dataset.json lists 3 frames" in err["message"]
    assert set(err) == {"severity", "check", "path", "message"}


def test_readable_report(dataset, capsys):
    edit_json(episode_dir(dataset) / "episode.json", lambda d: d["cameras"]["front"].update(rgb_key="rgb/nope"))
    assert cli(str(dataset)) == 1
    out = capsys.readouterr().out
    first, *rest = out.splitlines()
    assert "NOT SOUND" in first and "1 error(s)" in first
    assert any(line.startswith("SEVERITY  CHECK") for line in rest)
    assert any(line.startswith("error") and "missing array 'rgb/nope'" in line for line in rest)
    assert "summary:" in out
    assert cli(str(dataset), "--quiet") == 1
    assert "info " not in capsys.readouterr().out


def test_plots_are_written_next_to_the_report(sound_dataset, sound_records, tmp_path, capsys):
    assert cli(str(sound_dataset), "--plots", str(tmp_path / "ds_plots")) == 0
    assert (tmp_path / "ds_plots" / "keyframes_per_episode.png").stat().st_size > 1000
    assert json.loads((tmp_path / "ds_plots" / "report.json").read_text())["sound"] is True
    assert (tmp_path / "ds_plots" / "report.txt").read_text().startswith("validate ")
    assert "plots: " in capsys.readouterr().out
    assert cli(str(sound_records), "--plots", str(tmp_path / "rec_plots"), "--json") == 0
    report = json.loads(capsys.readouterr().out)
    for name in ("keyframes_per_episode.png", "mask_coverage.png"):
        assert (tmp_path / "rec_plots" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(tmp_path / "rec_plots" / name) in report["plots"]


def test_neither_dataset_nor_records(tmp_path, capsys):
    assert cli(str(tmp_path)) == 1
    assert "not a dataset (no dataset.json) or a records folder" in capsys.readouterr().out
    assert cli(str(tmp_path / "missing"), "--json") == 1
    report = json.loads(capsys.readouterr().out)
    assert report["kind"] == "unknown" and "no such file" in report["findings"][0]["message"]
