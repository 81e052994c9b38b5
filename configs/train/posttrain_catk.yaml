# CAT-K closed-loop SFT (reference section 5): closest-to-log among the top-32 tokens, cross
# entropy towards the recovery token, lr 5e-5 cosine to 5%, grad clip 0.5, frozen map encoder and
# input embeddings (the method's default freeze list), one rollout per scene.
method: catk
catk_k: 32
label_smoothing: 0.0
epochs: 10
effective_batch: 80
micro_batch: 8
lr: 5.0e-5
lr_schedule: cosine
lr_final_ratio: 0.05
grad_clip: 0.5
data:
  subset: 0.1
