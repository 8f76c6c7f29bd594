"""The topic proposer on the topics each RGB-D driver publishes, written out here from the driver's own docs/source.

Sources (the topic lists below follow them):

- realsense-ros 4.x (ros2-master README "Published Topics", rs_node_setup.cpp): ``/<camera_namespace>/<camera_name>``
  (default ``/camera/camera``), ``color/*``, ``depth/image_rect_raw``, ``aligned_depth_to_color/*`` (align_depth),
  ``extrinsics/depth_to_color`` (``realsense2_camera_msgs/msg/Extrinsics``), metadata, imu, points.
- realsense-ros 2.x (ros1-legacy base_realsense_node.cpp): ``/camera/...``, ``realsense2_camera/Extrinsics``.
- Azure Kinect (microsoft/Azure_Kinect_ROS_Driver docs/usage.md "Topics", k4a_ros_device.cpp): no namespace,
  ``rgb/*``, ``depth/*``, ``depth_to_rgb/*``, ``rgb_to_depth/*``, ``ir/*``, ``imu``, ``points2``; no extrinsics topic.
- Orbbec (OrbbecSDK_ROS2 ob_camera_node.cpp): ``/camera/{color,depth,ir,left_ir,right_ir}/{image_raw,camera_info}``,
  ``/camera/depth_to_color`` (``orbbec_camera_msgs/msg/Extrinsics``), ``/camera/depth/points``.
- plain image_transport / camera_info_manager: ``<ns>/image_raw`` + ``<ns>/camera_info``.
"""

from __future__ import annotations

import pytest

from dynarend_data.ingest.topics import CameraTopics, propose_topic_map

IMG = "sensor_msgs/msg/Image"
CIMG = "sensor_msgs/msg/CompressedImage"
INFO = "sensor_msgs/msg/CameraInfo"
CLOUD = "sensor_msgs/msg/PointCloud2"
IMU = "sensor_msgs/msg/Imu"
RS2_EX = "realsense2_camera_msgs/msg/Extrinsics"
RS1_EX = "realsense2_camera/msg/Extrinsics"
RS_META = "realsense2_camera_msgs/msg/Metadata"
OB_EX = "orbbec_camera_msgs/msg/Extrinsics"
TF = "tf2_msgs/msg/TFMessage"


def transports(base: str, depth: bool = False) -> dict[str, str]:
    """The image_transport plugin topics a driver advertises beside ``base`` (compressed, theora / compressedDepth)."""
    if depth:
        return {f"{base}/compressedDepth": CIMG}
    return {f"{base}/compressed": CIMG, f"{base}/theora": "theora_image_transport/msg/Packet"}


def realsense_ros2(ns: str = "/camera/camera", *, aligned: bool = True, infra: bool = True) -> dict[str, str]:
    t = {
        f"{ns}/color/image_raw": IMG, f"{ns}/color/camera_info": INFO, f"{ns}/color/metadata": RS_META,
        f"{ns}/depth/image_rect_raw": IMG, f"{ns}/depth/camera_info": INFO, f"{ns}/depth/metadata": RS_META,
        f"{ns}/depth/color/points": CLOUD, f"{ns}/extrinsics/depth_to_color": RS2_EX, f"{ns}/imu": IMU,
        **transports(f"{ns}/color/image_raw"), **transports(f"{ns}/depth/image_rect_raw", depth=True),
    }
    if aligned:
        t |= {f"{ns}/aligned_depth_to_color/image_raw": IMG, f"{ns}/aligned_depth_to_color/camera_info": INFO,
              **transports(f"{ns}/aligned_depth_to_color/image_raw", depth=True)}
    if infra:
        for k in ("infra1", "infra2"):
            t |= {f"{ns}/{k}/image_rect_raw": IMG, f"{ns}/{k}/camera_info": INFO, f"{ns}/{k}/metadata": RS_META,
                  f"{ns}/extrinsics/depth_to_{k}": RS2_EX}
        t[f"{ns}/aligned_depth_to_infra1/image_raw"] = IMG
        t[f"{ns}/aligned_depth_to_infra1/camera_info"] = INFO
    return t


