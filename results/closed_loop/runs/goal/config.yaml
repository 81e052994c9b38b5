vocab: default
model:
  vocab_size: 2048
  hidden_dim: 64
  num_heads: 4
  head_dim: 8
  num_map_layers: 2
  num_agent_layers: 4
  num_freq_bands: 64
  pl2pl_radius: 10.0
  pl2a_radius: 20.0
  a2a_radius: 20.0
  time_span: 20
  pl2pl_max_neighbors: 100
  pl2a_max_neighbors: 64
  a2a_max_neighbors: 32
  dropout: 0.1
  hist_drop_prob: 0.1
  use_goal: true
  map_shape_points: 11
  edge_table_size: 0
  recompute_edges: true
data:
  train: []
  val: []
  synthetic:
    num_scenes: 64
    seed: 0
    density: 1.0
  in_memory: true
  batch_size: 4
  num_workers: 0
  shuffle: true
  max_av_distance: 150.0
  train_mask_radius: 100.0
  train_min_future: 5
  train_max_num: 32
optim:
  lr: 0.0005
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  warmup_steps: 50
  min_lr_ratio: 0.01
  grad_clip: 0.5
  label_smoothing: 0.1
trainer:
  max_steps: 400
  max_epochs: -1
  precision: fp32
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  log_every: 25
  checkpoint_every: 500
  val_every: 0
  seed: 0
  out_dir: /work/runs/cl6/runs/goal
  progress_bar: true
