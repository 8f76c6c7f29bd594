"""librealsense ``.bag`` recordings (RealSense Viewer / ``rs2::recorder``), end to end with no options (issue 16).

The recordings come from the synthetic layout writer (:mod:`dynarend_data.synthetic.writers.librealsense`): a
D435-like camera (colour 80x60 at 69 deg, depth 64x48 at 87 deg in its own camera, 15 mm apart), 6 fps, no /tf, no
robot, and the ROS2 mcap / sqlite3 copies rosbags-convert makes of it. The depth registration is checked against
a reprojection of the true depth-camera depth computed here with numpy from the rig's truth.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import IngestError
from dynarend_data.geometry.se3 import invert
from dynarend_data.ingest.register import register_depth
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.writers.librealsense import (
    d435_rig,
    frame_times_ns,
    realsense_messages,
    write_librealsense,
    write_realsense_messages,
)

FPS = 6  # the D435 recording ran at 6 fps
CFG = SynthConfig(seed=3, duration_s=2.0, width=64, height=48, num_cameras=1, camera_rate_hz=float(FPS),
                  robot_rate_hz=60.0)
N_FRAMES = 13  # 2 s at 6 fps, both ends
BAG_NAMES = {"ros1": "d435.bag", "ros2-mcap": "d435_mcap", "ros2-sqlite": "d435_sqlite"}
CAMERA_ONLY = "camera-only recording"


@pytest.fixture(scope="module")
def scene():
    ep = generate_episode(CFG)
    return ep, d435_rig(ep, fps=FPS)


@pytest.fixture(scope="module")
def ingested(scene, tmp_path_factory):
    """Each format written once and ingested with no options: {fmt: (dataset, report)}."""
    ep, rig = scene
    tmp = tmp_path_factory.mktemp("librealsense")
    out = {}
    for fmt, name in BAG_NAMES.items():
        bag = write_librealsense(ep, tmp / name, fmt=fmt, rig=rig)
        out[fmt] = (tmp / f"ds_{fmt}", run_ingest(IngestConfig(), [bag], tmp / f"ds_{fmt}"))
    return out


def _reader(ds: Path) -> EpisodeReader:
    return EpisodeReader(next((ds / "episodes").iterdir()))


def true_color_depth(ep, rig, t_ns: int) -> np.ndarray:
    """The colour camera's exact z-depth at ``t_ns`` (the generator's ray cast from the colour pose): NaN where
    nothing is hit. Registration is checked against it, not against another reprojection."""
    depth = np.asarray(ep.render(rig.color_K, rig.T_base_color, int(t_ns), CFG.depth_far_m).depth_m, np.float64)
    depth[~(depth > 0)] = np.nan
    return depth


def within_1cm(got: np.ndarray, ref: np.ndarray) -> tuple[float, int]:
    """Fraction of the pixels valid in both (registered > 0, reference hit) that agree within 1 cm, and their count."""
    both = (got > 0) & np.isfinite(ref)
    return float((np.abs(got - ref)[both] < 0.01).mean()), int(both.sum())


@pytest.mark.parametrize("fmt", list(BAG_NAMES))
def test_librealsense_bag_ingests_with_no_options(scene, ingested, fmt):
    ep, rig = scene
    ds, report = ingested[fmt]
    reader = _reader(ds)
    assert reader.frame_count == N_FRAMES
    assert reader.manifest.frame_rate_hz == pytest.approx(FPS, abs=1e-9)  # StreamInfo.fps, not an assumed 30 Hz
    assert reader.cameras == ["realsense"]
    tmap = report.topic_maps[reader.id]
    assert tmap.cameras["realsense"].rgb == "/device_0/sensor_1/Color_0/image/data"
    assert tmap.cameras["realsense"].depth == "/device_0/sensor_0/Depth_0/image/data"
    assert tmap.cameras["realsense"].depth_unit_m == pytest.approx(0.001, abs=1e-12)  # the Depth Units option
    # intrinsics from info/camera_info ("Inverse Brown Conrady" with zero coefficients: no distortion)
    K = reader.intrinsics("realsense")
    assert np.allclose(K.K, rig.color_K.K, atol=1e-9) and not K.is_distorted
    # the extrinsic used is the recording's, and the episode says where it came from
    meta = json.loads((reader.path / "episode.json").read_text())
    reg = meta["cameras"]["realsense"]["depth_to_color"]
    assert reg["source"] == "librealsense"
    assert "Color_0/tf/0" in reg["detail"] and "Depth_0/tf/0" in reg["detail"]
    assert np.abs(np.array(reg["T_color_depth"]) - rig.T_color_depth).max() < 1e-9
    # camera-only: the base frame is the colour camera, identity, said once
    assert meta["robot"]["base_frame"] == "realsense_color_optical_frame"
    np.testing.assert_allclose(reader.T_base_cam("realsense", 0), np.eye(4), atol=1e-12)
    assert sum(CAMERA_ONLY in w for w in report.warnings) == 1
    # depth registered onto colour: within 1 cm of the colour camera's true depth on >= 99 % of the valid pixels
    times = frame_times_ns(ep, rig)
    worst, compared = 1.0, 0
    for i in range(reader.frame_count):
        ref = true_color_depth(ep, rig, int(times[i]))
        got = reader.depth_m("realsense", i)
        assert got.shape == (rig.color_K.height, rig.color_K.width)
        frac, n = within_1cm(got, ref)
        worst, compared = min(worst, frac), compared + n
        assert (got > 0).mean() > 0.6  # filled, not only at reprojected points (0.69: the depth view is narrower)
    assert worst >= 0.99, worst
    assert compared > N_FRAMES * 1000  # ~1250 colour pixels per frame are hit by the reprojection


def test_the_check_tells_a_guessed_extrinsic_apart(scene):
    """The 99 %-within-1-cm check fails for the extrinsics a reader could get wrong (identity, inverted)."""
    ep, rig = scene
    true_depth = ep.render(rig.depth_K, rig.T_base_depth, 0, CFG.depth_far_m).depth_m
    ref = true_color_depth(ep, rig, 0)
    fracs = {name: within_1cm(register_depth(true_depth, rig.depth_K, rig.color_K, T), ref)[0]
             for name, T in (("right", rig.T_color_depth), ("identity", np.eye(4)),
                             ("inverted", invert(rig.T_color_depth)))}
    assert fracs["right"] >= 0.99
    assert fracs["identity"] < 0.95 and fracs["inverted"] < 0.9, fracs  # measured 0.91 and 0.76


def test_d405_depth_units_and_underscore_option_name(scene, tmp_path):
    """0.1 mm depth units (D405), in the option topic spelling of recent librealsense (``Depth_Units``)."""
    ep, rig = scene
    rig = dataclasses.replace(rig, depth_unit_m=0.0001, depth_units_option="Depth_Units")
    bag = write_librealsense(ep, tmp_path / "d405.bag", rig=rig)
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert report.topic_maps[reader.id].cameras["realsense"].depth_unit_m == 0.0001  # float32 0.0001 read as such
    ref = true_color_depth(ep, rig, 0)
    got = reader.depth_m("realsense", 0)
    frac, _ = within_1cm(got, ref)
    assert frac >= 0.99
    both = (got > 0) & np.isfinite(ref)
    # read with 0.001 m units the depth would be 10x too far; the median pixel is within a millimetre
    assert float(np.median(np.abs(got - ref)[both])) < 0.001


def test_a_bag_without_extrinsics_topics_is_refused(scene, tmp_path):
    ep, rig = scene
    bag = write_librealsense(ep, tmp_path / "no_tf.bag", rig=dataclasses.replace(rig, extrinsics=False))
    with pytest.raises(IngestError) as err:
        run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    msg = str(err.value)
    assert "\n" not in msg
    assert "camera realsense" in msg and "no depth-to-colour transform" in msg
    assert "64x48" in msg and "80x60" in msg  # what differs: depth and colour sizes
    assert "tf/<ref>" in msg  # what was looked for
    assert "depth_to_color" in msg and "--calib" in msg and "assume_aligned: true" in msg  # what to give
    assert not (tmp_path / "ds").exists()


def _single_colour_frame(ep, rig, tmp_path: Path, *, drop: tuple[str, ...]) -> Path:
    """One colour frame (the reference has a single stamp), every depth frame; topics in ``drop`` left out."""
    messages = [m for m in realsense_messages(ep, rig)
                if not (m.topic.endswith("Color_0/image/data") and m.fields["header"]["seq"] != 1)
                and not any(m.topic == d for d in drop)]
    return write_realsense_messages(messages, tmp_path / "one.bag")


@pytest.mark.parametrize("drop", [(), ("/device_0/sensor_1/Color_0/info",),
                                  ("/device_0/sensor_1/Color_0/info", "/device_0/sensor_0/Depth_0/info")],
                         ids=["colour-fps", "depth-fps", "depth-stamps"])
def test_a_single_stamp_reference_takes_the_other_streams_tolerance(scene, tmp_path, drop):
    """Colour 40 ms after depth: beyond an assumed 30 Hz (16.7 ms), within half of 6 fps's period (83.3 ms)."""
    ep, rig = scene
    rig = dataclasses.replace(rig, color_offset_ms=40.0)
    bag = _single_colour_frame(ep, rig, tmp_path, drop=drop)
    run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.frame_count == 1
    assert reader.manifest.frame_rate_hz == pytest.approx(FPS, rel=1e-6)
    assert reader.manifest.sync["/device_0/sensor_0/Depth_0/image/data"].max_offset_ms == pytest.approx(40.0, abs=0.01)