def realsense_ros1(ns: str = "/camera", *, aligned: bool = False) -> dict[str, str]:
    t = {
        f"{ns}/color/image_raw": IMG, f"{ns}/color/camera_info": INFO,
        f"{ns}/depth/image_rect_raw": IMG, f"{ns}/depth/camera_info": INFO,
        f"{ns}/extrinsics/depth_to_color": RS1_EX, f"{ns}/extrinsics/depth_to_infra1": RS1_EX,
        f"{ns}/infra1/image_rect_raw": IMG, f"{ns}/infra1/camera_info": INFO,
        f"{ns}/depth/color/points": CLOUD, **transports(f"{ns}/color/image_raw"),
        "/tf_static": TF,
    }
    if aligned:
        t |= {f"{ns}/aligned_depth_to_color/image_raw": IMG, f"{ns}/aligned_depth_to_color/camera_info": INFO}
    return t


def azure_kinect(ns: str = "") -> dict[str, str]:
    t = {"/tf_static": TF}
    for stream in ("rgb", "depth", "depth_to_rgb", "rgb_to_depth", "ir"):
        t |= {f"{ns}/{stream}/image_raw": IMG, f"{ns}/{stream}/camera_info": INFO}
    t |= {f"{ns}/imu": IMU, f"{ns}/points2": CLOUD, **transports(f"{ns}/rgb/image_raw"),
          **transports(f"{ns}/depth/image_raw", depth=True), **transports(f"{ns}/depth_to_rgb/image_raw", depth=True)}
    return t


def orbbec(ns: str = "/camera", *, extrinsics: bool = True) -> dict[str, str]:
    t = {"/tf_static": TF, f"{ns}/depth/points": CLOUD}
    for stream in ("color", "depth", "ir", "left_ir", "right_ir"):
        t |= {f"{ns}/{stream}/image_raw": IMG, f"{ns}/{stream}/camera_info": INFO}
    if extrinsics:
        t |= {f"{ns}/depth_to_color": OB_EX, f"{ns}/depth_to_ir": OB_EX}
    return t


def test_realsense_ros2_aligned_gives_both_camera_infos() -> None:
    tmap = propose_topic_map(realsense_ros2())
    assert tmap.cameras == {"camera": CameraTopics(
        rgb="/camera/camera/color/image_raw", camera_info="/camera/camera/color/camera_info",
        depth="/camera/camera/aligned_depth_to_color/image_raw",
        depth_camera_info="/camera/camera/aligned_depth_to_color/camera_info",
    )}
    assert tmap.reference == "camera"


def test_realsense_ros2_unaligned_takes_the_extrinsics_topic() -> None:
    tmap = propose_topic_map(realsense_ros2(aligned=False))
    assert tmap.cameras == {"camera": CameraTopics(
        rgb="/camera/camera/color/image_raw", camera_info="/camera/camera/color/camera_info",
        depth="/camera/camera/depth/image_rect_raw", depth_camera_info="/camera/camera/depth/camera_info",
        depth_to_color="/camera/camera/extrinsics/depth_to_color",
    )}


@pytest.mark.parametrize("aligned", [False, True])
def test_realsense_ros1(aligned: bool) -> None:
    cam = propose_topic_map(realsense_ros1(aligned=aligned)).cameras["camera"]
    assert (cam.rgb, cam.camera_info) == ("/camera/color/image_raw", "/camera/color/camera_info")
    if aligned:
        assert (cam.depth, cam.depth_camera_info, cam.depth_to_color) == (
            "/camera/aligned_depth_to_color/image_raw", "/camera/aligned_depth_to_color/camera_info", None)
    else:
        assert (cam.depth, cam.depth_camera_info, cam.depth_to_color) == (
            "/camera/depth/image_rect_raw", "/camera/depth/camera_info", "/camera/extrinsics/depth_to_color")


