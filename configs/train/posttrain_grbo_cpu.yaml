# GRBO scaled down for a CPU: the same objective and defaults, smaller batches and fewer agents.
base: posttrain_grbo.yaml
effective_batch: 8
micro_batch: 2
group_size: 8
top_k: 16
lr: 1.0e-4
data:
  subset: 0.1
  max_agents: 32
  synthetic: {num_scenes: 200, seed: 0}
device: cpu
