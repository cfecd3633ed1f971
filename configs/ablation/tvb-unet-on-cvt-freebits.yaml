# Ablation: configs/ablation/tvb-unet-on-cvt.yaml with free bits (free_nats 2): the KL estimate
# was under 2 nats in 41 of the 42 logged batches, so the KL and flow terms gave almost no gradient. Its vehicle channel did
# not separate either (validation vehicle IoU 0.002 at step 1000, where it was stopped), so the
# KL's gradients are not what kept the U-Net TVB from learning vehicles. docs/model-card.md.
kind: tvb
preset: tvb
model:
  decoder_over_prior: true
  free_nats: 2.0          # free bits: no KL gradient while the KL estimate is under 2 nats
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
