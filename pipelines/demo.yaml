# A synthetic batch job: 4 recordings in 4 formats, written on the first run, through every stage.
#   dynarend run pipelines/demo.yaml             (relative paths are relative to this file's folder)
#   dynarend run pipelines/demo.yaml --dry-run   (the plan: what is done, what would run)
# Output: ../demo_out/pipeline/{dataset,records,report.json}. Schema: schemas/pipeline.schema.json.
format: dynarend.pipeline
format_version: 1
name: demo
synthetic:                       # written when the folder does not exist (demos and tests only)
  out: ../demo_out/pipeline_recordings
  formats: [ros1, ros2-sqlite, mcap, rlbench]
  seed: 0
  scene: {duration_s: 3.0, width: 160, height: 120, camera_rate_hz: 10.0, robot_rate_hz: 50.0, num_cameras: 2}
sources:
  - ../demo_out/pipeline_recordings     # a folder: every recording inside (kinds auto-detected)
topics: null                     # proposed per recording from its message types (or a topic-map file / inline map)
stages:
  ingest: {}
  keyframe: {rule: dwell}
  augment: {trajectories: 2, frames: 6, resolution: 128, generator: none}
  records: {frames: "every:2", resolution: 128, generated_views: 2}
output: ../demo_out/pipeline
executor:
  kind: local                    # or ray (dynarend-data[ray]); --executor overrides
  workers: 2
