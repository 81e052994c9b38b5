# GRBO inside `grbo demo` / `grbo reproduce`: the paper's objective and defaults
# (G = 8, beta = 0.1, eps 0.2 / 0.4, no std normalisation, collision-only reward, 10% subset),
# with the effective batch scaled down for 2 CPU cores. At this scale one optimiser step per
# batch of rollouts learns too slowly (docs/posttrain.md), so each batch is reused for 3 epochs
# (the clipped ratio then binds, as in PPO-style training).
base: ../train/posttrain_grbo.yaml
effective_batch: 4
micro_batch: 2
ppo_epochs: 3
top_k: 48
lr: 3.0e-4
data:
  subset: 0.1
  max_agents: 48
device: cpu
