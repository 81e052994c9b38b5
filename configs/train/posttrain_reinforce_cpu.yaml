# REINFORCE scaled down for a CPU (same scale as posttrain_grbo_cpu.yaml).
base: posttrain_grbo_cpu.yaml
method: reinforce
