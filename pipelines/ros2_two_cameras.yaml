# A real rig: ROS2 bags (sqlite3 or mcap storage) with two RealSense cameras (colour + aligned depth) and a Panda.
#   dynarend run pipelines/ros2_two_cameras.yaml [--workers N] [--dry-run] [--force STAGE]
# Relative paths are relative to this file's folder. Schema: schemas/pipeline.schema.json; docs/pipelines.md.
format: dynarend.pipeline
format_version: 1
name: ros2_two_cameras
sources:
  - ../recordings/ros2/*             # every ROS2 bag folder (metadata.yaml inside) in there
  - ../recordings/extra/**/*.mcap    # and bare MCAP files anywhere below
topics:                              # the topic map (or the path of a topic-map YAML; null: proposed per bag)
  reference: front                   # the camera whose stamps define the frames
  cameras:
    front:
      rgb: /front/color/image_raw
      camera_info: /front/color/camera_info
      depth: /front/aligned_depth_to_color/image_raw
    side:
      rgb: /side/color/image_raw
      camera_info: /side/color/camera_info
      depth: /side/aligned_depth_to_color/image_raw
  robot:
    joint_states: /joint_states
    ee_frame: panda_hand
    gripper_joints: [panda_finger_joint1, panda_finger_joint2]
  base_frame: panda_link0
stages:
  ingest:                            # IngestConfig
    rate_hz: 10.0                    # resample onto 10 Hz
    clock_offsets: correct           # subtract a constant camera clock offset before matching
    instruction: "put the cube on the pad"
  keyframe:                          # KeyframeConfig
    rule: dwell
    min_dwell_s: 0.3
  augment:                           # AugmentConfig (paper: 4 trajectories of 25 poses within 30 degrees)
    trajectories: 4
    frames: 25
    max_angle_deg: 30.0
    resolution: 256
    generator: none                  # warped views only; a novel-view generator plugin completes them
  records:                           # RecordsConfig
    frames: all
    resolution: 256
    generated_views: 4
    shard_size: 256MB
output: ../runs/ros2_two_cameras     # dataset/, records/, report.json, work/
executor:
  kind: local
  workers: null                      # all cores
