# REINFORCE baseline: the same rollouts and collision-only reward as GRBO, no group baseline,
# no clipping, no KL term (the KL to the reference is only logged).
base: posttrain_grbo.yaml
method: reinforce
