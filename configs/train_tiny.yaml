# dynarend train RECORDS --config configs/train_tiny.yaml --out runs/tiny
# The tiny preset: the paper's structure, narrow enough to train on a CPU in minutes.
format: dynarend.train
format_version: 1
preset: tiny
model: {}                      # ModelConfig fields over the preset (docs/trainer.md); tiny masks 0.25
train:
  phase: pretrain              # then: --phase finetune --init runs/tiny
  steps: 300
  batch_size: 4
  lr: 0.002
  warmup_steps: 20
  rays_per_view: 128           # the paper's 32 is per sample at batch 256
  log_every: 25
  eval_every: 100
  eval_samples: 8
  checkpoint_every: 100
  device: auto