def test_azure_kinect_prefers_depth_to_rgb_and_ignores_the_other_streams() -> None:
    tmap = propose_topic_map(azure_kinect())
    assert tmap.cameras == {"camera": CameraTopics(
        rgb="/rgb/image_raw", camera_info="/rgb/camera_info",
        depth="/depth_to_rgb/image_raw", depth_camera_info="/depth_to_rgb/camera_info",
    )}
    # recorded without depth_to_rgb: the raw depth, and no extrinsics topic (the tf tree has the extrinsic)
    raw = {t: ty for t, ty in azure_kinect().items() if "depth_to_rgb" not in t}
    assert propose_topic_map(raw).cameras["camera"] == CameraTopics(
        rgb="/rgb/image_raw", camera_info="/rgb/camera_info", depth="/depth/image_raw",
        depth_camera_info="/depth/camera_info",
    )


@pytest.mark.parametrize("extrinsics", [True, False])
def test_orbbec(extrinsics: bool) -> None:
    cam = propose_topic_map(orbbec(extrinsics=extrinsics)).cameras["camera"]
    assert cam == CameraTopics(
        rgb="/camera/color/image_raw", camera_info="/camera/color/camera_info", depth="/camera/depth/image_raw",
        depth_camera_info="/camera/depth/camera_info",
        depth_to_color="/camera/depth_to_color" if extrinsics else None,
    )


def test_orbbec_registered_depth_and_astra_rgb() -> None:
    # ros_astra_camera / openni2 style: rgb/ and depth_registered/
    topics = {"/camera/rgb/image_raw": IMG, "/camera/rgb/camera_info": INFO, "/camera/depth/image_raw": IMG,
              "/camera/depth/camera_info": INFO, "/camera/depth_registered/image_raw": IMG,
              "/camera/depth_registered/camera_info": INFO, "/camera/ir/image_raw": IMG}
    assert propose_topic_map(topics).cameras == {"camera": CameraTopics(
        rgb="/camera/rgb/image_raw", camera_info="/camera/rgb/camera_info",
        depth="/camera/depth_registered/image_raw", depth_camera_info="/camera/depth_registered/camera_info",
    )}


def test_plain_image_transport_convention() -> None:
    topics = {"/front/image_raw": IMG, "/front/camera_info": INFO, "/front/depth/image_raw": IMG,
              "/front/depth/camera_info": INFO, "/wrist/image_raw": IMG, "/wrist/camera_info": INFO,
              "/wrist_depth/image_raw": IMG, "/wrist_depth/camera_info": INFO, **transports("/front/image_raw")}
    assert propose_topic_map(topics).cameras == {
        "front": CameraTopics(rgb="/front/image_raw", camera_info="/front/camera_info", depth="/front/depth/image_raw",
                              depth_camera_info="/front/depth/camera_info"),
        "wrist": CameraTopics(rgb="/wrist/image_raw", camera_info="/wrist/camera_info", depth="/wrist_depth/image_raw",
                              depth_camera_info="/wrist_depth/camera_info"),
    }


def test_compressed_only_recording_keeps_the_camera_infos() -> None:
    topics = {"/camera/color/image_raw/compressed": CIMG, "/camera/color/camera_info": INFO,
              "/camera/aligned_depth_to_color/image_raw/compressedDepth": CIMG,
              "/camera/aligned_depth_to_color/camera_info": INFO}
    assert propose_topic_map(topics).cameras == {"camera": CameraTopics(
        rgb="/camera/color/image_raw/compressed", camera_info="/camera/color/camera_info",
        depth="/camera/aligned_depth_to_color/image_raw/compressedDepth",
        depth_camera_info="/camera/aligned_depth_to_color/camera_info",
    )}


def test_ir_and_depth_only_namespaces_are_not_cameras() -> None:
    topics = {"/camera/camera/infra1/image_rect_raw": IMG, "/camera/camera/infra1/camera_info": INFO,
              "/camera/camera/depth/image_rect_raw": IMG, "/camera/camera/depth/camera_info": INFO,
              "/joint_states": "sensor_msgs/msg/JointState"}
    tmap = propose_topic_map(topics)
    assert tmap.cameras == {} and tmap.robot.joint_states == "/joint_states"


