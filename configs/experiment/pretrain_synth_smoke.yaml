# CPU smoke run on generated scenes (no data needed): 40 steps of nano.
base: ../train/pretrain_nano.yaml
data:
  train: []
  synthetic: {num_scenes: 16, seed: 0}
  in_memory: true
  num_workers: 0
optim:
  warmup_steps: 5
trainer:
  max_steps: 40
  log_every: 5
  checkpoint_every: 20
  out_dir: runs/pretrain_synth_smoke
