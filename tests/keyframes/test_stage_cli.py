"""The keyframe stage over a dataset (files, stage record, refusal to overwrite, summary, warnings) and its CLI."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest
from dynarend_cli.cmd_keyframe import add_keyframe, run_keyframe
from kf_helpers import episode_readers

from dynarend_data.errors import ConfigError, KeyframeError
from dynarend_data.formats.base import config_hash
from dynarend_data.formats.dataset import DatasetManifest
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.keyframes.heuristics import KeyframeConfig, detect_keyframes
from dynarend_data.keyframes.stage import run_keyframes


@pytest.fixture
def dataset(synthetic_datasets, tmp_path) -> Path:
    """A private copy of the clean 30 Hz ROS dataset (the stage writes into it)."""
    src, _ = synthetic_datasets["ros30"]
    return Path(shutil.copytree(src, tmp_path / "ds"))


def test_stage_writes_keyframes_then_the_stage_record(dataset, tmp_path):
    before = DatasetManifest.load(dataset / "dataset.json")
    cfg = KeyframeConfig()
    report = run_keyframes(cfg, dataset, plots=tmp_path / "plots")
    assert report.summary == {"episodes": 3, "min": 7, "median": 7, "max": 7} and report.warnings == []
    for reader, ep in zip(episode_readers(dataset), report.episodes):
        m = KeyframesManifest.load(reader.path / "keyframes.json")
        want = detect_keyframes(reader.state(), cfg)
        assert m.method == "dwell" and m.parameters == cfg.model_dump(mode="json")
        assert m.keyframes == want.keyframes.tolist() == ep.keyframes
        assert m.next_keyframe == want.next_keyframe.tolist() and m.frame_count == reader.frame_count
        assert KeyframeConfig(**m.parameters) == cfg  # the parameters rebuild the config
        assert ep.plot is not None and ep.plot.stat().st_size > 10_000
    after = DatasetManifest.load(dataset / "dataset.json")
    rec = after.stages["keyframe"]
    assert rec.config_hash == config_hash(cfg) == report.config_hash and len(rec.input_hash) == 64
    assert after.stages["ingest"] == before.stages["ingest"] and after.episodes == before.episodes
    lines = report.summary_lines()
    assert lines[-1] == "keyframes per episode over 3 episode(s): min 7, median 7, max 7"
    assert "7 keyframes of 301 frames (4 stop, 2 gripper, 1 last)" in lines[0]
    assert not list(dataset.rglob("*.tmp")) and not list(dataset.rglob("*.partial"))

    with pytest.raises(KeyframeError, match="keyframes exist for 3 episode"):
        run_keyframes(cfg, dataset)
    peract = KeyframeConfig(rule="peract")
    report = run_keyframes(peract, dataset, overwrite=True)
    assert report.summary["min"] > 7
    assert DatasetManifest.load(dataset / "dataset.json").stages["keyframe"].config_hash == config_hash(peract)
    assert json.loads((dataset / "episodes" / "synth_0001" / "keyframes.json").read_text())["method"] == "peract"


def test_markers_given_at_ingest_merge_or_replace(synthetic_datasets, tmp_path):
    src, _ = synthetic_datasets["ros30"]
    bag = src.parent / "rec" / "synth_0001.bag"
    ds = tmp_path / "ds"
    run_ingest(IngestConfig(markers_s=(0.5, 5.0)), [bag], ds)
    only = run_keyframes(KeyframeConfig(mode="markers"), ds)
    assert only.episodes[0].keyframes == [15, 150, 300] and only.episodes[0].reasons == ["marker", "marker", "last"]
    merged = run_keyframes(KeyframeConfig(mode="merge"), ds, overwrite=True)
    assert merged.episodes[0].keyframes == [15, 47, 95, 108, 150, 190, 234, 248, 300]
    assert KeyframesManifest.load(ds / "episodes" / "synth_0001" / "keyframes.json").method == "dwell+markers"


def test_warnings_for_too_many_and_too_few_keyframes(real_fixtures, tmp_path):
    ds = tmp_path / "kuka"
    run_ingest(IngestConfig(), [real_fixtures / "kuka_lwr_joint_states.bag"], ds)
    seen: list[str] = []
    report = run_keyframes(KeyframeConfig(rule="peract"), ds, log=seen.append)
    many = [w for w in report.warnings if "more than 30" in w]
    assert len(many) == 1 and "re-triggers every 5 frames" in many[0] and "rule 'dwell'" in many[0]
    assert any("gripper state unknown in every frame" in w for w in report.warnings)
    assert seen == [f"warning: {w}" for w in report.warnings]
    report = run_keyframes(KeyframeConfig(mode="markers"), ds, overwrite=True)
    few = [w for w in report.warnings if "fewer than 2" in w]
    assert len(few) == 1 and "0 keyframe marker(s)" in few[0]
    report = run_keyframes(KeyframeConfig(), ds, overwrite=True)
    assert not [w for w in report.warnings if "keyframe(s)," in w]  # the defaults: 9, no count warning


def test_bad_datasets_give_keyframe_errors(dataset, tmp_path):
    with pytest.raises(KeyframeError, match="not a dataset"):
        run_keyframes(KeyframeConfig(), tmp_path / "nowhere")
    (dataset / "episodes" / "synth_0002" / "episode.json").unlink()
    with pytest.raises(KeyframeError, match=r"synth_0002.*episode\.json is missing"):
        run_keyframes(KeyframeConfig(), dataset)
    assert not list(dataset.rglob("keyframes.json"))  # nothing written
    assert "keyframe" not in DatasetManifest.load(dataset / "dataset.json").stages


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="dynarend keyframe")
    add_keyframe(parser)
    return parser.parse_args(list(argv))


def test_cli(dataset, tmp_path, capsys):
    plots = tmp_path / "plots"
    rc = run_keyframe(parse(str(dataset), "--velocity-threshold", "0.1", "--stop-buffer", "4", "--filter-window", "3",
                            "--min-dwell", "0.1", "--plots", str(plots)))
    out = capsys.readouterr().out
    assert rc == 0 and "keyframes per episode over 3 episode(s): min 7, median 7, max 7" in out
    assert sorted(p.name for p in plots.iterdir()) == ["synth_0001.png", "synth_0002.png", "synth_0003.png"]
    m = KeyframesManifest.load(dataset / "episodes" / "synth_0001" / "keyframes.json")
    assert m.parameters["filter_window"] == 3 and m.parameters["min_dwell_s"] == 0.1
    with pytest.raises(KeyframeError, match="--overwrite"):
        run_keyframe(parse(str(dataset)))
    rc = run_keyframe(parse(str(dataset), "--rule", "peract", "--criterion", "ee", "--ee-speed-threshold", "0.01",
                            "--mode", "merge", "--overwrite"))
    assert rc == 0 and KeyframesManifest.load(dataset / "episodes" / "synth_0001" / "keyframes.json").method == (
        "peract+markers")
    captured = capsys.readouterr()
    assert "no keyframe markers" in captured.err and "warning(s), see above" in captured.out
    with pytest.raises(ConfigError, match="filter_window"):
        run_keyframe(parse(str(dataset), "--filter-window", "4", "--overwrite"))
    with pytest.raises(SystemExit):
        parse(str(dataset), "--rule", "nope")
