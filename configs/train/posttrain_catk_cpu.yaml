# CAT-K SFT scaled down for a CPU.
base: posttrain_catk.yaml
effective_batch: 8
micro_batch: 4
lr: 1.0e-4
data:
  subset: 0.1
  max_agents: 32
  synthetic: {num_scenes: 200, seed: 0}
device: cpu
