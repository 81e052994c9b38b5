# Imitation pre-training of SMART-nano (reference section 3.5, with a short warm-up).
# grbo pretrain --config configs/train/pretrain_nano.yaml data.train=[PATH/*.tfrecord] --out runs/nano
vocab: default                    # or a file from `grbo tokens build`
model:
  preset: nano
data:
  train: [data/womd/training]     # files, globs or folders of Scenario TFRecords
  val: []
  in_memory: false                # random access through the shard index
  batch_size: 4                   # scenes per device and step
  num_workers: 2
  max_av_distance: 150.0
  train_max_num: 32
optim:
  lr: 5.0e-4
  weight_decay: 0.01
  warmup_steps: 1000
  min_lr_ratio: 0.01
  grad_clip: 0.5
  label_smoothing: 0.1
trainer:
  max_steps: 200000
  precision: fp32
  devices: 1
  strategy: auto
  log_every: 50
  checkpoint_every: 2000
  seed: 0
  out_dir: runs/pretrain_nano
