# Overfit nano on 4 generated scenes (the learning test): no dropout, no label smoothing.
base: pretrain_synth_smoke.yaml
model:
  dropout: 0.0
  hist_drop_prob: 0.0
data:
  synthetic: {num_scenes: 4, seed: 0}
optim:
  lr: 3.0e-3
  weight_decay: 0.0
  warmup_steps: 10
  min_lr_ratio: 0.1
  label_smoothing: 0.0
trainer:
  max_steps: 150
  log_every: 1
  checkpoint_every: 1000
  progress_bar: false
  out_dir: runs/pretrain_overfit4
