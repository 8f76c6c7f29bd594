"""Ingest options on synthetic recordings: --undistort, --calib files, bounded memory."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.geometry.se3 import matrix_to_quat_xyzw, transform_points
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.ingest.topics import CameraTopics, TopicMap
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.run import synthesize
from dynarend_data.synthetic.scene import TABLE_TOP_Z

SMALL = dict(duration_s=2.0, width=96, height=72, camera_rate_hz=10.0, robot_rate_hz=50.0)


def table_height_error(reader, cam, i, object_id):
    K = reader.intrinsics(cam)
    d = reader.depth_m(cam, i)
    v, u = np.nonzero((object_id == 2) & (d > 0))
    pts = transform_points(reader.T_base_cam(cam, i), K.unproject(np.stack([u, v], 1).astype(float),
                                                                  d[v, u].astype(float)))
    return np.abs(pts[:, 2] - TABLE_TOP_Z)


def test_undistort(tmp_path):
    cfg = SynthConfig(seed=4, **SMALL, realism=RealismConfig(distortion=True))
    ep = generate_episode(cfg)
    rec = synthesize([cfg], tmp_path / "rec", "ros1").episodes[0].recording
    raw = EpisodeReader(tmp_path / "raw" / "episodes" /
                        run_ingest(IngestConfig(), [rec], tmp_path / "raw").episodes[0].id)
    und = EpisodeReader(tmp_path / "und" / "episodes" /
                        run_ingest(IngestConfig(undistort=True), [rec], tmp_path / "und").episodes[0].id)
    assert raw.intrinsics("front").distortion_model == "plumb_bob"
    assert und.intrinsics("front").distortion_model == "none"
    assert np.allclose(und.intrinsics("front").K, raw.intrinsics("front").K)
    ids = ep.frames_at(0)["front"].object_id
    # with the distortion model, the raw depth back-projects onto the table plane; undistorted depth with a pinhole
    # model does too (nearest-neighbour remap: sub-pixel shifts on a tilted plane cost a few millimetres)
    assert np.median(table_height_error(raw, "front", 0, ids)) < 1e-3
    und_ids, _ = raw.intrinsics("front").undistort_image(ids, interpolation="nearest")
    err = table_height_error(und, "front", 0, und_ids)
    assert np.median(err) < 2e-3 and np.percentile(err, 95) < 6e-3


def test_calibration_file_supplies_the_camera_pose(tmp_path):
    cfg = SynthConfig(seed=5, **SMALL)
    ep = generate_episode(cfg)
    rec = synthesize([cfg], tmp_path / "rec", "ros2-sqlite").episodes[0].recording
    T = ep.cameras[0].T_base_cam
    q = matrix_to_quat_xyzw(T[:3, :3])
    calib = tmp_path / "front_handeye.yaml"
    calib.write_text(
        "eye_on_hand: false\nrobot_base_frame: panda_link0\nrobot_effector_frame: panda_hand\n"
        "tracking_base_frame: ext_front\ntracking_marker_frame: marker\n"
        f"transformation:\n  x: {float(T[0, 3])!r}\n  y: {float(T[1, 3])!r}\n  z: {float(T[2, 3])!r}\n"
        f"  qx: {float(q[0])!r}\n  qy: {float(q[1])!r}\n  qz: {float(q[2])!r}\n  qw: {float(q[3])!r}\n"
    )
    tmap = TopicMap(
        cameras={"front": CameraTopics(rgb="/front/color/image_raw", camera_info="/front/color/camera_info",
                                       depth="/front/aligned_depth_to_color/image_raw", frame_id="ext_front")},
        base_frame="panda_link0",
    )
    report = run_ingest(IngestConfig(topic_map=tmap, calibration_files=(str(calib),)), [rec], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    assert np.abs(reader.T_base_cam("front", 0) - T).max() < 1e-9


@pytest.mark.slow
def test_memory_does_not_grow_with_recording_length(tmp_path):
    code = (
        "import json, resource, sys\n"
        "from pathlib import Path\n"
        "from dynarend_data.ingest.run import IngestConfig, run_ingest\n"
        "run_ingest(IngestConfig(), [Path(sys.argv[1])], Path(sys.argv[2]))\n"
        "print(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))\n"
    )
    rss = {}
    for seconds in (4.0, 40.0):
        cfg = SynthConfig(seed=1, duration_s=seconds, width=160, height=120, camera_rate_hz=15.0,
                          robot_rate_hz=50.0)
        rec = synthesize([cfg], tmp_path / f"rec{seconds:.0f}", "ros1").episodes[0].recording
        out = subprocess.run([sys.executable, "-c", code, str(rec), str(tmp_path / f"ds{seconds:.0f}")],
                             capture_output=True, text=True, check=True, timeout=300)
        rss[seconds] = json.loads(out.stdout.strip().splitlines()[-1]) / 1024  # MiB
    # 40 s holds 10x the frames (1202 camera frames, ~115 MB of pixels): peak memory must not follow
    assert rss[40.0] - rss[4.0] < 40, rss


def test_keyframe_markers_from_cli(tmp_path):
    cfg = SynthConfig(seed=6, **SMALL)
    rec = synthesize([cfg], tmp_path / "rec", "mcap").episodes[0].recording
    report = run_ingest(IngestConfig(markers_s=(0.5, 1.25)), [rec], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    t0 = int(reader.state()["t_ns"][0])
    assert [m - t0 for m in reader.manifest.keyframe_markers_ns] == [500_000_000, 1_250_000_000]
