# RLBench demonstrations (episode folders of PyRep-rendered images + low_dim_obs.pkl), on a Ray cluster.
#   dynarend run pipelines/rlbench.yaml                      (address: auto: the cluster this node belongs to)
#   dynarend run pipelines/rlbench.yaml --executor local     (the same job on this machine)
# Relative paths are relative to this file's folder. Schema: schemas/pipeline.schema.json; docs/pipelines.md.
format: dynarend.pipeline
format_version: 1
name: rlbench
sources:
  - ../data/rlbench/*/variation*/episodes/episode*
stages:
  ingest:
    cameras: [front, left_shoulder, right_shoulder, overhead, wrist]
    rate_hz: 20.0                    # RLBench's simulation rate
  keyframe:
    rule: peract                     # PerAct's exact rule (simulated demos: no dwell filtering needed)
  augment:
    trajectories: 4
    frames: 25
    resolution: 128                  # RLBench cameras are 128x128
    base_camera: random              # among the fixed cameras
    generator: none
    layout: see3d                    # also See3D's input layout (warp_XX.png + mask_XX.png)
  records:
    frames: keyframes                # one sample per keyframe, as PerAct trains
    resolution: 128
    generated_views: 4
output: ../runs/rlbench
executor:
  kind: ray
  address: auto                      # null: start a local Ray
  num_gpus_per_generator: 1.0        # with a GPU generator: each augment actor holds one GPU
  generator_actors: 2
  max_retries: 2                     # reruns of a task whose worker died (not of one that raised)
