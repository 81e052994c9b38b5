# CAT-K closed-loop SFT inside `grbo reproduce` (K = 32 closest-to-log among top-K), with the
# same scenes, batch and number of optimiser steps per batch as pipeline_grbo.yaml.
base: ../train/posttrain_catk.yaml
effective_batch: 4
micro_batch: 2
ppo_epochs: 3
lr: 3.0e-4
data:
  subset: 0.1
  max_agents: 48
device: cpu
