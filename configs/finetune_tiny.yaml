# dynarend train records/ --config configs/finetune_tiny.yaml --init runs/pre --out runs/ft
# Action fine-tuning of a `tiny` pretraining run on a CPU (600 steps, ~5 minutes; under augmentation 300 steps
# leave the tiny model short of its own training samples: BENCHMARKS.md). The model takes the current
# gripper state (model.proprio: gripper, the default: RVT / PerAct practice; docs/trainer.md).
format: dynarend.train
format_version: 1
preset: tiny
model: {}
train:
  phase: finetune
  steps: 600
  batch_size: 4
  lr: 0.002
  warmup_steps: 20
  augment: true                # SE(3) as the paper: 0.125 m, 45 deg about z. It also spreads the yaw labels over
                               # +-45 deg; `dynarend eval` decodes rotation by each axis's circular mean, which the
                               # argmax of that broad distribution is not (docs/trainer.md, Rotation and gripper)
  log_every: 25
  eval_every: 100
  eval_samples: 8
  checkpoint_every: 100
  device: auto
