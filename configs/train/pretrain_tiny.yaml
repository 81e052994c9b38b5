# SMART-tiny as CAT-K trains it: 8 GPUs x 10 scenes (DDP), bf16 autocast.
base: pretrain_nano.yaml
model:
  preset: tiny
  # recompute_attention: true   # on a machine short of memory: 7.9 -> 4.2 GB on 4 real scenes, ~0.8x the speed
data:
  batch_size: 10
  num_workers: 8
trainer:
  devices: 8
  strategy: ddp
  precision: bf16
  out_dir: runs/pretrain_tiny
