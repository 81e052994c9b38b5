# Goal-conditioned SMART-nano for closed-loop planning (method.md, section 5): each agent's goal
# (its logged final valid position) enters before the token-selection head. `grbo plan` gives
# the SDC its goal the same way.
# grbo pretrain --config configs/experiment/pretrain_goal_nano.yaml data.train=[PATH/*.tfrecord]
base: ../train/pretrain_nano.yaml
model:
  use_goal: true
trainer:
  out_dir: runs/pretrain_goal_nano
