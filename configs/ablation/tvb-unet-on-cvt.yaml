# Ablation: the shipped recipe (configs/tvb.yaml, the encoder started from the CVT baseline's)
# with the paper's U-Net decoder over the prior net instead of CVT's decoder from x. Its vehicle
# channel had not separated at step 1500 (validation vehicle IoU 0.009, against 0.254 at step
# 1000 with CVT's decoder); stopped there. docs/model-card.md.
kind: tvb
preset: tvb
model:
  decoder_over_prior: true
  kl_warmup_steps: 300
encoder_from: coperc/weights/cvt.pt
steps: 2000
batch_size: 4
lr: 0.002
warmup_steps: 100
val_every: 250
val_limit: 240
val_samples: 4
seed: 0
threads: 1
vehicle_target: visible
