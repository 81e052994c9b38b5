# CAT-K closed-loop SFT inside `grbo reproduce` (K = 32 closest-to-log among top-K).
base: ../train/posttrain_catk.yaml
effective_batch: 8
micro_batch: 4
lr: 1.0e-4
data:
  subset: 0.1
  max_agents: 48
device: cpu
