# Goal-conditioned nano on generated scenes (CPU): the model of the closed-loop study
# (`grbo reproduce --profile closed-loop`). No data needed.
base: pretrain_goal_nano.yaml
data:
  train: []
  synthetic: {num_scenes: 64, seed: 0}
  in_memory: true
  num_workers: 0
optim:
  warmup_steps: 50
trainer:
  max_steps: 1500
  log_every: 25
  checkpoint_every: 500
  out_dir: runs/pretrain_goal_synth