def test_a_sync_failure_names_the_smallest_offset_and_the_tolerance_that_pairs(scene, tmp_path):
    ep, rig = scene
    bag = write_librealsense(ep, tmp_path / "d435.bag", rig=rig)  # colour 4 ms after depth
    with pytest.raises(IngestError) as err:
        run_ingest(IngestConfig(tolerance_ms=2.0), [bag], tmp_path / "ds")
    msg = str(err.value)
    assert "within 2.0 ms" in msg and "the smallest offset found was 4.0 ms" in msg
    m = re.search(r"tolerance_ms: ([0-9.]+) would pair", msg)
    assert m is not None, msg
    suggested = float(m[1])
    assert 4.0 <= suggested <= 4.1
    run_ingest(IngestConfig(tolerance_ms=suggested), [bag], tmp_path / "ds")  # the suggestion pairs them
    assert _reader(tmp_path / "ds").frame_count == N_FRAMES


def test_keyframe_augment_records_validate(ingested, tmp_path):
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.reader import RecordsDataset
    from dynarend_data.validate.run import validate

    ds = tmp_path / "ds"
    shutil.copytree(ingested["ros1"][0], ds)
    kf = run_keyframes(KeyframeConfig(), ds)
    assert kf.episodes[0].keyframes == [6, 12]  # no robot: a keyframe every 1 s (6 frames) and the last frame
    assert kf.episodes[0].criterion == "time"
    aug = run_augment(AugmentConfig(trajectories=1, frames=4, resolution=32), ds)
    assert aug.workspace.startswith("workspace x [")
    rec = build_records(RecordsConfig(resolution=32, max_points=1500, generated_views=0, shard_size=400_000), ds,
                        tmp_path / "rec")
    assert rec.samples == N_FRAMES and rec.skipped == []
    samples = list(RecordsDataset(tmp_path / "rec", decode="numpy"))
    assert len(samples) == N_FRAMES
    for s in samples:
        assert s["meta"]["has_action"] is False and s["meta"]["cameras"] == ["realsense"]
        assert s["points"].shape[0] == 1500
    rep = validate(tmp_path / "rec")
    assert rep.ok, rep
    rep_ds = validate(ds)
    assert rep_ds.ok, rep_ds
    assert rep_ds.summary["mask_coverage"]["median"] > 0.3  # the augment views are not mostly empty


