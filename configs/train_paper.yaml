# The paper's setting (DynaRend, NeurIPS 2025, Table 7): 16^3 triplane, width 768, 12 heads, 4 + 4 layers,
# render head 768 x 2, 128 coarse + 64 depth-guided + 64 fine samples, ray batch 32, AdamW lr 1e-4 cosine,
# batch 256 in all (here 32 per GPU x 8 GPUs: torchrun --nproc_per_node 8 -m dynarend_cli train ...).
format: dynarend.train
format_version: 1
preset: paper
model:
  language: clip
  language_model: openai/clip-vit-base-patch32   # a local folder or hub id
train:
  phase: pretrain              # ~60k steps; finetune ~30k (real data 30k + 10k)
  steps: 60000
  batch_size: 32
  lr: 0.0001
  warmup_steps: 1000
  rays_per_view: 32
  losses: {rgb: 1.0, sem: 0.1, depth: 0.01, recon: 1.0, pred: 1.0}
  num_workers: 8
  log_every: 50
  eval_every: 2000
  checkpoint_every: 2000
  amp: auto                    # bf16 autocast on CUDA
