# SMART-mini: the nano recipe with the mini model.
base: pretrain_nano.yaml
model:
  preset: mini
trainer:
  out_dir: runs/pretrain_mini
