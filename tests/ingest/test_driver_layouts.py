"""Synthetic recordings in each RGB-D driver's exact topic layout ingest with no options, depth on the true surface.

The writer (``dynarend_data.synthetic.writers.ros``, ``DRIVER_LAYOUTS``) reproduces each driver's topics, encodings,
frames, ``/tf_static`` and extrinsics message; ingest proposes the topic map itself. The truth is the synthetic
scene: the colour camera's exact depth at each frame's true time (``generate_episode(cfg).frames_at``), so the
depth ingest registered onto the colour pixels (from the raw depth camera and the extrinsic the driver publishes)
is checked against an independent render, and ``episode.json`` says which extrinsic was used and where from.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.errors import IngestError
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.ingest.register import register_depth
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.ingest.topics import CameraTopics, TopicMap
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import SyntheticEpisode, generate_episode
from dynarend_data.synthetic.writers.ros import (
    RosMessage,
    build_messages,
    depth_camera,
    driver_namespace,
    write_ros1,
    write_ros2,
)

SMALL: dict[str, Any] = dict(seed=5, duration_s=2.0, width=64, height=48, num_cameras=1, camera_rate_hz=5.0,
                             robot_rate_hz=25.0)


# Registered here from a depth camera: at 64x48 the table changes depth by ~4 cm per pixel, more than the z-buffer
# registration can resolve, so those recordings are 128x96 (rendering is cheap; see check_registered).
REGISTERED: dict[str, Any] = dict(width=128, height=96)


def cfg_of(layout: str, **kw: Any) -> SynthConfig:
    return SynthConfig(**{**SMALL, **kw}, driver_layout=layout)  # type: ignore[arg-type]


def check_registered(ep: SyntheticEpisode, reader: EpisodeReader, names: dict[str, str]) -> None:
    """Depth registered by ingest: exactly the independent registration with the true parameters, and on the true
    surface (mesh registration, realsense-ros-unaligned ros1 at 128x96: 99.7 % within 1 cm, median 0.27 mm, surface
    median 1.6 mm, coverage 0.944; the earlier footprint splat: 79 %, 8.8 mm, 3.4 mm)."""
    # max over every pixel: the store keeps millimetres, and the mesh's edge rule can decide a pixel at an object's
    # rim differently on the rounded input than on the exact one
    assert registration_error(ep, reader, names) <= 0.005
    err = depth_error(ep, reader, names)
    assert err["pose_err"] < 1e-6
    assert err["surface_median_m"] < 0.0025 and err["median_m"] < 0.001
    assert err["within_1cm"] >= 0.99 and err["coverage"] > 0.9


def write(tmp: Path, ep: SyntheticEpisode, layout: str, fmt: str, drop: tuple[str, ...] = (),
          edit: Any = None) -> Path:
    """The episode as a ROS1 bag or ROS2 mcap bag in ``layout``, without the topics containing any of ``drop``."""
    ros2 = fmt != "ros1"
    msgs = (m for m in build_messages(ep, layout=layout, ros2=ros2) if not any(d in m.topic for d in drop))
    if edit is not None:
        msgs = (edit(m) for m in msgs)
    if ros2:
        return write_ros2(ep, tmp / "rec", storage="mcap", messages=msgs, overwrite=True)
    return write_ros1(ep, tmp / "rec.bag", messages=msgs, overwrite=True)


def ingest(tmp: Path, rec: Path, tmap: TopicMap | None = None) -> tuple[EpisodeReader, dict[str, Any]]:
    report = run_ingest(IngestConfig(topic_map=tmap), [rec], tmp / "ds")
    folder = tmp / "ds" / "episodes" / report.episodes[0].id
    return EpisodeReader(folder), json.loads((folder / "episode.json").read_text())


def depth_error(ep: SyntheticEpisode, reader: EpisodeReader, names: dict[str, str]) -> dict[str, float]:
    """Registered depth against the colour camera's true depth and the true surface, on :func:`checked_frames`.

    Returns ``within_1cm`` (fraction of valid pixels, both > 0, within 1 cm of the true depth), ``median_m``
    (median absolute depth error), ``surface_median_m`` (median distance of the back-projected points to the true
    surface, sampled by a 4x denser render of the colour camera), ``coverage`` (fraction of the true depth's pixels
    that have a registered depth) and ``pose_err`` (largest |T_base_cam - truth|).
    """
    import open3d as o3d

    errs, surf, covered, truth_px, pose_err = [], [], 0, 0, 0.0
    t_ns = reader.state()["t_ns"]
    specs = {c.name: c for c in ep.cameras}
    for i, t in checked_frames(t_ns):
        truth = ep.frames_at(int(t))
        for stored, spec in names.items():
            got = reader.depth_m(stored, i).astype(np.float64)
            want = truth[spec].depth_m.astype(np.float64)
            valid = (got > 0) & (want > 0) & np.isfinite(got) & np.isfinite(want)
            errs.append(np.abs(got - want)[valid])
            covered += int(valid.sum())
            truth_px += int((want > 0).sum())
            T_base_cam = ep.camera_pose_at(specs[spec], int(t))
            pose_err = max(pose_err, float(np.abs(reader.T_base_cam(stored, i) - T_base_cam).max()))
            K = specs[spec].intrinsics
            K4 = CameraIntrinsics(4 * K.width, 4 * K.height, 4 * K.fx, 4 * K.fy, 4 * K.cx + 1.5, 4 * K.cy + 1.5)
            dense = ep.render(K4, T_base_cam, int(t), specs[spec].far).depth_m.astype(np.float64)
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points(got, K, T_base_cam)))
            surface = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points(dense, K4, T_base_cam)))
            surf.append(np.asarray(cloud.compute_point_cloud_distance(surface)))
    e = np.concatenate(errs)
    return {"within_1cm": float((e < 0.01).mean()), "median_m": float(np.median(e)),
            "surface_median_m": float(np.median(np.concatenate(surf))), "coverage": covered / truth_px,
            "pose_err": pose_err}


def checked_frames(t_ns: np.ndarray) -> list[tuple[int, int]]:
    """The first, middle and last frames (index, stamp): the arm and the picked object move between them."""
    n = len(t_ns)
    return [(i, int(t_ns[i])) for i in sorted({0, n // 2, n - 1})]


def points(depth: np.ndarray, K: CameraIntrinsics, T_base_cam: np.ndarray) -> np.ndarray:
    """(N, 3) base-frame points of the valid pixels of a z-depth image."""
    valid = depth > 0
    p = K.pixel_rays()[valid] * depth[valid][:, None]
    return np.asarray(p @ T_base_cam[:3, :3].T + T_base_cam[:3, 3])


def registration_error(ep: SyntheticEpisode, reader: EpisodeReader, names: dict[str, str]) -> float:
    """Largest |stored depth - register_depth(the recorded depth-camera image, true intrinsics, true extrinsic)|.

    The recorded image is re-rendered from the depth camera (``depth_camera``) at each frame's true time and rounded
    to millimetres as the writer does, so this checks that ingest used the right depth intrinsics and the right
    extrinsic in the right direction and order, independently of the extrinsic the recording carries.
    """
    worst = 0.0
    specs = {c.name: c for c in ep.cameras}
    for i, t in checked_frames(reader.state()["t_ns"]):
        for stored, spec in names.items():
            dK, T_color_depth = depth_camera(specs[spec])
            T_base_depth = ep.camera_pose_at(specs[spec], int(t)) @ T_color_depth
            raw = np.rint(ep.render(dK, T_base_depth, int(t), specs[spec].far).depth_m.astype(np.float64) * 1000)
            want = register_depth(raw / 1000.0, dK, specs[spec].intrinsics, T_color_depth).astype(np.float64)
            worst = max(worst, float(np.abs(reader.depth_m(stored, i).astype(np.float64) - want).max()))
    return worst


def source_of(episode: dict[str, Any], cam: str) -> str:
    return str(episode["cameras"][cam]["depth_to_color"]["source"])


# ------------------------------------------------------------------------------------------------ every layout
@pytest.mark.parametrize(("layout", "fmt", "source"), [
    ("realsense-ros", "ros1", "driver"),
    ("realsense-ros", "ros2-mcap", "driver"),
    ("realsense-ros-unaligned", "ros1", "topic"),
    ("realsense-ros-unaligned", "ros2-mcap", "topic"),
    ("azure-kinect", "ros1", "driver"),
    ("azure-kinect", "ros2-mcap", "driver"),
    ("orbbec", "ros2-mcap", "topic"),
    ("plain", "ros1", "driver"),
    ("plain", "ros2-mcap", "driver"),
])
def test_layout_ingests_with_no_options(tmp_path: Path, layout: str, fmt: str, source: str) -> None:
    ep = generate_episode(cfg_of(layout, **({} if source == "driver" else REGISTERED)))
    reader, episode = ingest(tmp_path, write(tmp_path, ep, layout, fmt))
    assert reader.cameras == ["camera"]
    assert reader.frame_count == 11  # 2 s at 5 Hz
    assert source_of(episode, "camera") == source
    K = reader.intrinsics("camera")
    assert np.allclose(K.K, ep.cameras[0].intrinsics.K, atol=1e-9)
    assert (K.width, K.height) == (ep.cameras[0].intrinsics.width, ep.cameras[0].intrinsics.height)
    if source == "driver":  # the driver's registered depth, stored as recorded: the rounded millimetres
        err = depth_error(ep, reader, {"camera": "front"})
        assert err["pose_err"] < 1e-6
        assert err["median_m"] <= 0.0005 and err["within_1cm"] == 1.0 and err["coverage"] == 1.0
        assert err["surface_median_m"] < 0.005  # the floor of the 4x surface sampling at 64x48 (3.4 mm)
    else:  # registered here from the depth camera through the published extrinsic
        check_registered(ep, reader, {"camera": "front"})
        _, T_color_depth = depth_camera(ep.cameras[0])
        T = np.asarray(episode["cameras"]["camera"]["depth_to_color"]["T_color_depth"])
        assert np.abs(T - T_color_depth).max() < 1e-9


def test_realsense_ros1_aligned_tf_static_has_the_aligned_frame(tmp_path: Path) -> None:
    """ros1-legacy with align_depth: camera_color_optical_frame hangs off camera_aligned_depth_to_color_frame."""
    ep = generate_episode(cfg_of("realsense-ros"))
    msgs = list(build_messages(ep, layout="realsense-ros", ros2=False))
    tf = next(m for m in msgs if m.topic == "/tf_static").fields["transforms"]
    parents = {t["child_frame_id"]: t["header"]["frame_id"] for t in tf}
    assert len(parents) == len(tf)  # one transform per child, as tf2_ros's StaticTransformBroadcaster keeps
    assert parents["camera_color_optical_frame"] == "camera_aligned_depth_to_color_frame"
    assert parents["camera_aligned_depth_to_color_frame"] == parents["camera_color_frame"] == "camera_link"
    assert parents["camera_depth_optical_frame"] == "camera_depth_frame"
    ros2 = next(m for m in build_messages(ep, layout="realsense-ros", ros2=True) if m.topic == "/tf_static")
    assert {t["child_frame_id"]: t["header"]["frame_id"] for t in ros2.fields["transforms"]}[
        "camera_color_optical_frame"] == "camera_color_frame"
    topics = {m.topic: m.msgtype for m in msgs}
    assert topics["/camera/extrinsics/depth_to_color"] == "realsense2_camera/msg/Extrinsics"
    enc = {m.topic: m.fields["encoding"] for m in msgs if m.msgtype == "sensor_msgs/msg/Image"}
    assert enc == {"/camera/color/image_raw": "rgb8", "/camera/depth/image_rect_raw": "16UC1",
                   "/camera/aligned_depth_to_color/image_raw": "16UC1"}


def test_multi_camera_realsense_ros2_unaligned(tmp_path: Path) -> None:
    """Two fixed cameras and a wrist camera, each under /<name>/<name>/ as the ROS2 multi-camera launch names them."""
    layout = "realsense-ros-unaligned"
    ep = generate_episode(cfg_of(layout, num_cameras=2, wrist_camera=True, **REGISTERED))
    assert driver_namespace(layout, "wrist", 3, ros2=True) == ("/wrist/wrist", "wrist")
    reader, episode = ingest(tmp_path, write(tmp_path, ep, layout, "ros2-mcap"))
    names = {"front": "front", "left_shoulder": "left_shoulder", "wrist": "wrist"}
    assert reader.cameras == sorted(names)
    assert {source_of(episode, c) for c in names} == {"topic"}
    check_registered(ep, reader, names)


# ----------------------------------------------------------------------------- the extrinsic from the tf tree
@pytest.mark.parametrize(("layout", "fmt", "drop"), [
    ("azure-kinect", "ros1", ("depth_to_rgb",)),  # recorded without the driver's registered depth
    ("azure-kinect", "ros2-mcap", ("depth_to_rgb",)),
    ("orbbec", "ros2-mcap", ("/depth_to_color",)),  # OrbbecSDK_ROS2 2.x: enable_publish_extrinsic defaults false
])
def test_extrinsic_from_tf_static(tmp_path: Path, layout: str, fmt: str, drop: tuple[str, ...]) -> None:
    ep = generate_episode(cfg_of(layout, **REGISTERED))
    reader, episode = ingest(tmp_path, write(tmp_path, ep, layout, fmt, drop))
    assert source_of(episode, "camera") == "tf"
    _, T_color_depth = depth_camera(ep.cameras[0])
    T = np.asarray(episode["cameras"]["camera"]["depth_to_color"]["T_color_depth"])
    assert np.abs(T - T_color_depth).max() < 1e-9
    check_registered(ep, reader, {"camera": "front"})


# ----------------------------------------------------------------------------------- never register on a guess
def without_depth_tf(m: RosMessage) -> RosMessage:
    """/tf_static without the depth camera's frames (as with realsense-ros publish_tf:=false and a hand-made colour
    camera mount): the colour camera stays posed, nothing relates the depth camera to it."""
    if m.topic != "/tf_static":
        return m
    kept = [t for t in m.fields["transforms"] if "depth" not in t["child_frame_id"]]
    return RosMessage(m.topic, m.log_ns, m.msgtype, {"transforms": kept}, latched=m.latched)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap"])
def test_unaligned_without_extrinsics_is_refused(tmp_path: Path, fmt: str) -> None:
    layout = "realsense-ros-unaligned"
    ep = generate_episode(cfg_of(layout))
    # without the extrinsics topic the tf tree still relates the two frames
    _, episode = ingest(tmp_path / "tf", write(tmp_path, ep, layout, fmt, drop=("extrinsics",)))
    assert source_of(episode, "camera") == "tf"
    # without either: refused, naming what is missing and how to give it
    rec = write(tmp_path, ep, layout, fmt, drop=("extrinsics",), edit=without_depth_tf)
    with pytest.raises(IngestError) as err:
        ingest(tmp_path, rec)
    msg = str(err.value)
    assert "no depth-to-colour transform was found" in msg and "assume_aligned: true" in msg
    assert "depth_to_color: <topic>" in msg and "differ in size and intrinsics and frame" in msg
    assert "\n" not in msg
    # assume_aligned cannot make a 56x42 depth image sit on 64x48 colour pixels
    ns = driver_namespace(layout, "front", 1, ros2=fmt != "ros1")[0]
    tmap = TopicMap(cameras={"camera": CameraTopics(
        rgb=f"{ns}/color/image_raw", camera_info=f"{ns}/color/camera_info", depth=f"{ns}/depth/image_rect_raw",
        depth_camera_info=f"{ns}/depth/camera_info", assume_aligned=True)})
    with pytest.raises(IngestError, match=r"assume_aligned is set, but depth .* is 56x42 and colour .* is 64x48"):
        ingest(tmp_path, rec, tmap)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap"])
def test_unaligned_depth_without_its_camera_info_is_refused(tmp_path: Path, fmt: str) -> None:
    """Raw depth with its extrinsic but no depth camera_info: its intrinsics are unknown, so it is refused.

    Before, the colour intrinsics stood in for them with exit 0 (a realsense-ros layout at 128x96: 31 mm median
    error, 17 % of points within 1 cm).
    """
    layout = "realsense-ros-unaligned"
    ep = generate_episode(cfg_of(layout))
    rec = write(tmp_path, ep, layout, fmt, drop=("depth/camera_info",))
    with pytest.raises(IngestError) as err:
        ingest(tmp_path, rec)
    msg = str(err.value)
    ns = driver_namespace(layout, "front", 1, ros2=fmt != "ros1")[0]
    assert f"depth {ns}/depth/image_rect_raw" in msg and "is not on the colour pixels (registered by topic" in msg
    assert "needs its own intrinsics, but the topic map names no depth_camera_info" in msg
    assert f"such as {ns}/depth/camera_info" in msg and "\n" not in msg
    assert not (tmp_path / "ds").exists()


def test_assume_aligned_accepted_when_sizes_match(tmp_path: Path) -> None:
    """Depth on the colour pixels but in a frame the tf tree does not know: refused, then accepted when the map
    says assume_aligned: true, and then stored as recorded."""
    layout = "plain"
    ep = generate_episode(cfg_of(layout))

    def other_frame(m: RosMessage) -> RosMessage:
        if m.topic.startswith("/camera/depth/"):
            return RosMessage(m.topic, m.log_ns, m.msgtype,
                              {**m.fields, "header": {**m.fields["header"], "frame_id": "depth_sensor"}})
        return m

    rec = write(tmp_path, ep, layout, "ros1", edit=other_frame)
    with pytest.raises(IngestError, match=r"differ in frame, and no depth-to-colour transform was found"):
        ingest(tmp_path, rec)
    tmap = TopicMap(cameras={"camera": CameraTopics(
        rgb="/camera/image_raw", camera_info="/camera/camera_info", depth="/camera/depth/image_raw",
        depth_camera_info="/camera/depth/camera_info", assume_aligned=True)})
    reader, episode = ingest(tmp_path, rec, tmap)
    assert source_of(episode, "camera") == "assumed_aligned"
    err = depth_error(ep, reader, {"camera": "front"})
    assert err["median_m"] <= 0.0005 and err["within_1cm"] == 1.0 and err["coverage"] == 1.0


def test_driver_registered_depth_is_not_moved_again_by_a_mapped_extrinsic(tmp_path: Path) -> None:
    """Orbbec with depth_registration: registered depth on depth/image_raw (colour frame, colour intrinsics) beside
    a /camera/depth_to_color extrinsic that the driver still publishes. The proposer maps the topic; applying it
    would move the depth a second time (median 4.9 mm off, 74 % within 1 cm), so the driver's depth is kept."""
    ep = generate_episode(cfg_of("plain"))
    extrinsic = next(m for m in build_messages(ep, layout="orbbec", ros2=True) if m.topic.endswith("depth_to_color"))
    msgs = [*build_messages(ep, layout="plain", ros2=True),
            RosMessage("/camera/depth_to_color", extrinsic.log_ns, extrinsic.msgtype, extrinsic.fields,
                       extrinsic.latched)]
    rec = write_ros2(ep, tmp_path / "rec", storage="mcap", messages=iter(msgs), overwrite=True)
    reader, episode = ingest(tmp_path, rec)
    registration = episode["cameras"]["camera"]["depth_to_color"]
    assert registration["source"] == "driver" and "/camera/depth_to_color not applied" in registration["detail"]
    assert np.array_equal(np.asarray(registration["T_color_depth"]), np.eye(4))
    err = depth_error(ep, reader, {"camera": "front"})
    assert err["median_m"] <= 0.0005 and err["within_1cm"] == 1.0 and err["coverage"] == 1.0
