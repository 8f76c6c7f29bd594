import json
from pathlib import Path

import jsonschema
import pytest

from dynarend_data.errors import FormatError
from dynarend_data.formats import (
    AugmentTrajectory,
    CameraCalibration,
    DatasetEpisode,
    DatasetManifest,
    EpisodeCamera,
    EpisodeManifest,
    EpisodeRobot,
    EpisodeSource,
    KeyframesManifest,
    PipelineJob,
    RecordsIndex,
    ShardEntry,
    StageRecord,
    StreamSync,
    all_manifests,
    config_hash,
)
from dynarend_data.schemas import render_all

SCHEMAS = Path(__file__).resolve().parents[2] / "schemas"
EYE = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
CAL = CameraCalibration(width=320, height=240, K=[[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])


def examples():
    yield DatasetManifest(
        created_by="0.1.0",
        episodes=[DatasetEpisode(id="ep0", source="/data/a.bag", source_sha256="ab" * 32, frame_count=10)],
        cameras=["front", "wrist"],
        stages={"ingest": StageRecord(config_hash="c" * 64, input_hash="d" * 64, finished_at="2026-12-13T00:00:00Z",
                                      version="0.1.0")},
    )
    yield EpisodeManifest(
        id="ep0",
        instruction="put the red cube on the green pad",
        source=EpisodeSource(path="/data/a.bag", sha256="ab" * 32, kind="ros1"),
        frame_rate_hz=30.0,
        frame_count=10,
        cameras={
            "front": EpisodeCamera(calibration=CAL, T_base_cam=EYE, rgb_key="rgb/front", depth_key="depth/front"),
            "wrist": EpisodeCamera(calibration=CAL, poses_key="poses/wrist", rgb_key="rgb/wrist"),
        },
        robot=EpisodeRobot(joint_names=[f"j{i}" for i in range(7)]),
        sync={"front": StreamSync(seen=11, kept=10, dropped=1, max_offset_ms=4.2, median_offset_ms=1.0)},
    )
    yield KeyframesManifest(method="peract", frame_count=5, keyframes=[2, 4], next_keyframe=[2, 2, 2, 4, 4])
    yield AugmentTrajectory(episode="ep0", keyframe=2, trajectory=0, seed=1, base_camera="front",
                            orbit_center=(0.2, 0.0, 0.8), radius_m=1.1, offset_azimuth_deg=12.0,
                            offset_elevation_deg=-5.0, calibration=CAL, poses=[EYE, EYE])
    yield RecordsIndex(dataset_hash="a" * 64, config_hash="b" * 64,
                       shards=[ShardEntry(name="shard-000000.tar", samples=3, bytes=1024, sha256="0" * 64)],
                       total_samples=3, bytes_per_sample=341.3)
    yield PipelineJob(name="demo", sources=["recordings/*.bag"], output="out")


@pytest.mark.parametrize("manifest", list(examples()), ids=lambda m: m.FORMAT)
def test_round_trip_and_schema(manifest, tmp_path):
    path = manifest.save(tmp_path / "m.json")
    text = path.read_text()
    data = json.loads(text)
    assert list(data)[:2] == ["format", "format_version"]
    assert data["format"] == manifest.FORMAT and data["format_version"] == manifest.VERSION
    loaded = type(manifest).from_dict(data, source=str(path)) if isinstance(manifest, PipelineJob) else \
        type(manifest).load(path)
    assert loaded == manifest
    stem = next(s for s, m in all_manifests().items() if m is type(manifest))
    schema = json.loads((SCHEMAS / f"{stem}.schema.json").read_text())
    jsonschema.validate(data, schema)
    bad = {**data, "format_version": manifest.VERSION + 1}
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_schemas_are_up_to_date():
    rendered = render_all()
    on_disk = {p.name for p in SCHEMAS.glob("*.schema.json")}
    assert on_disk == set(rendered), "schemas/ and the models disagree on which formats exist: run `make schemas`"
    for name, text in rendered.items():
        assert (SCHEMAS / name).read_text() == text, f"schemas/{name} is out of date: run `make schemas`"


def _saved(tmp_path, **changes):
    m = KeyframesManifest(method="peract", frame_count=3, keyframes=[2], next_keyframe=[2, 2, 2])
    data = json.loads(m.to_json())
    data.update(changes)
    path = tmp_path / "keyframes.json"
    path.write_text(json.dumps(data))
    return path


def test_newer_version_is_refused_naming_file_and_field(tmp_path):
    path = _saved(tmp_path, format_version=7)
    with pytest.raises(FormatError) as e:
        KeyframesManifest.load(path)
    msg = str(e.value)
    assert str(path) in msg and "format_version" in msg and "7" in msg and "upgrade" in msg


@pytest.mark.parametrize("version", [0, -1, "1", None, True])
def test_unknown_version_is_refused(tmp_path, version):
    with pytest.raises(FormatError, match="format_version"):
        KeyframesManifest.load(_saved(tmp_path, format_version=version))


def test_wrong_format_is_refused(tmp_path):
    with pytest.raises(FormatError, match=r"field 'format': expected 'dynarend.keyframes', found 'dynarend.episode'"):
        KeyframesManifest.load(_saved(tmp_path, format="dynarend.episode"))


def test_invalid_field_names_the_field(tmp_path):
    with pytest.raises(FormatError) as e:
        KeyframesManifest.load(_saved(tmp_path, frame_count="many"))
    assert "keyframes.json" in str(e.value) and "field 'frame_count'" in str(e.value)
    with pytest.raises(FormatError, match="next_keyframe must have frame_count=3 entries, found 2"):
        KeyframesManifest.load(_saved(tmp_path, next_keyframe=[2, 2]))
    with pytest.raises(FormatError, match="field 'surprise'"):
        KeyframesManifest.load(_saved(tmp_path, surprise=1))


def test_nested_field_path_and_transform_checks(tmp_path):
    ep = next(m for m in examples() if isinstance(m, EpisodeManifest))
    data = json.loads(ep.to_json())
    data["cameras"]["front"]["T_base_cam"] = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    path = tmp_path / "episode.json"
    path.write_text(json.dumps(data))
    with pytest.raises(FormatError) as e:
        EpisodeManifest.load(path)
    assert "cameras.front.T_base_cam" in str(e.value) and "det" in str(e.value)


def test_not_json_and_missing(tmp_path):
    p = tmp_path / "dataset.json"
    p.write_text("{not json")
    with pytest.raises(FormatError, match=r"dataset.json: not valid JSON \(line 1"):
        DatasetManifest.load(p)
    with pytest.raises(FormatError, match="no such file"):
        DatasetManifest.load(tmp_path / "absent.json")


def test_pipeline_yaml(tmp_path):
    p = tmp_path / "job.yaml"
    p.write_text("format: dynarend.pipeline\nformat_version: 1\nname: j\nsources: ['a/*.bag']\noutput: out\n"
                 "executor: {kind: ray, workers: 2}\n")
    job = PipelineJob.load(p)
    assert job.executor.kind == "ray" and job.sources == ["a/*.bag"]
    p.write_text("format: dynarend.pipeline\nformat_version: 1\nname: j\nsources: []\noutput: out\n")
    with pytest.raises(FormatError, match="field 'sources'"):
        PipelineJob.load(p)


def test_manifests_are_frozen_and_hash_stably():
    m = KeyframesManifest(method="peract", frame_count=3, keyframes=[2], next_keyframe=[2, 2, 2])
    with pytest.raises(Exception, match="frozen"):
        m.method = "x"  # type: ignore[misc]
    same = KeyframesManifest(method="peract", frame_count=3, keyframes=[2], next_keyframe=[2, 2, 2])
    assert m.content_hash() == same.content_hash() == config_hash(m)
