# dynarend train RECORDS --config configs/train_tiny.yaml --out runs/tiny
# The tiny preset: the paper's structure, narrow enough to train on a CPU in minutes (600 steps: 97-120 s on 2 cores
# with the model's C kernels, 195 s with torch's ops; BENCHMARKS.md, Trainer speed).
format: dynarend.train
format_version: 1
preset: tiny
# ModelConfig fields over the preset (docs/trainer.md); tiny masks 0.25. 16 + 8 + 8 samples per ray (the preset's
# 32 + 16 + 16 halved) and 64 rays per view: the demo's settings; 600 steps held out, 3 seeds: within the spread
# of 32 + 16 + 16 x 128 rays at 0.74x the time (BENCHMARKS.md, Trainer speed)
model: {coarse_samples: 16, fine_depth_samples: 8, fine_uniform_samples: 8}
train:
  phase: pretrain              # then: configs/finetune_tiny.yaml --init runs/tiny
  steps: 600                   # held-out PSNR keeps rising with --steps: 25.2 dB at 4000 (BENCHMARKS.md)
  batch_size: 4
  lr: 0.002
  warmup_steps: 20
  rays_per_view: 64            # the paper's 32 is per sample at batch 256
  # DS-NeRF's ray-termination loss (not in the paper's list, off in train_paper.yaml): puts the density at the
  # measured surface within a few hundred steps; 600 steps: 24.4 dB vs 23.8 dB without it (BENCHMARKS.md).
  losses: {termination: 0.01}
  log_every: 25
  eval_every: 100
  eval_samples: 8
  checkpoint_every: 100
  device: auto
