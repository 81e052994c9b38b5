# GRBO with the paper's defaults (method.md, section 4): G = 8 rollouts per scene, beta = 0.1,
# eps_low / eps_high = 0.2 / 0.4, 10 epochs over 10% of the training scenes, effective batch 80
# scenes (gradient accumulation), no std normalisation, collision-only reward.
# Usage: grbo posttrain --init CKPT --config configs/train/posttrain_grbo.yaml data.train=PATH --out DIR
method: grbo
group_size: 8
beta: 0.1
eps_low: 0.2
eps_high: 0.4
normalize_std: false
sampler: top_k
top_k: 48
epochs: 10
effective_batch: 80
micro_batch: 4
ppo_epochs: 1
lr: 5.0e-5
grad_clip: 0.5
data:
  subset: 0.1
reward:
  collision: 1.0
  offroad: 0.0
  realism: 0.0
