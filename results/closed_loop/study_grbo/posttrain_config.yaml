method: grbo
seed: 0
device: cpu
data:
  train: []
  synthetic:
    num_scenes: 64
    seed: 0
    density: 1.0
  subset: 0.15
  subset_seed: 0
  max_agents: 48
reward:
  collision: 1.0
  offroad: 0.0
  realism: 0.0
  accel_limit:
  - 6.0
  - 4.0
  - 5.0
  yaw_rate_limit:
  - 0.8
  - 3.0
  - 1.5
  lat_accel_limit:
  - 5.0
  - 4.0
  - 4.0
group_size: 8
sampler: top_k
top_k: 48
temperature: 1.0
catk_k: 32
rollout_precision: fp32
beta: 0.1
eps_low: 0.2
eps_high: 0.4
normalize_std: false
label_smoothing: 0.0
epochs: 10
effective_batch: 2
micro_batch: 2
ppo_epochs: 3
lr: 0.002
lr_schedule: cosine
lr_final_ratio: 0.05
lr_warmup: 0
weight_decay: 0.01
grad_clip: 0.5
freeze: null
max_iterations: 0
log_every: 1
ckpt_every: 1
