# configs/ablation/tvb-stage20-spatial-query.yaml with the fused-map losses off, so that only the
# reconstruction through the posterior trains and nothing rewards a head that ignores z (the
# prior's candidates are scored by the fused-map losses alone). Result, seed 31 (docs/model-card.md,
# "Spatial latents and the KL's weight"): KL 1.38 nats at first, 0.29 at the end. Not kept.
#
#   coperc train --config configs/ablation/tvb-stage20-spatial-query-recon-only.yaml --data data/v3 --out runs/spqr-seed31
kind: tvb
preset: tvb
model:
  kl_warmup_steps: 0
  spatial_latent: true
  latent_channels: [64]
  l2: 0.00002
  l3: 0.00002
  fused_weight: 0.0
  iou_weight: 0.0
init_from: coperc/weights/tvb.pt
fresh: [prior, posterior]
steps: 2000
batch_size: 4
lr: 0.0005
warmup_steps: 50
val_every: 250
val_limit: 0
val_samples: 4
seed: 31
threads: 1
vehicle_target: visible