@pytest.mark.parametrize(("driver", "namespaces", "names"), [
    ("realsense-ros2", ["/robot1/D455_1", "/robot1/D455_2"], ["D455_1", "D455_2"]),
    ("realsense-ros2", ["/left/camera", "/right/camera"], ["left_camera", "right_camera"]),
    ("realsense-ros1", ["/cam_front", "/cam_wrist"], ["cam_front", "cam_wrist"]),
    ("azure-kinect", ["/master", "/sub"], ["master", "sub"]),
    ("orbbec", ["/camera_01", "/camera_02"], ["camera_01", "camera_02"]),
])
def test_two_cameras_of_one_driver(driver: str, namespaces: list[str], names: list[str]) -> None:
    make = {"realsense-ros2": lambda ns: realsense_ros2(ns, aligned=False), "realsense-ros1": realsense_ros1,
            "azure-kinect": azure_kinect, "orbbec": orbbec}[driver]
    topics: dict[str, str] = {}
    for ns in namespaces:
        topics |= make(ns)
    tmap = propose_topic_map(topics)
    assert sorted(tmap.cameras) == names
    leaf = {"realsense-ros2": ("color", "depth"), "realsense-ros1": ("color", "depth"),
            "azure-kinect": ("rgb", "depth_to_rgb"), "orbbec": ("color", "depth")}[driver]
    for ns, name in zip(namespaces, names):
        cam = tmap.cameras[name]
        assert cam.rgb == f"{ns}/{leaf[0]}/image_raw" and cam.camera_info == f"{ns}/{leaf[0]}/camera_info"
        assert cam.depth is not None and cam.depth.startswith(f"{ns}/{leaf[1]}/")
        assert cam.depth_camera_info == f"{ns}/{leaf[1]}/camera_info"
        if driver.startswith("realsense"):
            assert cam.depth_to_color == f"{ns}/extrinsics/depth_to_color"
        elif driver == "orbbec":
            assert cam.depth_to_color == f"{ns}/depth_to_color"
        else:
            assert cam.depth_to_color is None


JS = "sensor_msgs/msg/JointState"


@pytest.mark.parametrize(("joint_topics", "arm", "gripper"), [
    # franka_ros (franka_control.launch): the merger's /joint_states beside both drivers' own topics
    (["/joint_states", "/franka_state_controller/joint_states", "/franka_gripper/joint_states"],
     "/joint_states", "/franka_gripper/joint_states"),
    # franka_ros recorded without joint_state_publisher: the arm is not the first topic by name
    (["/franka_state_controller/joint_states", "/franka_gripper/joint_states"],
     "/franka_state_controller/joint_states", "/franka_gripper/joint_states"),
    # franka_ros2 (franka_bringup): joint_state_publisher merges /franka/joint_states and the gripper's topic
    (["/joint_states", "/franka/joint_states", "/franka_gripper/joint_states"],
     "/joint_states", "/franka_gripper/joint_states"),
    # franka_ros2 recorded without the merger
    (["/franka/joint_states", "/franka_gripper/joint_states"], "/franka/joint_states", "/franka_gripper/joint_states"),
    # the arm alone on /joint_states, the fingers on the gripper node's topic
    (["/joint_states", "/franka_gripper/joint_states"], "/joint_states", "/franka_gripper/joint_states"),
    (["/joint_states"], "/joint_states", None),
    (["/robotiq_hand/joint_states"], "/robotiq_hand/joint_states", None),  # a gripper alone is all there is
])
def test_arm_and_gripper_joint_state_topics(joint_topics: list[str], arm: str, gripper: str | None) -> None:
    tmap = propose_topic_map({t: JS for t in joint_topics})
    assert (tmap.robot.joint_states, tmap.robot.gripper_joint_states) == (arm, gripper)