def test_synth_cli_writes_the_librealsense_layout(tmp_path, capsys):
    from dynarend_cli.main import main

    args = ["--duration", "2", "--width", "64", "--height", "48", "--rate", "6", "--cameras", "1",
            "--layout", "librealsense"]
    assert main(["synth", str(tmp_path / "rec"), "--format", "ros2-mcap", *args]) == 0
    report = run_ingest(IngestConfig(), [tmp_path / "rec" / "synth_0000"], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.cameras == ["realsense"] and reader.frame_count == N_FRAMES
    assert reader.manifest.frame_rate_hz == pytest.approx(FPS)
    K = reader.intrinsics("realsense")
    assert (K.width, K.height) == (64, 48)  # colour at the episode's size, depth at 4/5 of it, registered onto it
    meta = json.loads((reader.path / "episode.json").read_text())
    assert meta["cameras"]["realsense"]["depth_to_color"]["source"] == "librealsense"
    assert sum(CAMERA_ONLY in w for w in report.warnings) == 1
    capsys.readouterr()
    assert main(["synth", str(tmp_path / "rec2"), "--format", "mcap", *args]) == 1
    err = capsys.readouterr().err
    assert "--layout librealsense: format 'mcap'" in err and "ros1, ros2-mcap, ros2-sqlite" in err
    assert not (tmp_path / "rec2").exists()
