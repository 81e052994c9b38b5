# Imitation pre-training inside `grbo demo` / `grbo reproduce` (the profile sets data.train,
# trainer.out_dir and trainer.max_steps). nano on CPU, scenes held in memory.
base: ../train/pretrain_nano.yaml
data:
  train: []
  in_memory: true
  num_workers: 0
  batch_size: 4
optim:
  lr: 1.0e-3
  warmup_steps: 50
trainer:
  max_steps: 2000
  log_every: 10
  checkpoint_every: 100
