# REINFORCE baseline inside `grbo reproduce`: same reward, rollouts and batch as pipeline_grbo.
base: pipeline_grbo.yaml
method: reinforce
