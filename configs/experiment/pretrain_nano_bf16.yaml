# Nano in bf16 autocast (Lightning bf16-mixed; CPU or GPU).
base: ../train/pretrain_nano.yaml
trainer:
  precision: bf16
  out_dir: runs/pretrain_nano_bf16
